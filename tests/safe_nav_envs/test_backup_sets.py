"""The tasks' backup controllers and backup sets: inside the box, invariant, safe (the filter's guarantee)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from safe_nav_envs.tasks import MultiRobotTask, QuadrotorRoomTask, UnicycleTask


def test_backup_inputs_stay_inside_the_box() -> None:
    rng = np.random.default_rng(0)
    for task in (UnicycleTask(), QuadrotorRoomTask()):
        x = torch.as_tensor(rng.uniform(-3, 3, (5000, task.nx)))
        u = task.backup_input(x)
        assert u.shape == (5000, task.nu)
        assert bool((u >= task.u_low).all() and (u <= task.u_high).all())


def test_unicycle_backup_set_is_exactly_invariant_and_safe() -> None:
    """The Euler polygon's centre c(x) does not move under the full left turn; its vertices stay clear."""
    task = UnicycleTask()
    rng = np.random.default_rng(1)
    x = torch.as_tensor(np.c_[rng.uniform(-1.5, 1.5, (2000, 2)), rng.uniform(-math.pi, math.pi, 2000)])
    h0 = task.backup_terminal(x)
    inside = h0 >= task.BACKUP_TIGHTENING
    assert 0.2 < float(inside.double().mean()) < 0.99
    lap = math.ceil(2 * math.pi / (float(task.u_high[0]) * task.dt)) + 1
    for _ in range(lap):
        x = task.step(x, task.backup_input(x))
        np.testing.assert_allclose(task.backup_terminal(x).numpy(), h0.numpy(), atol=1e-12)
        assert bool((task.constraints(x)[inside, 0] >= task.BACKUP_TIGHTENING - 1e-12).all())


def test_unicycle_turning_radius_known_answer() -> None:
    task = UnicycleTask()
    assert task.turning_radius() == math.radians(0) + 0.05 / (2 * math.sin(0.1))  # v dt / (2 sin(u dt / 2))
    assert abs(task.turning_radius() - 0.25) < 1e-3  # close to the continuous v / u_max


def _hover_states(task: QuadrotorRoomTask, n: int, level: float, rng: np.random.Generator) -> torch.Tensor:
    """States with ``V(z) <= level`` (uniform in the ellipsoid) at positions clear of the walls."""
    p = task._lyapunov.numpy()
    chol = np.linalg.cholesky(np.linalg.inv(p))
    z = rng.standard_normal((n, 4))
    z *= (rng.uniform(0, 1, (n, 1)) ** 0.25) / np.linalg.norm(z, axis=1, keepdims=True)
    z = z @ chol.T * math.sqrt(level)
    x = np.zeros((n, 6))
    x[:, 0] = rng.uniform(-0.7, 0.7, n)
    x[:, 1] = rng.uniform(0.3, 1.7, n)
    x[:, 2], x[:, 3], x[:, 4], x[:, 5] = z[:, 2] + math.pi / 2, z[:, 0], z[:, 1], z[:, 3]
    return torch.as_tensor(x)


def test_quadrotor_backup_set_is_invariant_and_drifts_less_than_its_bound() -> None:
    """Inside V <= eps the brake-and-hover backup never raises V and moves the vehicle less than BACKUP_DRIFT."""
    task = QuadrotorRoomTask()
    rng = np.random.default_rng(2)
    x0 = _hover_states(task, 1000, task.BACKUP_LEVEL, rng)
    rows = task.backup_terminal(x0)
    assert rows.shape == (1000, 5)
    assert bool((rows[:, 0] >= -1e-12).all())
    x, v_prev, drift = x0, task.BACKUP_LEVEL - rows[:, 0], torch.zeros(1000, dtype=torch.float64)
    for _ in range(160):  # 8 s
        x = task.step(x, task.backup_input(x))
        v = task.BACKUP_LEVEL - task.backup_terminal(x)[:, 0]
        assert bool((v <= v_prev + 1e-12).all())
        v_prev = v
        drift = torch.maximum(drift, torch.linalg.vector_norm(x[:, :2] - x0[:, :2], dim=-1))
    assert float(drift.max()) < task.BACKUP_DRIFT
    assert float(v_prev.max()) < 1e-6  # it comes to rest at hover


def test_quadrotor_certified_states_are_saved_by_the_backup_for_long() -> None:
    """Certified env starts: the backup keeps them safe well past its 2 s horizon (10 s)."""
    task = QuadrotorRoomTask()
    rng = np.random.default_rng(3)
    x = torch.as_tensor(np.stack([task.sample_initial_state(rng) for _ in range(100)]))
    assert bool(task.certified(x).all())
    for _ in range(200):
        x = task.step(x, task.backup_input(x))
        assert bool((task.safety(x) > 0).all())


