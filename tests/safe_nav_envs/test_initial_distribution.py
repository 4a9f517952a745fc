"""The start distribution: hard (a straight run fails) yet inside the CBF safe set."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from safe_nav_envs import MultiRobotTask


@pytest.mark.slow
def test_starts_are_safe_and_in_barrier_safe_set(env_id: str) -> None:
    env = gym.make(env_id)
    task = env.unwrapped.task
    env.reset(seed=0)
    # 1,000 starts; 200 for the multi-robot task, whose reset certifies each candidate by an eager 30-step
    # rollout (~15 ms a start).
    count = 200 if isinstance(task, MultiRobotTask) else 1000
    states = np.stack([env.reset()[1]["state"] for _ in range(count)])
    x = torch.as_tensor(states)
    assert bool((task.safety(x) > 0).all())
    assert bool(task.in_barrier_safe_set(x).all())
    assert all(env.observation_space.contains(s.astype(np.float32)) for s in states)


def test_straight_runs_mostly_fail(env_id: str) -> None:
    """Zero turn (unicycle), hover thrust without torque (quadrotor) or every robot at full acceleration along
    its straight line to its goal (multi-robot: they meet at the centre) hits the failure set on most starts."""
    env = gym.make(env_id)
    task = env.unwrapped.task
    if isinstance(task, MultiRobotTask):
        action = task.a_max * (task.goal.numpy() - task.start_positions.reshape(-1)) / (2 * task.start_radius)
    else:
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


def test_starts_are_certified_and_the_backup_keeps_them_safe(env_id: str) -> None:
    """Every start is certified, and the backup controller run through the env's own steps never fails.

    Twice the backup horizon: past it the backup must stay in its backup set (invariance).
    """
    env = gym.make(env_id, terminate_on_collision=False)
    task = env.unwrapped.task
    steps = 2 * task.make_backup_spec().steps
    for seed in range(20):
        _, info = env.reset(seed=seed)
        assert bool(task.certified(torch.as_tensor(info["state"])))
        for _ in range(steps):
            action = task.backup_input(torch.as_tensor(info["state"])).numpy()
            _, _, _, _, info = env.step(np.clip(action, env.action_space.low, env.action_space.high))
            assert info["safety_margin"] > 0


def test_unicycle_backup_is_the_fixed_left_turn() -> None:
    """Obstacle on either side: the backup turns left (+u_max) regardless; batched."""
    task = gym.make("SafeNav/Unicycle-v0").unwrapped.task
    x = torch.tensor([[-0.5, -0.1, 0.0], [-0.5, 0.1, 0.0]], dtype=torch.float64)
    np.testing.assert_array_equal(task.backup_input(x).numpy(), [[4.0], [4.0]])


def test_unicycle_starts_reach_the_edge_of_recoverability() -> None:
    """Hard starts exist: some lie closer than the 0.57 m head-on edge of the (4, 4) safe set.

    Head-on at distance ``d``, a full turn clears the 0.2 m obstacle only if
    ``sqrt(d^2 + R^2) - R > 0.2`` with turning radius ``R = 0.25``, i.e. ``d > 0.37``;
    starts near that edge leave no time to hesitate. The (8, 8) safe set admits
    0.37 m head-on, which the backup certification must reject.
    """
    env = gym.make("SafeNav/Unicycle-v0")
    task = env.unwrapped.task
    env.reset(seed=0)
    states = np.stack([env.reset()[1]["state"] for _ in range(500)])
    distance = np.linalg.norm(states[:, :2] - task.obstacle_center.numpy(), axis=1)
    assert (distance < 0.5).mean() > 0.1
    head_on = np.array([-0.37, 0.0, 0.0])
    assert bool(task.in_barrier_safe_set(torch.as_tensor(head_on)))
    assert not bool(task.certified(torch.as_tensor(head_on)))
