"""The robust filter: known worst cases, the backup-set tightening against references, paths agree, errors."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask
from wrappers import (
    BackupConditions,
    Barrier,
    BatchSafetyFilter,
    CBFSafetyFilter,
    SafetyFilter,
    SafetyFilterConfig,
    VectorCBFSafetyFilter,
)
from wrappers.cbf.backup_drift import drift_rows, lipschitz_drift
from wrappers.cbf.robust import Disturbance, make_disturbance

torch.set_num_threads(1)

DT = 0.05


# --- the 1-D integrator x_dot = u + d, wall at x = 1 (relative degree 1) -------------------------------------------
def _int_f(x: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(x)


def _int_g(x: torch.Tensor) -> torch.Tensor:
    return torch.ones_like(x).unsqueeze(-1)


def _integrator_filter(bound: float, alpha: float = 2.0, backend: str = "auto", eps: float | None = None):
    wall = Barrier(lambda x: 1.0 - x[..., 0], 1, alpha, name="wall")
    cfg = SafetyFilterConfig(disturbance_bound=bound, iss_epsilon=eps, backend=backend)  # type: ignore[arg-type]
    return SafetyFilter(_int_f, _int_g, [wall], [-1.0], [1.0], cfg, state_dim=1)


@pytest.mark.parametrize("backend", ["compiled", "torch"])
def test_integrator_robust_condition_is_the_closed_form(backend: str) -> None:
    """h = 1 - x, grad h^T D = -1: a = alpha h - d_max (robust), a = alpha h - d_max - 1 / eps (with ISS)."""
    d_max, alpha = 0.3, 2.0
    for x in (-0.5, 0.2, 0.9):
        h = 1.0 - x
        _, a, b = _integrator_filter(d_max, alpha, backend).conditions(np.array([x]))
        assert a[0] == pytest.approx(alpha * h - d_max, abs=1e-12) and b[0, 0] == -1.0
        _, a, _ = _integrator_filter(d_max, alpha, backend, eps=0.5).conditions(np.array([x]))
        assert a[0] == pytest.approx(alpha * h - d_max - 1.0 / 0.5, abs=1e-12)
        _, a, _ = _integrator_filter(0.0, alpha, backend).conditions(np.array([x]))
        assert a[0] == pytest.approx(alpha * h, abs=1e-12)


def test_integrator_pushed_at_the_wall_never_crosses_with_the_robust_filter() -> None:
    """d = +d_max every step and a nominal that pushes too: the robust filter keeps h_{k+1} = (1 - alpha dt) h >= 0."""
    d_max, alpha, steps = 0.3, 2.0, 600
    for bound, should_cross in ((d_max, False), (0.0, True)):
        flt = _integrator_filter(bound, alpha)
        x, lowest = np.array([0.0]), math.inf
        for _ in range(steps):
            u, res = flt.filter(x, np.array([1.0]))
            assert np.isfinite(u).all() and res.fallback == "none"
            x = x + DT * (u + d_max)
            lowest = min(lowest, 1.0 - float(x[0]))
        if should_cross:
            assert lowest < 0  # the nominal filter converges to h = -d_max / alpha
            assert 1.0 - float(x[0]) == pytest.approx(-d_max / alpha, abs=1e-6)
        else:
            assert lowest >= 0.0
            assert 1.0 - float(x[0]) == pytest.approx(0.0, abs=1e-6)  # h_k = (1 - alpha dt)^k h_0 -> 0


# --- the double integrator p_dd = u + d (disturbance on the velocity rate), relative degree 2 ----------------------
def _di_f(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), dim=-1)


def _di_g(x: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(x[..., 1])
    return torch.stack((zero, zero + 1.0), dim=-1).unsqueeze(-1)


@pytest.mark.parametrize("backend", ["compiled", pytest.param("torch", marks=pytest.mark.slow)])
def test_double_integrator_relative_degree_two_known_answer(backend: str) -> None:
    """psi_1 = -v + a1 (1 - p); grad psi_1^T D = -1 for D = e_v: the last order loses exactly d_max."""
    a1, a2, d_max = 3.0, 4.0, 0.5
    wall = Barrier(lambda x: 1.0 - x[..., 0], 2, (a1, a2))
    mk = lambda b: SafetyFilter(  # noqa: E731
        _di_f, _di_g, [wall], [-2.0], [2.0], SafetyFilterConfig(disturbance_bound=b, backend=backend),  # type: ignore[arg-type]
        state_dim=2, disturbance_matrix=[[0.0], [1.0]],
    )  # fmt: skip
    robust, nominal = mk(d_max), mk(0.0)
    for p, v in ((0.0, 0.5), (0.5, -0.2), (0.8, 0.3)):
        x = np.array([p, v])
        _, a, b = robust.conditions(x)
        _, a0, b0 = nominal.conditions(x)
        # a = L_f psi_1 + a2 psi_1 = -a1 v + a2 (-v + a1 (1 - p)); b = -1.
        assert a0[0] == pytest.approx(-a1 * v + a2 * (-v + a1 * (1 - p)), abs=1e-12)
        assert a[0] == pytest.approx(a0[0] - d_max, abs=1e-12) and b[0, 0] == b0[0, 0] == -1.0
    # Closed loop, pushed by d = +d_max with a nominal at full throttle: the robust one stays out (small dt).
    dt = 0.002
    for flt, crosses in ((robust, False), (nominal, True)):
        x, lowest = np.array([0.0, 0.5]), math.inf
        for _ in range(4000):
            u, _ = flt.filter(x, np.array([2.0]))
            x = x + dt * np.array([x[1], u[0] + d_max])
            lowest = min(lowest, 1.0 - x[0])
        assert (lowest < -1e-3) if crosses else (lowest >= -1e-6)


# --- the backup-set CBF ----------------------------------------------------------------------------------------------
def _conditions(task: UnicycleTask | QuadrotorRoomTask, backend: str = "auto") -> BackupConditions:
    bs = task.make_backup_spec()
    return BackupConditions(
        task.f, task.g, bs, task.nx, task.nu, task.u_low.numpy(), task.u_high.numpy(), backend=backend
    )  # type: ignore[arg-type]


def _states(task: UnicycleTask | QuadrotorRoomTask, n: int = 6) -> np.ndarray:
    rng = np.random.default_rng(3)
    return np.stack([task.sample_initial_state(rng) for _ in range(n)])


@pytest.mark.parametrize("task", [UnicycleTask(), QuadrotorRoomTask()], ids=["unicycle", "quadrotor"])
def test_backup_tightening_compiled_equals_torch(task: UnicycleTask | QuadrotorRoomTask) -> None:
    dist = Disturbance(0.2, task.disturbance_matrix().numpy(), iss_epsilon=5.0)
    comp, eager = _conditions(task).with_disturbance(dist), _conditions(task, "torch").with_disturbance(dist)
    assert comp.backend == "compiled" and eager.backend == "torch"
    xs = _states(task)
    for got, ref in zip(comp.batch(xs, np.zeros((6, task.nu))), eager.batch(xs, np.zeros((6, task.nu))), strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(comp.lowest(xs), eager.lowest(xs), rtol=1e-9, atol=1e-9)
    us = np.stack([comp.backup_action(x) for x in xs])
    assert comp.rollouts[0].kernel is not None and eager.rollouts[0].kernel is None
    low = comp.rollouts[0].verify(xs, us, dist)
    ref = eager.rollouts[0].verify(xs, us, dist)
    np.testing.assert_allclose(low, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(comp.batch_accepts(xs, us), eager.batch_accepts(xs, us))


def test_unicycle_backup_tightening_is_the_exact_drift() -> None:
    """Position-rate disturbance only shifts the position: drift_k = k dt, rows lose d_max k dt (a: alpha x it)."""
    task = UnicycleTask()
    d_max = 0.1
    nominal = _conditions(task)
    robust = nominal.with_disturbance(Disturbance(d_max, task.disturbance_matrix().numpy()))
    bs = task.make_backup_spec()
    ks = np.array([*bs.sample_steps, bs.steps], dtype=float)
    for x in _states(task):
        h0, a0, b0 = nominal(x, np.zeros(1))
        h, a, b = robust(x, np.zeros(1))
        np.testing.assert_allclose(h, h0 - d_max * ks * DT, atol=1e-12)
        kernel = robust.rollouts[0].kernel
        assert kernel is not None
        proj = kernel.robust_conditions(
            x[None], bs.steps, bs.sample_every, bs.tightening, bs.alpha, robust.m, robust.disturbance.matrix, bs.dt
        )[3][0]
        np.testing.assert_allclose(
            a, a0 - bs.alpha * d_max * ks * DT - d_max * np.linalg.norm(proj, axis=1), atol=1e-12
        )
        np.testing.assert_array_equal(b, b0)
        # The certificate and the verification: d_max steps dt lower, and one step more for the next state.
        np.testing.assert_allclose(robust.lowest(x[None]), nominal.lowest(x[None]) - d_max * bs.steps * DT, atol=1e-12)
        u = nominal.backup_action(x)[None]
        v0 = nominal.rollouts[0].verify(x[None], u, None)
        v = robust.rollouts[0].verify(x[None], u, robust.disturbance)
        np.testing.assert_allclose(v, v0 - d_max * (bs.steps + 1) * DT, atol=1e-12)


def _disturbed_rows(task: QuadrotorRoomTask, x: np.ndarray, kick: tuple[int, int] | None, eps: float) -> np.ndarray:
    """The sampled rows' values along the Euler backup rollout with ``eps`` of ``d`` along ``D e_q`` at step ``i``."""
    bs = task.make_backup_spec()
    matrix = task.disturbance_matrix()
    y = torch.as_tensor(x)
    rows = []
    with torch.no_grad():
        for k in range(1, bs.steps + 1):
            y = y + bs.dt * task.xdot(y, bs.controller(y))
            if kick is not None and kick[0] == k:
                y = y + bs.dt * eps * matrix[:, kick[1]]
            if k % bs.sample_every == 0:
                rows.append(task.constraints(y))
        rows.append(task.backup_terminal(y))
    return torch.cat(rows).numpy()