def test_multirobot_brake_travels_less_than_rest_travel() -> None:
    """The Euler brake from ``|v| <= v_T`` per axis: monotone, sign-keeping, and it moves less than the bound."""
    task = MultiRobotTask(n_robots=1)
    bound, v_t = task.rest_travel(), task.TERMINAL_SPEED
    rng = np.random.default_rng(4)
    v0 = np.r_[rng.uniform(-v_t, v_t, 2000), v_t, -v_t, 0.0]
    x = torch.zeros(len(v0), 4, dtype=torch.float64)
    x[:, 2] = torch.as_tensor(v0)
    for _ in range(100):  # 5 s: |v| shrinks by the factor 1 - c = 0.62 per step at least, at rest to rounding
        nxt = task.step(x, task.backup_input(x))
        assert bool((nxt[:, 2].abs() <= x[:, 2].abs()).all() and (nxt[:, 2] * x[:, 2] >= 0).all())
        x = nxt
    travel = x[:, 0].abs().numpy()
    assert float(x[:, 2].abs().max()) < 1e-12
    assert np.all(travel <= bound)
    # Not loose: from v_T it travels more than 3/4 of the bound.
    assert travel[len(v0) - 3] > 0.75 * bound


def _multirobot_edge_states(task: MultiRobotTask, pair_gap: float, rng: np.random.Generator) -> torch.Tensor:
    """Three robots: 0 and 1 ``2 r + pair_gap`` (plus up to 5 mm) apart and closing at up to ``v_T`` each, head-on
    (first half) or robot 0 into the top-right corner, ``rest_travel`` (plus up to 5 mm) from both walls, with robot 1
    after it (second half); robot 2 anywhere, at up to ``v_T`` in any direction."""
    d, v_t, r = task.rest_travel(), task.TERMINAL_SPEED, task.robot_radius
    reach = task.arena_half_width - r
    states = []
    for k in range(1000):
        speeds = v_t * np.sqrt(rng.uniform(0.8, 1.0, 3))
        if k < 500:
            p0, angle = rng.uniform(-0.8, 0.8, 2), rng.uniform(-math.pi, math.pi)
            direction = np.array([math.cos(angle), math.sin(angle)])
            v0 = speeds[0] * direction
        else:
            p0 = reach - d - rng.uniform(0, 0.005, 2)
            direction = np.array([-1.0, -1.0]) / math.sqrt(2)
            v0 = speeds[0] * -direction
        p1 = p0 + direction * (2 * r + pair_gap + rng.uniform(0, 0.005))
        v1 = -speeds[1] * direction
        angle = rng.uniform(-math.pi, math.pi)
        p2 = rng.uniform(-1.0, 0.0, 2)
        v2 = speeds[2] * np.array([math.cos(angle), math.sin(angle)])
        states.append(np.concatenate((p0, v0, p1, v1, p2, v2)))
    return torch.as_tensor(np.stack(states))


def _lowest_under_the_brake(task: MultiRobotTask, x: torch.Tensor) -> torch.Tensor:
    lowest = task.constraints(x).amin(-1)
    for _ in range(100):  # 5 s: at rest to rounding
        x = task.step(x, task.backup_input(x))
        lowest = torch.minimum(lowest, task.constraints(x).amin(-1))
        assert bool((task.backup_terminal(x)[:, : task.n_robots] >= -1e-15).all())  # slower than v_T throughout
    return lowest


def test_multirobot_backup_set_is_safe_forever_under_the_brake() -> None:
    """States of the backup set at its edge (pairs and walls just at their travel margins, closing at ``v_T``):
    every constraint stays ``>= 0`` while every robot brakes to rest. Not so with the pair margin one ``d``."""
    task = MultiRobotTask(n_robots=3)
    d = task.rest_travel()
    x = _multirobot_edge_states(task, 2 * math.sqrt(2) * d, np.random.default_rng(5))
    inside = (task.backup_terminal(x) >= 0).all(-1)
    assert float(inside.double().mean()) > 0.9  # the edge states are in the set
    lowest = _lowest_under_the_brake(task, x[inside])
    assert float(lowest.min()) >= 0.0
    assert float(lowest.min()) < 0.01  # the margins are used: the set's edge was sampled
    # The test can fail: head-on at a pair margin of d (not 2 sqrt(2) d) the braking robots touch.
    closer = _multirobot_edge_states(task, d, np.random.default_rng(5))[:500]
    assert float(_lowest_under_the_brake(task, closer).min()) < 0.0


