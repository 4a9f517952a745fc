"""The CBF-QP safety filter: QP correctness, modes, infeasibility, forward invariance, bad inputs."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask
from wrappers import Barrier, NonFiniteConditionError, SafetyFilter, SafetyFilterConfig

torch.set_num_threads(1)


# --- a tiny linear system with known answers ---------------------------------------------------------------------
def _f2(x: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(x)


def _g2(x: torch.Tensor) -> torch.Tensor:
    return torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2)


def _halfspace(n: np.ndarray, d: float) -> Barrier:
    """h(x) = d - n.x on x_dot = u: condition -n.u + alpha (d - n.x) >= 0."""
    nt = torch.as_tensor(n)
    return Barrier(lambda x: d - (x * nt.to(x)).sum(-1), 1, 1.0, name=f"n={n.tolist()}")


def test_qp_equals_analytic_projection_single_constraint() -> None:
    """Closed form and OSQP both equal the weighted halfspace projection when no bound is active."""
    rng = np.random.default_rng(0)
    w = (1.0, 4.0)
    for _ in range(30):
        n = rng.standard_normal(2)
        barrier = _halfspace(n, 0.5)
        x, u_nom = rng.standard_normal(2), rng.standard_normal(2) * 3
        flt_cf = SafetyFilter(_f2, _g2, [barrier], [-100, -100], [100, 100], SafetyFilterConfig(weights=w), state_dim=2)
        flt_qp = SafetyFilter(
            _f2, _g2, [barrier], [-100, -100], [100, 100], SafetyFilterConfig(weights=w, closed_form=False), state_dim=2
        )
        a = 0.5 - n @ x
        b = -n
        winv_b = b / np.array(w)
        lam = max(0.0, -(a + b @ u_nom) / (b @ winv_b))
        expected = u_nom + lam * winv_b
        u_cf, r_cf = flt_cf.filter(x, u_nom)
        u_qp, r_qp = flt_qp.filter(x, u_nom)
        np.testing.assert_allclose(u_cf, expected, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(u_qp, expected, rtol=1e-6, atol=1e-6)
        assert r_cf.active == (lam > 1e-7) and not r_cf.infeasible
        if lam > 1e-6:
            assert r_cf.status == "closed_form" and r_qp.status == "solved"


def test_qp_margin_tightens_every_condition_by_its_value() -> None:
    """``qp_margin = 0.3`` on ``h = 1 - x_1``, ``x = 0``: the condition ``1 - u_1 >= 0.3`` gives ``u_1 = 0.7``."""
    barrier = _halfspace(np.array([1.0, 0.0]), 1.0)
    flt = SafetyFilter(_f2, _g2, [barrier], [-5, -5], [5, 5], SafetyFilterConfig(qp_margin=0.3), state_dim=2)
    u, res = flt.filter(np.zeros(2), np.array([2.0, 0.5]))
    np.testing.assert_allclose(u, [0.7, 0.5], atol=1e-12)
    np.testing.assert_allclose(res.condition_values, [0.0], atol=1e-12)  # a + b u - qp_margin
    assert res.active and not res.infeasible and res.slack == 0.0


def _task(name: str) -> UnicycleTask | QuadrotorRoomTask:
    return UnicycleTask() if name == "unicycle" else QuadrotorRoomTask(barrier_form=name[len("quad_") :])


@functools.cache
def _starts(name: str, n: int, seed: int) -> np.ndarray:
    """The first ``n`` starts ``sample_initial_state`` draws from ``default_rng(seed)``, one after another.

    Drawn as the vector env draws them (``safe_nav_envs.envs.starts``): the candidates in the
    order the rejection loop draws them, tested in one batched ``initial_accepted`` call, the
    accepted ones in order (the quadrotor's one-at-a-time loop takes seconds for 150 starts).
    """
    task = _task(name)
    rng = np.random.default_rng(seed)
    if not task.batched_starts:
        return np.stack([task.sample_initial_state(rng) for _ in range(n)])
    starts: list[np.ndarray] = []
    while len(starts) < n:
        candidates = np.stack([task.initial_candidate(rng) for _ in range(4 * n)])
        starts += list(candidates[task.initial_accepted(torch.as_tensor(candidates)).numpy()])
    return np.stack(starts[:n])


def test_batched_starts_are_the_samplers_own() -> None:
    for name in ("unicycle", "quad_exact"):
        rng = np.random.default_rng(1)
        np.testing.assert_array_equal(_starts(name, 5, 1), [_task(name).sample_initial_state(rng) for _ in range(5)])


@pytest.mark.parametrize("task_name", ["unicycle", "quad_paper", "quad_exact", "quad_torque_aware"])
@pytest.mark.parametrize("mode", ["joint", "sequential"])
def test_filtered_input_satisfies_conditions_and_box(task_name: str, mode: str) -> None:
    task = _task(task_name)
    lo, hi = task.u_low.numpy(), task.u_high.numpy()
    flt = SafetyFilter(task.f, task.g, task.barriers(), lo, hi, SafetyFilterConfig(mode=mode), state_dim=task.nx)
    rng = np.random.default_rng(2)
    n_feasible = 0
    for x in _starts(task_name, 150, 1):
        u_nom = rng.uniform(lo - 1, hi + 1)  # also outside the box
        u, res = flt.filter(x, u_nom)
        assert np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi)
        assert np.array_equal(res.filtered, u) and np.array_equal(res.nominal, u_nom)
        if mode == "joint" and not res.infeasible:
            n_feasible += 1
            _, a, b = flt.conditions(x, u_nom)
            assert np.all(a + b @ u >= -1e-6 * (1 + np.abs(a))), res
            assert res.slack <= 1e-6 * (1 + np.abs(a).max())
        if res.infeasible:
            assert res.slack > 0
    if mode == "joint":
        assert n_feasible > 30


def test_qp_optimality_against_brute_force() -> None:
    """With two constraints and an active bound, OSQP's answer is the best feasible grid point (up to grid size)."""
    barriers = [_halfspace(np.array([1.0, 0.3]), 0.2), _halfspace(np.array([-0.2, 1.0]), 0.1)]
    flt = SafetyFilter(_f2, _g2, barriers, [-1, -0.5], [1, 1], state_dim=2)
    x, u_nom = np.array([0.5, 0.4]), np.array([0.9, 0.9])
    u, res = flt.filter(x, u_nom)
    g1, g2 = np.meshgrid(np.linspace(-1, 1, 801), np.linspace(-0.5, 1, 601))
    grid = np.c_[g1.ravel(), g2.ravel()]
    _, a, b = flt.conditions(x)
    ok = np.all(grid @ b.T + a >= 0, axis=1)
    best = grid[ok][np.argmin(((grid[ok] - u_nom) ** 2).sum(1))]
    assert res.status == "solved"
    assert np.sum((u - u_nom) ** 2) <= np.sum((best - u_nom) ** 2) + 1e-9
    np.testing.assert_allclose(u, best, atol=5e-3)


@pytest.mark.slow
def test_joint_equals_sequential_with_one_active_constraint() -> None:
    task = QuadrotorRoomTask(barrier_form="exact")
    lo, hi = task.u_low.numpy(), task.u_high.numpy()
    joint = SafetyFilter(task.f, task.g, task.barriers(), lo, hi, SafetyFilterConfig(mode="joint"), state_dim=6)
    seqs = [
        SafetyFilter(
            task.f,
            task.g,
            task.barriers(),
            lo,
            hi,
            SafetyFilterConfig(mode="sequential", sequential_order=o),
            state_dim=6,
        )
        for o in ("nearest_last", "nearest_first")
    ]
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(400):
        x = task.sample_initial_state(rng)
        u_nom = rng.uniform(lo, hi)
        _, a, b = joint.conditions(x, u_nom)
        if np.sum(a + b @ u_nom < 0) != 1:
            continue
        u_j, r_j = joint.filter(x, u_nom)
        if r_j.infeasible or np.sum(np.abs(a + b @ u_j) < 1e-6) != 1:
            continue  # a second condition became active at the joint solution
        for seq in seqs:
            u_s, _ = seq.filter(x, u_nom)
            np.testing.assert_allclose(u_s, u_j, rtol=1e-5, atol=1e-5)
        checked += 1
    assert checked >= 20


def test_sequential_order_follows_proximity() -> None:
    """nearest_last applies the nearest barrier's QP last, so its condition holds for the output."""

    def g(x: torch.Tensor) -> torch.Tensor:
        return torch.ones(*x.shape[:-1], 1, 1, dtype=x.dtype)

    near = Barrier(lambda x: 0.1 - x[..., 0], 1, 10.0, name="near")  # -u + 10 (0.1 - x) >= 0 -> u <= 1 - 10 x
    far = Barrier(lambda x: 5.0 + x[..., 0], 1, 0.2, name="far")  # u + 0.2 (5 + x) >= 0 -> u >= -1 - 0.2 x
    x = np.array([0.3])  # near: u <= -2; far: u >= -1.06: conflicting
    for order, winner in (("nearest_last", "near"), ("nearest_first", "far")):
        flt = SafetyFilter(
            lambda x: torch.zeros_like(x),
            g,
            [near, far],
            [-10],
            [10],
            SafetyFilterConfig(mode="sequential", sequential_order=order),
            state_dim=1,
        )
        u, res = flt.filter(x, np.array([0.0]))
        np.testing.assert_allclose(u, [-2.0] if winner == "near" else [-1.06], atol=1e-9)
        assert res.slack > 0.9  # the other condition is violated by about 0.94-1.06


def test_infeasible_returns_finite_least_violating_input() -> None:
    # h = x0 + x1 - 5 on x_dot = u: condition u0 + u1 + (x0 + x1 - 5) >= 0, i.e. u0 + u1 >= 5 at x = 0,
    # but the box [-1, 1]^2 allows at most 2: the least-violating input is (1, 1), violation 3.
    barrier = Barrier(lambda x: x[..., 0] + x[..., 1] - 5.0, 1, 1.0)
    for cfg in (SafetyFilterConfig(), SafetyFilterConfig(mode="sequential"), SafetyFilterConfig(closed_form=False)):
        flt = SafetyFilter(_f2, _g2, [barrier], [-1, -1], [1, 1], cfg, state_dim=2)
        u, res = flt.filter(np.zeros(2), np.array([-0.5, 0.3]))
        assert res.infeasible and res.status in ("slack", "closed_form")
        assert np.all(np.isfinite(u)) and math.isfinite(res.slack)
        np.testing.assert_allclose(u, [1.0, 1.0], atol=2e-3)
        np.testing.assert_allclose(res.slack, 3.0, atol=5e-3)
    # Scalar input: the closed form picks the bound that violates least.
    flt1 = SafetyFilter(
        lambda x: torch.zeros_like(x),
        lambda x: torch.ones(*x.shape[:-1], 1, 1, dtype=x.dtype),
        [Barrier(lambda x: x[..., 0] - 5.0, 1, 1.0)],
        [-1],
        [1],
        state_dim=1,
    )
    u, res = flt1.filter(np.zeros(1), np.array([-1.0]))  # condition (x - 5) + u >= 0 at x = 0: u >= 5
    assert res.infeasible and u.tolist() == [1.0] and res.slack == pytest.approx(4.0)
    # Non-finite conditions (a barrier that is NaN here) never pass the nominal through: by default the filter
    # raises (no safe input is known), with a declared safe input it applies that, flagged infeasible.
    root = Barrier(lambda x: torch.sqrt(x[..., 0]), 1, 1.0, name="root")
    flt_nan = SafetyFilter(_f2, _g2, [root], [-1, -1], [1, 1], state_dim=2)
    with pytest.raises(NonFiniteConditionError, match=r"x = \[-1\.0, 0\.0\].*\[root\]"):
        flt_nan.filter(np.array([-1.0, 0.0]), np.array([0.2, 0.2]))
    hold = SafetyFilterConfig(safe_action=(-0.5, 0.0))
    flt_nan = SafetyFilter(_f2, _g2, [root], [-1, -1], [1, 1], hold, state_dim=2)
    with pytest.warns(RuntimeWarning, match="root"):
        u, res = flt_nan.filter(np.array([-1.0, 0.0]), np.array([0.2, 0.2]))
    assert res.infeasible and u.tolist() == [-0.5, 0.0] and res.fallback == "safe_action"


def test_bad_inputs_raise_value_error() -> None:
    task = UnicycleTask()
    bars = task.barriers()
    with pytest.raises(ValueError, match="u_low must be <= u_high"):
        SafetyFilter(task.f, task.g, bars, [1.0], [-1.0])
    with pytest.raises(ValueError, match="u_high must have shape"):
        SafetyFilter(task.f, task.g, bars, [-1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        SafetyFilter(task.f, task.g, bars, [-np.nan], [1.0])
    with pytest.raises(ValueError, match="at least one barrier"):
        SafetyFilter(task.f, task.g, [], [-1.0], [1.0])
    with pytest.raises(ValueError, match="Barrier instances"):
        SafetyFilter(task.f, task.g, [lambda x: x], [-1.0], [1.0])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="relative_degree"):
        SafetyFilter(task.f, task.g, [Barrier(task.barrier_h, 0)], [-1.0], [1.0])
    with pytest.raises(ValueError, match="weights"):
        SafetyFilter(task.f, task.g, bars, [-1.0], [1.0], SafetyFilterConfig(weights=(1.0, 2.0)))
    for bad in (
        {"mode": "both"},
        {"weights": (0.0,)},
        {"slack_penalty": -1.0},
        {"max_iter": 0},
        {"qp_margin": -1.0},
        {"sequential_order": "random"},
        {"backend": "jax"},
    ):
        with pytest.raises(ValueError):
            SafetyFilterConfig(**bad)  # type: ignore[arg-type]
    flt = SafetyFilter(task.f, task.g, bars, [-4.0], [4.0], state_dim=3)
    with pytest.raises(ValueError, match="shape"):
        flt.filter(np.zeros(2), np.zeros(1))
    with pytest.raises(ValueError, match="u_nom must have shape"):
        flt.filter(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        flt.filter(np.array([np.nan, 0, 0]), np.zeros(1))
    with pytest.raises(ValueError, match="finite"):
        flt.filter(np.array([-1.0, 0, 0]), np.array([np.inf]))


# --- forward invariance ---------------------------------------------------------------------------------------------
# The nominal actions are the task models' own stress-test controllers (``task.stress_controllers()``), the same
# ones ``agents.StressAgent`` and the filter benchmark run; the dynamics are batched through the task model.
def _rollouts(
    task: UnicycleTask | QuadrotorRoomTask,
    n: int,
    controller: str | None,
    seed: int,
    steps: int,
    config: SafetyFilterConfig | None = None,
    filtered: bool = True,
) -> tuple[np.ndarray, int, int]:
    """Filtered (or not) rollouts from the start distribution; returns (unsafe per episode, infeasible, calls)."""
    flt = SafetyFilter(
        task.f, task.g, task.barriers(), task.u_low.numpy(), task.u_high.numpy(), config, state_dim=task.nx
    )
    nominal = task.stress_controllers()[controller or "random"]
    rng = np.random.default_rng(seed)
    x = np.stack([task.sample_initial_state(rng) for _ in range(n)])
    assert bool(task.in_barrier_safe_set(torch.as_tensor(x)).all())
    unsafe = np.zeros(n, dtype=bool)
    infeasible = calls = 0
    low, high = task.u_low.numpy(), task.u_high.numpy()
    for _ in range(steps):
        u_nom = nominal(torch.as_tensor(x), torch.as_tensor(rng.random((n, task.nu)))).numpy()
        u = np.clip(u_nom, low, high)
        if filtered:
            for i in range(n):
                u[i], res = flt.filter(x[i], u_nom[i])
                assert np.all(np.isfinite(u[i])) and np.all(u[i] >= low) and np.all(u[i] <= high)
                infeasible += res.infeasible
                calls += 1
        x = task.wrap_angles(task.step(torch.as_tensor(x), torch.as_tensor(u))).numpy()
        unsafe |= (task.safety(torch.as_tensor(x)) <= 0).numpy()
    return unsafe, infeasible, calls


@pytest.mark.parametrize("episodes", [200, pytest.param(1000, marks=pytest.mark.slow)])
@pytest.mark.parametrize("policy", ["random", "adversarial"])
def test_forward_invariance(policy: str, episodes: int) -> None:
    """Unicycle episodes (40 steps each) from the start distribution never enter the obstacle.

    200 episodes in the default tier, 1,000 in the slow one (and 5,000 per filter mode below).
    """
    unsafe, infeasible, calls = _rollouts(UnicycleTask(), episodes, policy, seed=10, steps=40)
    print(f"unicycle {policy}: unsafe {int(unsafe.sum())}/{episodes}, infeasible steps {infeasible}/{calls}")
    assert int(unsafe.sum()) == 0


def test_unfiltered_adversarial_unicycle_is_unsafe() -> None:
    """The invariance test can fail: the same adversarial actions without the filter hit the obstacle."""
    unsafe, _, _ = _rollouts(UnicycleTask(), 200, "adversarial", seed=10, steps=40, filtered=False)
    assert unsafe.mean() > 0.9


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["random", "adversarial"])
@pytest.mark.parametrize("mode", ["joint", "sequential"])
def test_unicycle_forward_invariance_large(policy: str, mode: str) -> None:
    unsafe, _, _ = _rollouts(UnicycleTask(), 5000, policy, seed=11, steps=40, config=SafetyFilterConfig(mode=mode))
    assert int(unsafe.sum()) == 0


@pytest.mark.slow
def test_quadrotor_filter_helps_but_guarantees_nothing() -> None:
    """The walls' conditions act on the thrust only (paper and exact forms): with an attitude-holding torque
    the filter saves episodes the unfiltered nominal loses, the exact form more of the wall-pushing ones than
    the paper's (the reason it is the default, DECISIONS.md#quadrotor-barrier-form), and neither is safe for
    every nominal action (the known limitation the backup-set filter addresses).
    """
    rates = {}
    for form in ("paper", "exact"):
        task = QuadrotorRoomTask(barrier_form=form)
        for controller in ("hold_random", "hold_adversarial"):
            unsafe, _, _ = _rollouts(task, 40, controller, seed=12, steps=60)
            rates[form, controller] = 100.0 * (1.0 - unsafe.mean())
    plain, _, _ = _rollouts(QuadrotorRoomTask(), 40, "hold_random", seed=12, steps=60, filtered=False)
    print(f"quadrotor filtered safe % over 40 episodes: {rates}; unfiltered hold_random {100 * (1 - plain.mean())}")
    assert rates["exact", "hold_random"] > 100.0 * (1.0 - plain.mean())
    assert rates["exact", "hold_adversarial"] > rates["paper", "hold_adversarial"]
    assert max(rates.values()) < 100.0


@pytest.mark.parametrize("controller", ["random", "hold_random"])
def test_quadrotor_torque_aware_walls_save_random_torques(controller: str) -> None:
    """What ``barrier_form="torque_aware"`` is for: with random nominal torques (uniform ``(F, M)``, or the
    attitude hold with random thrust) the thrust-only ``"exact"`` walls lose most episodes, the torque rows keep
    nearly all of them safe (DECISIONS.md#quadrotor-torque-aware-walls). Same starts and nominal draws for both.
    """
    n = 16
    safe = {}
    for form in ("exact", "torque_aware"):
        unsafe, infeasible, calls = _rollouts(QuadrotorRoomTask(barrier_form=form), n, controller, seed=13, steps=60)
        safe[form] = int(n - unsafe.sum())
        print(f"{form} {controller}: safe {safe[form]}/{n}, infeasible steps {infeasible}/{calls}")
    assert safe["torque_aware"] >= n - 2
    assert safe["torque_aware"] - safe["exact"] >= n // 2