def test_quadrotor_backup_drift_and_projections_against_finite_differences() -> None:
    """drift_j = dt sum_i ||d h_j / d(dt d_i)||: each term by central differences of a kicked rollout."""
    task = QuadrotorRoomTask()
    robust = _conditions(task).with_disturbance(Disturbance(1.0, task.disturbance_matrix().numpy()))
    x = _states(task, 1)[0]
    kernel, bs = robust.rollouts[0].kernel, robust.backup_set
    assert kernel is not None
    _, _, _, proj, drift = kernel.robust_conditions(
        x[None], bs.steps, bs.sample_every, bs.tightening, bs.alpha, robust.m, task.disturbance_matrix().numpy(), bs.dt
    )
    eps, steps, nd = 1e-6, task.BACKUP_STEPS, 2
    terms = np.zeros((robust.m, steps))
    for i in range(1, steps + 1):
        grad = np.stack(
            [
                (_disturbed_rows(task, x, (i, q), eps) - _disturbed_rows(task, x, (i, q), -eps)) / (2 * eps)
                for q in range(nd)
            ],
            axis=1,
        )  # d value / d d_q at step i, (m, nd): dt G Phi(k, i) D
        terms[:, i - 1] = np.linalg.norm(grad, axis=1)
    np.testing.assert_allclose(drift[0], terms.sum(1), rtol=1e-5, atol=1e-7)
    # The projections: the gradient of each row with respect to x along D.
    matrix = task.disturbance_matrix().numpy()
    fd = np.stack(
        [
            (robust.gradients(x + eps * matrix[:, q])[0] - robust.gradients(x - eps * matrix[:, q])[0]) / (2 * eps)
            for q in range(nd)
        ],
        axis=1,
    )
    np.testing.assert_allclose(proj[0], fd, rtol=1e-5, atol=1e-6)