# --- the quadrotor's robust backup (a parameter box: mass and inertia within +-20 %) --------------------------------
_BOX_POINTS = [(m, j) for m in (0.8, 1.0, 1.2) for j in (0.8, 1.0, 1.2)]


def test_quadrotor_robust_backup_rests_where_the_altitude_term_balances_the_weight() -> None:
    """Known answer: at rest the thrust m (g - k_z (z* - z_c)) holds m' g, so z* = z_c + g (1 - m'/m) / k_z.

    The thrust's smooth clip adds ``w^2 / (4 (F - w/2))`` N (w = 0.5): about 7 mN, i.e. under 2 mm of altitude.
    """
    task = QuadrotorRoomTask()
    kz = task._ROBUST_BACKUP_GAINS[1]
    mid = (task.room[2] + task.room[3]) / 2
    for factor in (0.8, 1.0, 1.2):
        rest, _ = task.robust_rest(task.mismatched({"mass": factor}))
        assert abs(rest - (mid + task.gravity * (1 - factor) / kz)) < 2e-3
        assert task.room[2] + 0.4 < rest < task.room[3] - 0.4  # inside the room for every mass of the box


def test_robust_backup_inputs_stay_inside_the_box() -> None:
    task = QuadrotorRoomTask()
    x = torch.as_tensor(np.random.default_rng(4).uniform(-3, 3, (5000, 6)))
    u = task.robust_backup_input(x)
    assert bool((u >= task.u_low).all() and (u <= task.u_high).all())


def test_quadrotor_robust_backup_set_is_invariant_at_every_point_of_the_box() -> None:
    """Inside V_p <= level the model's robust backup on the plant of every (mass, inertia) of the box's grid keeps
    V_p <= level, comes to rest at z*, and moves the vehicle less than BACKUP_DRIFT sideways (walls: z* is 0.4 m in)."""
    task = QuadrotorRoomTask()
    rng = np.random.default_rng(5)
    level, n = task.ROBUST_BACKUP_LEVEL, 500
    for mass, inertia in _BOX_POINTS:
        plant = task.mismatched({"mass": mass, "inertia": inertia})
        rest, lyapunov = task.robust_rest(plant)
        terminal = task.robust_backup_terminal(plant)
        chol = np.linalg.cholesky(np.linalg.inv(lyapunov.numpy()))
        e = rng.standard_normal((n, 5))
        e *= (rng.uniform(0, 1, (n, 1)) ** 0.2) / np.linalg.norm(e, axis=1, keepdims=True)
        e = e @ chol.T * math.sqrt(level)
        x0 = np.zeros((n, 6))
        x0[:, 1], x0[:, 2] = rest + e[:, 4], math.pi / 2 + e[:, 2]
        x0[:, 3], x0[:, 4], x0[:, 5] = e[:, 0], e[:, 1], e[:, 3]
        x = torch.as_tensor(x0)
        assert bool((terminal(x)[:, 0] >= -1e-12).all())
        for _ in range(200):  # 10 s
            x = plant.step(x, task.robust_backup_input(x))
            assert bool((terminal(x)[:, 0] >= -1e-12).all()), (mass, inertia)
            assert float(x[:, 0].abs().max()) < task.BACKUP_DRIFT, (mass, inertia)
        assert float((level - terminal(x)[:, 0]).max()) < 1e-6  # at rest at z*


@pytest.mark.parametrize(
    ("states", "grid"), [(120, 3), pytest.param(400, 5, marks=pytest.mark.slow)], ids=["3x3", "5x5"]
)
def test_box_certificate_holds_at_dense_points_of_the_box(states: int, grid: int) -> None:
    """Every state the +-20 % box certifies (its vertices) is certified for each mass and inertia of a grid of the box.

    The vertex certificate is exact at the vertices and a heuristic between them (wrappers.cbf.backup); this is
    the check of that heuristic on the quadrotor (DECISIONS.md#parameter-box).
    """
    task = QuadrotorRoomTask()
    rng = np.random.default_rng(6)
    x = torch.as_tensor(np.stack([task.initial_candidate(rng) for _ in range(states)]))
    box = (("inertia", 0.8, 1.2), ("mass", 0.8, 1.2))
    with torch.no_grad():
        certified = task.certifier(parameter_box=box, backend="torch").lowest_torch(x) >= 0
        assert 0.3 < float(certified.double().mean()) < 0.95
        for mass in np.linspace(0.8, 1.2, grid):
            for inertia in np.linspace(0.8, 1.2, grid):
                point = (("inertia", inertia, inertia), ("mass", mass, mass))
                low = task.certifier(parameter_box=point, backend="torch").lowest_torch(x[certified])
                assert bool((low >= 0).all()), (mass, inertia, float(low.min()))
