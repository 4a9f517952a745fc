"""The start distribution: hard (a straight run fails) yet inside the CBF safe set."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch


def test_starts_are_safe_and_in_barrier_safe_set(env_id: str) -> None:
    env = gym.make(env_id)
    task = env.unwrapped.task
    env.reset(seed=0)
    states = np.stack([env.reset()[1]["state"] for _ in range(1000)])
    x = torch.as_tensor(states)
    assert bool((task.safety(x) > 0).all())
    assert bool(task.in_barrier_safe_set(x).all())
    assert all(env.observation_space.contains(s.astype(np.float32)) for s in states)


def test_straight_runs_mostly_fail(env_id: str) -> None:
    """Zero turn (unicycle) or hover thrust without torque (quadrotor) hits the failure set on most starts."""
    env = gym.make(env_id)
    task = env.unwrapped.task
    action = np.zeros(task.nu) if task.nu == 1 else np.array([task.mass * task.gravity, 0.0])
    hits = 0
    for seed in range(100):
        env.reset(seed=seed)
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        hits += terminated
    assert hits >= 60


def test_starts_do_not_depend_on_filter_gains(env_id: str) -> None:
    """A sweep over the barrier gains compares methods on the same starts."""
    default = gym.make(env_id).reset(seed=5)[1]["state"]
    other = gym.make(env_id, barrier_alpha=1.5).reset(seed=5)[1]["state"]
    np.testing.assert_array_equal(default, other)


def test_quadrotor_starts_do_not_depend_on_barrier_form() -> None:
    """Every ``barrier_form`` (the torque rows' ``psi_0, psi_1`` are the walls') is compared on the same starts."""
    forms = gym.make("SafeNav/QuadrotorRoom-v0").unwrapped.task.barrier_forms
    for seed in range(5):
        default = gym.make("SafeNav/QuadrotorRoom-v0").reset(seed=seed)[1]["state"]
        for form in forms:
            other = gym.make("SafeNav/QuadrotorRoom-v0", barrier_form=form).reset(seed=seed)[1]["state"]
            np.testing.assert_array_equal(default, other)


def test_quadrotor_starts_are_recoverable() -> None:
    """The braking controller that the start distribution is cut with keeps every start out of the walls."""
    env = gym.make("SafeNav/QuadrotorRoom-v0", terminate_on_collision=False)
    task = env.unwrapped.task
    for seed in range(30):
        _, info = env.reset(seed=seed)
        for _ in range(task.BRAKE_STEPS):
            action = task.braking_input(torch.as_tensor(info["state"])).numpy().astype(np.float32)
            _, _, _, _, info = env.step(action)
            assert info["safety_margin"] > 0


def test_unicycle_starts_are_recoverable() -> None:
    """The full turn away from the obstacle clears it from every start, through the env's own steps."""
    env = gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False)
    task = env.unwrapped.task
    for seed in range(50):
        _, info = env.reset(seed=seed)
        for _ in range(task.RECOVERY_STEPS):
            action = task.recovery_input(torch.as_tensor(info["state"])).numpy().astype(np.float32)
            _, _, _, _, info = env.step(action)
            assert info["safety_margin"] > task.RECOVERY_CLEARANCE


def test_unicycle_recovery_turns_away_from_the_obstacle() -> None:
    """Obstacle on the car's left -> full right turn (negative rate), and vice versa; batched."""
    task = gym.make("SafeNav/Unicycle-v0").unwrapped.task
    x = torch.tensor([[-0.5, -0.1, 0.0], [-0.5, 0.1, 0.0]], dtype=torch.float64)
    np.testing.assert_array_equal(task.recovery_input(x).numpy(), [[-4.0], [4.0]])


def test_unicycle_starts_reach_the_edge_of_recoverability() -> None:
    """Hard starts exist: some lie closer than the 0.57 m head-on edge of the (4, 4) safe set.

    Head-on at distance ``d``, a full turn clears the 0.2 m obstacle only if
    ``sqrt(d^2 + R^2) - R > 0.2`` with turning radius ``R = 0.25``, i.e. ``d > 0.37``;
    starts near that edge leave no time to hesitate. The (8, 8) safe set admits
    0.37 m head-on, which the turn-away test (2 cm clearance) must reject.
    """
    env = gym.make("SafeNav/Unicycle-v0")
    task = env.unwrapped.task
    env.reset(seed=0)
    states = np.stack([env.reset()[1]["state"] for _ in range(500)])
    distance = np.linalg.norm(states[:, :2] - task.obstacle_center.numpy(), axis=1)
    assert (distance < 0.5).mean() > 0.1
    head_on = np.array([-0.37, 0.0, 0.0])
    assert bool(task.in_barrier_safe_set(torch.as_tensor(head_on)))
    assert not task._recoverable(head_on)
