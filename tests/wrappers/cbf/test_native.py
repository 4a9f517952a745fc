"""The compiled backup rollout equals eager autograd; the exact two-input QP equals OSQP; the filter's verification."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask
from wrappers import BackupConditions, CBFSafetyFilter, SafetyFilter, SafetyFilterConfig
from wrappers.cbf.qp import BoxQP, project_2d

torch.set_num_threads(1)


def _states(task: object, n: int, rng: np.random.Generator) -> np.ndarray:
    if isinstance(task, UnicycleTask):
        return np.c_[rng.uniform(-1.2, 1.0, (n, 2)), rng.uniform(-math.pi, math.pi, n)]
    return np.c_[
        rng.uniform(-0.9, 0.9, n),
        rng.uniform(0.1, 1.9, n),
        math.pi / 2 + rng.uniform(-1.5, 1.5, n),
        rng.uniform(-2, 2, (n, 2)),
        rng.uniform(-2, 2, n),
    ]


def _pair(task: UnicycleTask | QuadrotorRoomTask) -> tuple[BackupConditions, BackupConditions]:
    bs = task.make_backup_spec()
    lo, hi = task.u_low.numpy(), task.u_high.numpy()
    compiled = BackupConditions(task.f, task.g, bs, task.nx, task.nu, lo, hi)
    eager = BackupConditions(task.f, task.g, bs, task.nx, task.nu, lo, hi, backend="torch")
    return compiled, eager


@pytest.mark.parametrize("task", [UnicycleTask(), QuadrotorRoomTask()], ids=["unicycle", "quadrotor"])
def test_compiled_rollout_equals_eager_autograd(task: UnicycleTask | QuadrotorRoomTask) -> None:
    compiled, eager = _pair(task)
    assert compiled.backend == "compiled" and eager.backend == "torch"
    rng = np.random.default_rng(0)
    xs = _states(task, 12, rng)
    us = rng.uniform(task.u_low.numpy(), task.u_high.numpy(), (12, task.nu))
    for got, ref in zip(compiled.batch(xs, us), eager.batch(xs, us), strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(compiled.lowest(xs), eager.lowest(xs), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(compiled.next_state(xs, us), eager.next_state(xs, us), atol=1e-13)
    for x, u in zip(xs, us, strict=True):
        np.testing.assert_allclose(compiled.backup_action(x), eager.backup_action(x), atol=1e-12)
        assert compiled.accepts(x, u) == eager.accepts(x, u)
        np.testing.assert_allclose(compiled(x, u)[1], eager(x, u)[1], rtol=1e-9, atol=1e-9)


def test_lowest_is_the_minimum_over_the_whole_rollout() -> None:
    """Known answer: the eager rollout's own minimum over every step and the backup set's rows."""
    task = QuadrotorRoomTask()
    compiled, eager = _pair(task)
    x = np.array([0.3, 0.6, 1.4, 1.2, -0.8, 0.5])
    traj = torch.as_tensor(eager.rollout(x))
    expected = (
        min(float(task.constraints(traj).min()), float(task.backup_terminal(traj[-1]).min())) - task.BACKUP_TIGHTENING
    )
    assert compiled.lowest(x[None])[0] == pytest.approx(expected, abs=1e-12)
    assert bool(compiled.certified(x[None])[0]) == (expected >= 0)


def test_project_2d_equals_osqp_on_random_qps() -> None:
    rng = np.random.default_rng(4)
    lo, hi = np.array([0.0, -1.0]), np.array([19.62, 1.0])
    w = np.array([1.0, 30.0])
    osqp_qp = BoxQP(6, w, lo, hi, SafetyFilterConfig(closed_form=False, eps_abs=1e-9, eps_rel=1e-9))
    feasible = infeasible = 0
    for _ in range(300):
        b = rng.standard_normal((6, 2)) * rng.uniform(0.1, 10, (6, 1))
        c = rng.standard_normal(6) * 5
        ref = rng.uniform(lo - 5, hi + 5)
        got = project_2d(w, ref, b, c, lo, hi)
        ref_u, status = osqp_qp.solve(b, c, ref)
        if got is None:
            infeasible += 1
            assert status == "slack"
            continue
        feasible += 1
        assert status == "solved"
        assert np.all(b @ got >= c - 1e-7 * (1 + np.abs(c))) and np.all(got >= lo) and np.all(got <= hi)
        c_got, c_osqp = (float((u - ref) @ (w * (u - ref))) for u in (got, ref_u))
        assert c_got <= c_osqp + 1e-6 * (1 + c_osqp)
    assert feasible > 30 and infeasible > 30


def test_project_2d_one_input_and_errors() -> None:
    lo, hi = np.array([-1.0]), np.array([1.0])
    u = project_2d(np.ones(1), np.array([0.0]), np.array([[2.0]]), np.array([1.0]), lo, hi)
    np.testing.assert_allclose(u, [0.5])
    assert project_2d(np.ones(1), np.zeros(1), np.array([[1.0]]), np.array([2.0]), -np.ones(1), np.ones(1)) is None
    with pytest.raises(ValueError, match="at most 2 inputs"):
        project_2d(np.ones(3), np.zeros(3), np.ones((1, 3)), np.zeros(1), -np.ones(3), np.ones(3))


# --- the filter: verification, fallbacks, info ------------------------------------------------------------------------
def _filter(task: UnicycleTask | QuadrotorRoomTask, **cfg: object) -> SafetyFilter:
    cond, _ = _pair(task)
    lo, hi = task.u_low.numpy(), task.u_high.numpy()
    return SafetyFilter(task.f, task.g, [], lo, hi, SafetyFilterConfig(**cfg), conditions=cond)  # type: ignore[arg-type]


def test_verification_replaces_an_uncertified_qp_action_by_the_backup() -> None:
    """Random nominal actions from certified states: the applied action always leads to a certified state or is
    the backup action; without verification some QP actions leave the certified set."""
    task = QuadrotorRoomTask()
    flt, loose = _filter(task), _filter(task, verify=False)
    cond = flt._conditions
    assert flt.uses_backup and loose.uses_backup
    rng = np.random.default_rng(2)
    statuses: dict[str, int] = {}
    left = 0
    for _ in range(200):
        x = task.sample_initial_state(rng)
        u_nom = rng.uniform(task.u_low.numpy(), task.u_high.numpy())
        u, res = flt.filter(x, u_nom)
        statuses[res.status] = statuses.get(res.status, 0) + 1
        if res.fallback == "backup":
            np.testing.assert_array_equal(u, cond.backup_action(x))  # type: ignore[union-attr]
        else:
            assert cond.accepts(x, u)  # type: ignore[union-attr]
        u_loose, res_loose = loose.filter(x, u_nom)
        assert res_loose.status != "uncertified"
        left += not cond.accepts(x, u_loose)  # type: ignore[union-attr]
    assert statuses.get("uncertified", 0) > 0 and left > 0, statuses


def test_infeasible_gets_the_backup_flagged_and_never_nan() -> None:
    task = UnicycleTask()
    flt = _filter(task)
    x = np.array([-0.3, 0.0, 0.0])  # too close head-on: no input satisfies every condition
    u, res = flt.filter(x, np.zeros(1))
    assert res.infeasible and res.status == "backup" and res.fallback == "backup" and u[0] == 4.0
    u, res = flt.filter(np.array([-0.3, 0.0, 1e200]), np.zeros(1))  # a rollout that overflows
    assert np.all(np.isfinite(u)) and res.fallback == "backup"
    plain = _filter(task, infeasible_fallback="least_violation")
    assert not plain.uses_backup
    _, res = plain.filter(x, np.zeros(1))
    assert res.infeasible and res.fallback == "least_violation"


@pytest.mark.parametrize("env_id", ["SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"])
def test_wrapper_builds_the_default_backup_filter_and_reports_its_fallbacks(env_id: str) -> None:
    env = CBFSafetyFilter(gym.make(env_id, terminate_on_collision=False))
    assert env.filter.uses_backup and env.filter.backend == "compiled"
    _, info = env.reset(seed=3)
    rng = np.random.default_rng(3)
    seen: set[str] = set()
    for _ in range(40):
        _, _, _, trunc, info = env.step(rng.uniform(env.action_space.low, env.action_space.high))
        assert info["cbf_fallback"] in ("none", "backup", "blend") and isinstance(info["cbf_status"], str)
        assert not info["unsafe"]
        seen.add(info["cbf_fallback"])
        if trunc:
            break
    paper = CBFSafetyFilter(gym.make(env_id, barrier_form="paper"))
    assert not paper.filter.uses_backup


def test_wrapper_argument_errors() -> None:
    env = gym.make("SafeNav/Unicycle-v0")
    task = env.unwrapped.task  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="not both"):
        CBFSafetyFilter(env, f=task.f, g=task.g, barriers=task.barriers(), backup_set=task.make_backup_spec())
    with pytest.raises(ValueError, match="state_dim"):
        CBFSafetyFilter(env, f=task.f, g=task.g, backup_set=task.make_backup_spec())
    flt = CBFSafetyFilter(env, f=task.f, g=task.g, backup_set=task.make_backup_spec(), state_dim=3)
    assert flt.filter.uses_backup
    with pytest.raises(ValueError, match="backend"):
        BackupConditions(task.f, task.g, task.make_backup_spec(), 3, 1, backend="cuda")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="verify"):
        SafetyFilterConfig(verify=1)  # type: ignore[arg-type]


def test_scalar_input_interval_equals_osqp() -> None:
    """Several conditions on the unicycle's one input: the interval closed form equals OSQP's solution."""
    task = UnicycleTask()
    fast = _filter(task, verify=False)
    slow = _filter(task, verify=False, closed_form=False)
    rng = np.random.default_rng(5)
    solved = 0
    for x in _states(task, 300, rng):
        u_nom = rng.uniform(-4, 4, 1)
        u1, r1 = fast.filter(x, u_nom)
        u2, r2 = slow.filter(x, u_nom)
        assert r1.infeasible == r2.infeasible
        if not r1.infeasible:
            np.testing.assert_allclose(u1, u2, atol=1e-5)
            solved += r1.status == "closed_form"
    assert solved > 5
