"""The tasks' backup controllers and backup sets: inside the box, invariant, safe (the filter's guarantee)."""

from __future__ import annotations

import math

import numpy as np
import torch

from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask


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
    inside = h0 >= task.BACKUP_MARGIN
    assert 0.2 < float(inside.double().mean()) < 0.99
    lap = math.ceil(2 * math.pi / (float(task.u_high[0]) * task.dt)) + 1
    for _ in range(lap):
        x = task.step(x, task.backup_input(x))
        np.testing.assert_allclose(task.backup_terminal(x).numpy(), h0.numpy(), atol=1e-12)
        assert bool((task.constraints(x)[inside, 0] >= task.BACKUP_MARGIN - 1e-12).all())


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
