"""The batched filter equals the single one state by state: SafeNav backup sets and HOCBFs, a user system, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask
from wrappers import BackupConditions, Barrier, BatchSafetyFilter, SafetyFilter, SafetyFilterConfig
from wrappers.cbf.qp import BoxQP, project_2d, project_2d_batch

torch.set_num_threads(1)


def _filter(task: UnicycleTask | QuadrotorRoomTask, **cfg: object) -> SafetyFilter:
    """The filter the env's wrapper builds for ``task`` (its backup set, else its barriers)."""
    lo, hi = task.u_low.numpy(), task.u_high.numpy()
    config = SafetyFilterConfig(**cfg)  # type: ignore[arg-type]
    bs = task.backup_spec()
    if bs is None:
        return SafetyFilter(task.f, task.g, task.barriers(), lo, hi, config, state_dim=task.nx)
    cond = BackupConditions(task.f, task.g, bs, task.nx, task.nu, lo, hi)
    return SafetyFilter(task.f, task.g, [], lo, hi, config, conditions=cond)


def _unicycle_states(task: UnicycleTask, rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform in the certified box, the head-on line (``y = 0``, heading at the obstacle; too close ones
    are infeasible), exactly away from it, and on the obstacle's surface."""
    lo, hi = task.certified_box()
    c, r = task.obstacle_center.numpy(), task.obstacle_radius
    head_on = np.stack([task.head_on_state(d) for d in np.linspace(r + 0.01, 1.2, 24)])
    away = head_on.copy()
    away[:, 2] = math.pi
    angle = rng.uniform(-math.pi, math.pi, 8)
    surface = np.c_[c[0] + r * np.cos(angle), c[1] + r * np.sin(angle), rng.uniform(-math.pi, math.pi, 8)]
    return np.concatenate((rng.uniform(lo, hi, (n, 3)), head_on, away, surface))


def _quadrotor_states(task: QuadrotorRoomTask, rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform in the certified box (mostly uncertified: backup and infeasible steps) and certified starts."""
    lo, hi = task.certified_box()
    certified = np.stack([task.sample_certified_state(rng) for _ in range(16)])
    return np.concatenate((rng.uniform(lo, hi, (n, 6)), certified))


def _nominals(task: UnicycleTask | QuadrotorRoomTask, rng: np.random.Generator, n: int) -> np.ndarray:
    lo, hi = task.u_low.numpy(), task.u_high.numpy()
    u = rng.uniform(lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo), (n, task.nu))  # a third outside the box
    u[: n // 8] = 0.0  # straight ahead / no thrust: the symmetric head-on input
    return u


def _assert_same(flt: SafetyFilter, xs: np.ndarray, us: np.ndarray, atol: float = 1e-9) -> dict[str, int]:
    """The batched call against one single call per state: inputs, statuses, fallbacks, flags, report."""
    batch = BatchSafetyFilter(flt)
    u_b, res = batch.filter(xs, us)
    assert u_b.shape == us.shape and u_b.dtype == np.float64 and len(res) == xs.shape[0]
    assert np.all(np.isfinite(u_b)) and np.all(u_b >= flt.u_low) and np.all(u_b <= flt.u_high)
    counts: dict[str, int] = {}
    for i, (x, u) in enumerate(zip(xs, us, strict=True)):
        u_s, single = flt.filter(x, u)
        item = res.item(i)
        np.testing.assert_allclose(u_b[i], u_s, rtol=0, atol=atol, err_msg=f"state {i}: {x.tolist()}")
        assert (item.status, item.fallback, item.infeasible, item.active) == (
            single.status,
            single.fallback,
            single.infeasible,
            single.active,
        ), f"state {i}: {x.tolist()} nominal {u.tolist()}"
        np.testing.assert_allclose(item.slack, single.slack, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(item.barrier_values, single.barrier_values, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(item.condition_values, single.condition_values, rtol=1e-7, atol=1e-7)
        counts[single.status] = counts.get(single.status, 0) + 1
        counts["infeasible"] = counts.get("infeasible", 0) + single.infeasible
    return counts


def test_unicycle_backup_set_equals_the_single_filter() -> None:
    task = UnicycleTask()
    rng = np.random.default_rng(0)
    xs = _unicycle_states(task, rng, 200)
    counts = _assert_same(_filter(task), xs, _nominals(task, rng, xs.shape[0]))
    # Every branch is exercised: the clipped nominal, the interval, infeasible -> backup, verification -> backup.
    assert all(counts.get(k, 0) > 0 for k in ("inactive", "closed_form", "backup", "uncertified")), counts


def test_quadrotor_backup_set_equals_the_single_filter() -> None:
    task = QuadrotorRoomTask()
    rng = np.random.default_rng(1)
    xs = _quadrotor_states(task, rng, 150)
    counts = _assert_same(_filter(task), xs, _nominals(task, rng, xs.shape[0]))
    assert all(counts.get(k, 0) > 0 for k in ("inactive", "solved", "backup", "uncertified")), counts


@pytest.mark.parametrize(
    ("form", "mode"), [("exact", "joint"), ("exact", "sequential"), ("paper", "joint"), ("torque_aware", "joint")]
)
def test_quadrotor_hocbf_equals_the_single_filter(form: str, mode: str) -> None:
    """Explicit barriers (least-violation fallback, frozen-input linearisation, the prioritised QPs)."""
    task = QuadrotorRoomTask(barrier_form=form)  # type: ignore[arg-type]
    rng = np.random.default_rng(2)
    xs = _quadrotor_states(task, rng, 100)
    counts = _assert_same(_filter(task, mode=mode), xs, _nominals(task, rng, xs.shape[0]), atol=1e-8)
    assert 0 < counts["infeasible"] < xs.shape[0], counts
    assert any(("solved" in s or "closed_form" in s) for s in counts), counts


def test_unicycle_paper_barrier_equals_the_single_filter() -> None:
    task = UnicycleTask(barrier_form="paper")
    rng = np.random.default_rng(3)
    xs = _unicycle_states(task, rng, 150)
    counts = _assert_same(_filter(task), xs, _nominals(task, rng, xs.shape[0]))
    assert counts.get("closed_form", 0) > 0 and counts.get("inactive", 0) > 0, counts


def test_osqp_path_equals_the_single_filter() -> None:
    """``closed_form=False``: every active two-input QP goes to OSQP, one state at a time, as in the single filter."""
    task = QuadrotorRoomTask(barrier_form="exact")
    rng = np.random.default_rng(4)
    xs = _quadrotor_states(task, rng, 40)
    counts = _assert_same(_filter(task, closed_form=False), xs, _nominals(task, rng, xs.shape[0]), atol=1e-6)
    assert counts.get("solved", 0) > 0, counts


# --- a user system that is not SafeNav's --------------------------------------------------------------------------
def _di_f(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), -1)


def _di_g(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((torch.zeros_like(x[..., 0]), torch.ones_like(x[..., 0])), -1).unsqueeze(-1)


def test_double_integrator_wall_equals_the_single_filter() -> None:
    """``p_dot = v``, ``v_dot = a``, ``|a| <= 1``, one hand-written HOCBF ``h = 1 - p`` of relative degree 2."""
    wall = Barrier(lambda x: 1.0 - x[..., 0], 2, (2.0, 2.0), name="wall")
    flt = SafetyFilter(_di_f, _di_g, [wall], [-1.0], [1.0], state_dim=2)
    rng = np.random.default_rng(5)
    xs = np.c_[rng.uniform(-1.0, 1.2, 300), rng.uniform(-2.0, 2.0, 300)]
    counts = _assert_same(flt, xs, rng.uniform(-2, 2, (300, 1)))
    assert counts["infeasible"] > 0 and counts.get("closed_form", 0) > 0, counts


def _f3(x: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(x)


def _g3(x: torch.Tensor) -> torch.Tensor:
    return torch.eye(3, dtype=x.dtype).expand(*x.shape[:-1], 3, 3)


def test_three_inputs_use_osqp_per_state_and_equal_the_single_filter() -> None:
    """``x_dot = u`` in 3-D, two halfspaces and the box: the general QP path (OSQP per state), the slack fallback."""
    walls = [
        Barrier(lambda x: 1.0 - x[..., 0] - x[..., 1], 1, 1.0, name="a"),
        Barrier(lambda x: 1.0 + x[..., 2] - 0.5 * x[..., 0], 1, 2.0, name="b"),
    ]
    flt = SafetyFilter(_f3, _g3, walls, [-1.0] * 3, [1.0] * 3, SafetyFilterConfig(weights=(1.0, 2.0, 3.0)), state_dim=3)
    rng = np.random.default_rng(6)
    xs = rng.uniform(-3, 3, (120, 3))
    counts = _assert_same(flt, xs, rng.uniform(-2, 2, (120, 3)), atol=1e-6)
    assert counts.get("solved", 0) > 0 and counts.get("slack", 0) > 0, counts


def test_non_finite_conditions_are_flagged_never_nan() -> None:
    """A barrier that is NaN at some states: flagged infeasible with the declared safe input (never the nominal),
    as the single filter does."""
    root = Barrier(lambda x: torch.sqrt(x[..., 0]) - 0.5, 2, 1.0, name="root")
    cfg = SafetyFilterConfig(safe_action=(-0.25,))
    flt = SafetyFilter(_di_f, _di_g, [root], [-1.0], [1.0], cfg, state_dim=2, probe_states=np.array([[1.0, 0.5]]))
    xs = np.array([[-1.0, 0.0], [1.0, -3.0], [4.0, 1.0]])
    with pytest.warns(RuntimeWarning, match=r"x = \[-1\.0, 0\.0\].*root"):
        u, res = BatchSafetyFilter(flt).filter(xs, np.array([[2.0], [0.5], [-0.3]]))
    assert res.status[0] == "nonfinite_condition" and res.fallback[0] == "safe_action" and res.infeasible[0]
    assert u[0, 0] == -0.25 and res.slack[0] == math.inf and np.all(np.isfinite(u))
    _assert_same(flt, xs, np.array([[2.0], [0.5], [-0.3]]))


# --- the batched pieces ---------------------------------------------------------------------------------------------
def test_project_2d_batch_equals_one_problem_at_a_time_and_osqp() -> None:
    """Packing and padding change nothing: each problem's answer is the one-problem call's, and OSQP's optimum."""
    rng = np.random.default_rng(7)
    lo, hi = np.array([0.0, -1.0]), np.array([19.62, 1.0])
    w = np.array([1.0, 30.0])
    n, k = 400, 8
    b = rng.standard_normal((n, k, 2)) * rng.uniform(0.1, 10, (n, k, 1))
    c = rng.standard_normal((n, k)) * 5
    c[: n // 2, 3:] = -1e3  # rows that hold on the whole box: dropped, differently per problem
    ref = rng.uniform(lo - 5, hi + 5, (n, 2))
    u, ok = project_2d_batch(w, ref, b, c, lo, hi)
    osqp_qp = BoxQP(k, w, lo, hi, SafetyFilterConfig(closed_form=False, eps_abs=1e-9, eps_rel=1e-9))
    for i in range(n):
        one = project_2d(w, ref[i], b[i], c[i], lo, hi)
        assert (one is not None) == ok[i]
        ref_u, status = osqp_qp.solve(b[i], c[i], ref[i])
        if one is None:
            assert status == "slack"
            continue
        np.testing.assert_allclose(u[i], one, rtol=0, atol=1e-12)
        cost = [float((v - ref[i]) @ (w * (v - ref[i]))) for v in (one, ref_u)]
        assert cost[0] <= cost[1] + 1e-6 * (1 + cost[1])
    assert 50 < ok.sum() < n - 50


@pytest.mark.parametrize("task", [UnicycleTask(), QuadrotorRoomTask()], ids=["unicycle", "quadrotor"])
def test_batched_verification_and_backup_action_equal_the_single_ones(task: UnicycleTask | QuadrotorRoomTask) -> None:
    cond = _filter(task).evaluator()
    assert isinstance(cond, BackupConditions)
    rng = np.random.default_rng(8)
    lo, hi = task.certified_box()
    xs = rng.uniform(lo, hi, (200, task.nx))
    us = rng.uniform(task.u_low.numpy(), task.u_high.numpy(), (200, task.nu))
    ok = cond.batch_accepts(xs, us)
    assert ok.dtype == bool and 0 < ok.sum() < 200
    assert ok.tolist() == [cond.accepts(x, u) for x, u in zip(xs, us, strict=True)]
    assert np.array_equal(ok, cond.certified(cond.next_state(xs, us)))
    np.testing.assert_array_equal(cond.batch_backup_action(xs), np.stack([cond.backup_action(x) for x in xs]))


def test_empty_batch_and_bad_inputs() -> None:
    flt = _filter(UnicycleTask())
    batch = BatchSafetyFilter(flt)
    u, res = batch.filter(np.zeros((0, 3)), np.zeros((0, 1)))
    assert u.shape == (0, 1) and len(res) == 0
    x, u_nom = np.array([[-0.8, 0.1, 0.0]]), np.array([[1.0]])
    with pytest.raises(ValueError, match=r"x \(the states\) must have shape"):
        batch.filter(x[0], u_nom)
    with pytest.raises(ValueError, match="u_nom must have shape"):
        batch.filter(x, np.zeros((2, 1)))
    with pytest.raises(ValueError, match="finite"):
        batch.filter(x, np.array([[np.nan]]))
    with pytest.raises(ValueError, match="finite"):
        batch.filter(np.array([[np.inf, 0.0, 0.0]]), u_nom)
    with pytest.raises(ValueError, match="needs a SafetyFilter"):
        BatchSafetyFilter(object())  # type: ignore[arg-type]
    wall = Barrier(lambda x: 1.0 - x[..., 0], 2, 2.0)
    with pytest.raises(ValueError, match="state_dim"):
        BatchSafetyFilter(SafetyFilter(_di_f, _di_g, [wall], [-1.0], [1.0]))
    assert BatchSafetyFilter(SafetyFilter(_di_f, _di_g, [wall], [-1.0], [1.0]), state_dim=2).nx == 2