def test_drift_rows_eager_is_the_reference_of_the_kernel() -> None:
    task = QuadrotorRoomTask()
    cond = _conditions(task)
    matrix = task.disturbance_matrix()
    xs = _states(task, 3)
    rollout = cond.rollouts[0]
    values, proj, drift = drift_rows(
        rollout.closed_step, cond.backup_set, rollout.terminal, torch.as_tensor(xs), matrix, False, False
    )
    assert rollout.kernel is not None
    h, _, _, p, w = rollout.kernel.robust_conditions(
        xs, task.BACKUP_STEPS, task.BACKUP_SAMPLE_EVERY, 0.0, 1.0, cond.m, matrix.numpy(), task.dt
    )
    np.testing.assert_allclose(values.numpy(), h, atol=1e-10)
    np.testing.assert_allclose(proj.numpy(), p, atol=1e-10)
    np.testing.assert_allclose(drift.numpy(), w, atol=1e-10)


def test_lipschitz_bound_is_the_euler_gronwall_sum() -> None:
    d = lipschitz_drift(0.0, 0.1, DT, 8)
    np.testing.assert_allclose(d, 0.1 * DT * np.arange(9), atol=1e-15)  # L = 0: the shift alone
    d = lipschitz_drift(1.0, 0.1, DT, 8)
    assert d[-1] == pytest.approx(0.1 * ((1 + DT) ** 8 - 1), rel=1e-12) and d[-1] <= 0.1 * (math.exp(0.4) - 1)
    with pytest.raises(ValueError, match="lipschitz"):
        lipschitz_drift(-1.0, 0.1, DT, 8)


