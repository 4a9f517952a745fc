"""The compiled two-input QP against its numpy oracle, and the fallback without a compiler."""

from __future__ import annotations

import numpy as np
import pytest

from wrappers.cbf import qp, qp_native
from wrappers.cbf.qp import _project_2d_numpy, project_2d_batch
from wrappers.cbf.qp_native import native_project_2d


def _problems(seed: int, count: int) -> list[tuple[np.ndarray, ...]]:
    """Random QPs of 1 or 2 inputs, about half feasible; some with an input no row can move."""
    rng = np.random.default_rng(seed)
    out = []
    for trial in range(count):
        nu, k, n = int(rng.integers(1, 3)), int(rng.integers(1, 40)), int(rng.integers(1, 6))
        w = rng.uniform(0.1, 3.0, nu)
        lo, hi = -rng.uniform(0.1, 2.0, nu), rng.uniform(0.1, 2.0, nu)
        b = rng.normal(size=(n, k, nu))
        if trial % 7 == 0:
            b[:, :, -1] = 0.0
        c = rng.normal(size=(n, k)) * rng.uniform(0.0, 2.0) - rng.uniform(0.0, 3.0)
        ref = rng.normal(size=(n, nu)) * 2.0
        out.append((w, ref, b, c, lo, hi))
    return out


def test_compiled_qp_equals_the_numpy_algorithm_exactly() -> None:
    if qp_native._library() is None:
        pytest.skip("no C compiler here")
    feasible = infeasible = 0
    for w, ref, b, c, lo, hi in _problems(0, 1500):
        got = native_project_2d(w, ref, b, c, lo, hi)
        assert got is not None
        u, ok = got
        u_np, ok_np = _project_2d_numpy(w, ref, b, c, lo, hi)
        np.testing.assert_array_equal(ok, ok_np)
        np.testing.assert_array_equal(u, u_np)
        assert np.all(u >= lo) and np.all(u <= hi)
        feasible, infeasible = feasible + int(ok.sum()), infeasible + int((~ok).sum())
    assert feasible > 500 and infeasible > 500  # both outcomes exercised


def test_non_finite_rows_are_treated_alike_by_both() -> None:
    """A row with a NaN is never active in either code (the filter sends finite rows only)."""
    w, lo, hi = np.ones(2), -np.ones(2), np.ones(2)
    b = np.array([[[1.0, 0.0], [np.nan, 1.0]]])
    ref = np.array([[3.0, -0.5]])
    for c in ([[0.0, 0.0]], [[0.0, np.nan]], [[np.nan, 2.0]]):
        u, ok = project_2d_batch(w, ref, b, np.array(c), lo, hi)
        u_np, ok_np = _project_2d_numpy(w, ref, b, np.array(c), lo, hi)
        np.testing.assert_array_equal(u, u_np)
        np.testing.assert_array_equal(ok, ok_np)
        assert np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi)


def test_without_a_compiler_the_numpy_code_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    w, ref, b, c, lo, hi = _problems(1, 1)[0]
    expected = _project_2d_numpy(w, ref, b, c, lo, hi)
    monkeypatch.setattr(qp_native, "_library", lambda: None)
    assert native_project_2d(w, ref, b, c, lo, hi) is None
    u, ok = qp.project_2d_batch(w, ref, b, c, lo, hi)
    np.testing.assert_array_equal(u, expected[0])
    np.testing.assert_array_equal(ok, expected[1])


def test_more_rows_than_the_c_code_holds_fall_back_to_numpy() -> None:
    rng = np.random.default_rng(2)
    b, c = rng.normal(size=(1, 600, 2)), rng.normal(size=(1, 600)) - 5.0
    assert native_project_2d(np.ones(2), np.zeros((1, 2)), b, c, -np.ones(2), np.ones(2)) is None
    u, ok = project_2d_batch(np.ones(2), np.zeros((1, 2)), b, c, -np.ones(2), np.ones(2))
    assert ok[0] and np.all(np.isfinite(u))
