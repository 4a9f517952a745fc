"""The torch-to-SymPy translation behind the compiled CBF conditions (``wrappers.cbf.symbolic``)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
import sympy as sp
import torch

from wrappers import Barrier, NonFiniteConditionError, SafetyFilter, SafetyFilterConfig
from wrappers.cbf.symbolic import UnsupportedGraphError, trace_flat, trace_sympy


def test_concurrent_traces_do_not_mix() -> None:
    """Threads tracing at once each get their own function's expressions."""
    x0, x1 = sp.symbols("x0 x1", real=True)

    def make(k: int):
        def fn(x: torch.Tensor) -> torch.Tensor:
            y = torch.sin(x[0]) * (k + 1)
            time.sleep(0.02)  # let the other threads run mid-trace
            return y + torch.cos(x[1]) * k

        return fn

    results: dict[int, object] = {}

    def run(k: int) -> None:
        try:
            results[k] = trace_sympy(make(k), [torch.zeros(2, dtype=torch.float64)], [[x0, x1]])[0].item()
        except Exception as exc:  # the test reports whatever went wrong
            results[k] = exc

    threads = [threading.Thread(target=run, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in range(4):
        expr = results[k]
        assert not isinstance(expr, Exception), expr
        got = float(expr.subs({x0: 0.7, x1: -0.3}))  # type: ignore[attr-defined]
        assert math.isclose(got, math.sin(0.7) * (k + 1) + math.cos(-0.3) * k, rel_tol=1e-12)


def test_shape_operators_and_constants() -> None:
    """Views, in-place copies, matmul and captured tensors resolve to the right elements."""
    xs = sp.symbols("x0:3", real=True)
    centre = torch.tensor([1.0, 2.0], dtype=torch.float64)

    def fn(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = torch.zeros(3, dtype=x.dtype)
        out[1:] = x[:2] - centre
        m = torch.stack((x, 2 * x), -1)  # (3, 2)
        return out, m.T @ x

    out, mv = trace_sympy(fn, [torch.zeros(3, dtype=torch.float64)], [list(xs)])
    assert out.tolist() == [0.0, xs[0] - 1.0, xs[1] - 2.0]
    sq = xs[0] ** 2 + xs[1] ** 2 + xs[2] ** 2
    assert sp.simplify(mv[0] - sq) == 0 and sp.simplify(mv[1] - 2 * sq) == 0


def test_data_dependent_branch_is_refused() -> None:
    def fn(x: torch.Tensor) -> torch.Tensor:
        return x * 2 if bool(x.sum() > 0) else x

    with pytest.raises(UnsupportedGraphError, match="data-dependent"):
        trace_sympy(fn, [torch.zeros(1, dtype=torch.float64)], [[sp.Symbol("x")]])


def test_infinite_intermediate_falls_back_instead_of_raising() -> None:
    """``cos(exp(800))``: Python's math raises on inf where torch gives NaN; no math error reaches the caller, only
    the filter's own non-finite policy (by default a NonFiniteConditionError; with a safe input, that input)."""
    f = lambda x: torch.zeros_like(x)  # noqa: E731
    g = lambda x: torch.ones_like(x).unsqueeze(-1)  # noqa: E731
    barrier = Barrier(lambda x: 2.0 + torch.cos(torch.exp(x[..., 0])), 1)
    with pytest.raises(NonFiniteConditionError, match=r"x = \[800\.0\]"):
        SafetyFilter(f, g, [barrier], [-1.0], [1.0], state_dim=1).filter(np.array([800.0]), np.array([0.5]))
    flt = SafetyFilter(f, g, [barrier], [-1.0], [1.0], SafetyFilterConfig(safe_action=(0.0,)), state_dim=1)
    assert flt.backend == "compiled"
    with pytest.warns(RuntimeWarning, match="no answer"):
        u, result = flt.filter(np.array([800.0]), np.array([0.5]))
    assert u.tolist() == [0.0] and result.fallback == "safe_action"
    assert result.status == "nonfinite_condition"
    u, result = flt.filter(np.array([0.1]), np.array([0.5]))
    assert result.status != "nonfinite_condition" and float(u[0]) == 0.5


def test_mean_over_dims() -> None:
    """``mean`` is the sum over the reduced dims divided by their size, as torch has it."""
    xs = sp.symbols("x0:6", real=True)

    def fn(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        m = x.reshape(2, 3)
        return m.mean(-1), m.mean(0, keepdim=True), m.mean()

    rows, cols, whole = trace_sympy(fn, [torch.zeros(6, dtype=torch.float64)], [list(xs)])
    values = {x: float(i + 1) for i, x in enumerate(xs)}
    assert [float(sp.sympify(e).subs(values)) for e in rows.tolist()] == [2.0, 5.0]
    assert cols.shape == (1, 3) and [float(sp.sympify(e).subs(values)) for e in cols[0].tolist()] == [2.5, 3.5, 4.5]
    assert float(sp.sympify(whole.item()).subs(values)) == 3.5


def test_min_and_max_reductions_trace_their_values_not_their_indices() -> None:
    """``min``/``max`` along a dim (values), ``amin``/``amax``, whole and elementwise; an index used as data fails."""
    xs = sp.symbols("x0:6", real=True)

    def fn(x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        m = x.reshape(2, 3)
        return m.min(dim=-1).values, m.max(0, keepdim=True).values, m.amin(), m.amax(-1), torch.min(m[0], m[1])

    outs = trace_sympy(fn, [torch.zeros(6, dtype=torch.float64)], [list(xs)])
    point = torch.tensor([3.0, -1.0, 2.0, 0.5, 4.0, -2.0], dtype=torch.float64)
    values = {x: float(v) for x, v in zip(xs, point.tolist(), strict=True)}
    for got, want in zip(outs, fn(point), strict=True):
        assert got.shape == tuple(want.shape)
        assert [float(sp.sympify(e).subs(values)) for e in got.reshape(-1).tolist()] == want.reshape(-1).tolist()

    def uses_index(x: torch.Tensor) -> torch.Tensor:
        return x.min(dim=-1).indices.to(x.dtype) * x[0]

    with pytest.raises(UnsupportedGraphError):
        trace_sympy(uses_index, [torch.zeros(3, dtype=torch.float64)], [list(xs[:3])])


def test_trace_flat_flattens_one_output_and_names_what_it_refuses() -> None:
    a, b = sp.symbols("a b", real=True)
    out = trace_flat(lambda x: torch.stack([x[0] * x[1], x.sum()]).reshape(2, 1), [torch.zeros(2)], [[a, b]], 2)
    assert out == [a * b, a + b]
    with pytest.raises(UnsupportedGraphError, match=r"task\.thing gave 2 values, expected 3"):
        trace_flat(lambda x: x * 2, [torch.zeros(2)], [[a, b]], 3, "task.thing")
    with pytest.raises(UnsupportedGraphError, match=r"cannot trace task\.pair: 2 outputs"):
        trace_flat(lambda x: (x, x), [torch.zeros(2)], [[a, b]], None, "task.pair")
    with pytest.raises(UnsupportedGraphError, match=r"cannot trace task\.branch"):
        trace_flat(lambda x: x if float(x[0]) > 0 else -x, [torch.zeros(2)], [[a, b]], None, "task.branch")