# --- the filters: paths agree, nominal unchanged, fallback ---------------------------------------------------------
@pytest.mark.parametrize(
    ("env_id", "bound", "form"),
    [
        ("SafeNav/Unicycle-v0", 0.1, "backup"),
        ("SafeNav/QuadrotorRoom-v0", 0.5, "backup"),
        ("SafeNav/QuadrotorRoom-v0", 0.5, "exact"),
        ("SafeNav/Unicycle-v0", 0.1, "paper"),
    ],
)
def test_single_filter_equals_batched_filter_with_the_tightening(env_id: str, bound: float, form: str) -> None:
    env = gym.make(env_id, barrier_form=form)
    flt = CBFSafetyFilter(env, config=SafetyFilterConfig(disturbance_bound=bound)).filter
    task = env.unwrapped.task  # type: ignore[attr-defined]
    assert flt.disturbance is not None
    np.testing.assert_array_equal(flt.disturbance.matrix, task.disturbance_matrix().numpy())
    rng = np.random.default_rng(0)
    xs = np.stack([task.sample_initial_state(rng) for _ in range(40)])
    us = rng.uniform(task.u_low.numpy(), task.u_high.numpy(), size=(40, task.nu))
    ub, res = BatchSafetyFilter(flt).filter(xs, us)
    for i in range(40):
        flt.reset_episode()  # 40 unrelated states, as the batch's 40 episodes (several backups remember their choice)
        u, r = flt.filter(xs[i], us[i])
        np.testing.assert_allclose(u, ub[i], atol=1e-9)
        assert r.status == res.status[i] and r.fallback == res.fallback[i] and r.backup == res.item(i).backup
        np.testing.assert_allclose(r.condition_values, res.condition_values[i], atol=1e-9)


@pytest.mark.parametrize("env_id", ["SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"])
def test_zero_bound_is_the_nominal_filter_bitwise(env_id: str) -> None:
    env = gym.make(env_id)
    task = env.unwrapped.task  # type: ignore[attr-defined]
    before = CBFSafetyFilter(env).filter
    zero = CBFSafetyFilter(env, config=SafetyFilterConfig(disturbance_bound=0.0)).filter
    assert zero.disturbance is None and type(zero.evaluator()) is type(before.evaluator())
    assert getattr(zero.evaluator(), "disturbance", None) is None
    rng = np.random.default_rng(1)
    for _ in range(30):
        x = task.sample_initial_state(rng)
        u_nom = rng.uniform(task.u_low.numpy(), task.u_high.numpy())
        u0, r0 = before.filter(x, u_nom)
        u1, r1 = zero.filter(x, u_nom)
        np.testing.assert_array_equal(u0, u1)
        np.testing.assert_array_equal(r0.condition_values, r1.condition_values)
        assert r0.status == r1.status


def test_robust_infeasible_falls_back_to_the_backup_flagged_never_nan() -> None:
    """A bound the backup cannot absorb: the QP is infeasible or uncertified; the backup action, finite, flagged."""
    env = gym.make("SafeNav/Unicycle-v0")
    flt = CBFSafetyFilter(env, config=SafetyFilterConfig(disturbance_bound=3.0)).filter
    task = env.unwrapped.task  # type: ignore[attr-defined]
    x = task.head_on_state(0.5)
    u, res = flt.filter(x, np.array([-4.0]))
    assert res.fallback == "backup" and res.status in ("backup", "uncertified")
    np.testing.assert_array_equal(u, task.u_high.numpy())
    assert np.isfinite(u).all()


def test_vector_wrapper_takes_the_task_disturbance() -> None:
    envs = VectorCBFSafetyFilter(
        gym.make_vec("SafeNav/QuadrotorRoom-v0", num_envs=2), config=SafetyFilterConfig(disturbance_bound=0.5)
    )
    dist = envs.filter.single.disturbance
    assert dist is not None and dist.bound == 0.5 and dist.matrix.shape == (6, 2)


# --- errors ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"disturbance_bound": -0.1}, "disturbance_bound"),
        ({"disturbance_bound": math.nan}, "disturbance_bound"),
        ({"disturbance_bound": math.inf}, "disturbance_bound"),
        ({"disturbance_bound": True}, "disturbance_bound"),
        ({"iss_epsilon": 0.0}, "iss_epsilon"),
        ({"iss_epsilon": -1.0}, "iss_epsilon"),
        ({"iss_epsilon": math.nan}, "iss_epsilon"),
    ],
)
def test_config_rejects_bad_robust_settings(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SafetyFilterConfig(**kwargs)


@pytest.mark.parametrize(
    ("matrix", "match"),
    [
        ([1.0, 0.0], r"shape \(1, nd\)|shape \(nx, nd\)"),
        ([[1.0], [0.0]], r"shape \(1, nd\)"),
        (np.zeros((1, 0)), "nd >= 1"),
        ([[math.nan]], "finite"),
    ],
)
def test_filter_rejects_a_bad_disturbance_matrix(matrix: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        wall = Barrier(lambda x: 1.0 - x[..., 0], 1, 2.0)
        SafetyFilter(_int_f, _int_g, [wall], [-1.0], [1.0], SafetyFilterConfig(disturbance_bound=0.1), state_dim=1,
                     disturbance_matrix=matrix)  # fmt: skip


def test_robust_config_needs_conditions_that_can_be_tightened() -> None:
    class Plain:
        m, nx, backend = 1, 1, "custom"

        def __call__(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return np.ones(1), np.ones(1), np.ones((1, 1))

    with pytest.raises(ValueError, match="with_disturbance"):
        SafetyFilter(_int_f, _int_g, [], [-1.0], [1.0], SafetyFilterConfig(disturbance_bound=0.1), conditions=Plain())
    with pytest.raises(ValueError, match="disturbance_bound"):
        Disturbance(-1.0, np.eye(1))
    with pytest.raises(ValueError, match="nominal filter is None"):
        Disturbance(0.0, np.eye(1))
    assert make_disturbance(0.0, None, None, None) is None
    with pytest.raises(ValueError, match="Disturbance with a"):
        _conditions(UnicycleTask()).with_disturbance(Disturbance(0.1, np.eye(2)))
