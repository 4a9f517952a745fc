"""MPPI: closed loop, bounds, seeded determinism on its own generator, batching, fallback."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents import Agent
from agents.mppi import MPPI, MPPIConfig
from agents.planning import shift_plan
from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask


@pytest.mark.parametrize("env_id", ["SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"])
def test_closed_loop_reaches_goal_inside_bounds(env_id: str, closed_loop: Callable[..., Any]) -> None:
    env = gym.make(env_id)
    agent = MPPI.from_env(env)
    assert isinstance(agent, Agent)
    task = env.unwrapped.task
    states, actions, margins = closed_loop(env_id, agent, 0)
    dist = task.distance_to_goal(torch.as_tensor(states))
    assert min(margins) > 0
    # Goal region 0.15 m: the car moves 0.05 m per step and cannot stop, MPPI's plan is sampled.
    assert dist.min() < 0.15
    assert dist[-10:].max() < 0.6
    assert np.all(actions >= task.u_low.numpy()) and np.all(actions <= task.u_high.numpy())
    assert all(env.action_space.contains(a.astype(np.float32)) for a in actions)


def test_bounds_hold_with_wild_noise() -> None:
    task = QuadrotorRoomTask()
    agent = MPPI(task, MPPIConfig(samples=64, noise_scale=20.0))
    x = torch.tensor([[0.0, 1.0, 1.5, 1.0, 0.0, 0.0]], dtype=torch.float64)
    for _ in range(5):
        u = agent.plan(x)
        assert torch.all(u >= task.u_low) and torch.all(u <= task.u_high)
        plan = agent.last_plan
        assert torch.all(plan >= task.u_low) and torch.all(plan <= task.u_high)
        x = task.step(x, u)


def test_seeded_determinism_and_own_generator(closed_loop: Callable[..., Any]) -> None:
    env_id = "SafeNav/Unicycle-v0"
    global_state = torch.random.get_rng_state()
    a = closed_loop(env_id, MPPI.from_env(gym.make(env_id), MPPIConfig(samples=128)), 5)[1]
    assert torch.equal(torch.random.get_rng_state(), global_state)
    torch.manual_seed(123)  # the global RNG must not matter
    b = closed_loop(env_id, MPPI.from_env(gym.make(env_id), MPPIConfig(samples=128)), 5)[1]
    assert np.array_equal(a, b)
    agent = MPPI(UnicycleTask(), MPPIConfig(samples=128))
    x = torch.tensor([-0.8, 0.0, 0.0], dtype=torch.float64)
    agent.reset(seed=1)
    u1 = agent.plan(x)
    agent.reset(seed=2)
    assert not torch.equal(agent.plan(x), u1)


def test_batched_update_equals_per_problem_updates() -> None:
    task = UnicycleTask()
    agent = MPPI(task, MPPIConfig(samples=256))
    x = torch.tensor([[-0.8, 0.0, 0.1], [-0.6, 0.3, -0.4], [-0.9, -0.2, 0.2]], dtype=torch.float64)
    V = torch.zeros(3, 20, 1, dtype=torch.float64)
    noise = agent.sample_noise(3)
    batched = agent.update(x, V, noise)
    singles = torch.cat([agent.update(x[i : i + 1], V[i : i + 1], noise[i : i + 1]) for i in range(3)])
    torch.testing.assert_close(batched, singles, atol=1e-10, rtol=0)
    # and plan() on a batch works and returns one action per state
    assert agent.plan(x).shape == (3, 1)
    assert agent.last_trajectory.shape == (3, 21, 3)


def test_warm_start_is_the_shifted_plan() -> None:
    task = UnicycleTask()
    agent = MPPI(task, MPPIConfig(samples=2, noise_scale=1e-12))
    x = torch.tensor([[-0.8, 0.0, 0.1]], dtype=torch.float64)
    agent.plan(x)
    first = agent.last_plan.clone()
    agent.plan(task.step(x, first[:, 0]))
    torch.testing.assert_close(agent.last_plan, shift_plan(first), atol=1e-9, rtol=0)


def test_nan_cost_falls_back(lq_task) -> None:
    agent = MPPI(lq_task, MPPIConfig(horizon=10, samples=32, backend="torch"))  # the flag flips the torch cost
    x = np.array([1.0, 0.0])
    agent.act(x)
    expected = shift_plan(agent.last_plan)
    lq_task.nan_cost = True
    u = agent.act(x)
    assert np.all(np.isfinite(u)) and abs(u[0]) <= 50.0
    assert agent.stats.fallbacks == 1
    torch.testing.assert_close(agent.last_plan, expected)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="temperature"):
        MPPIConfig(temperature=0.0)
    with pytest.raises(ValueError, match="samples"):
        MPPIConfig(samples=0)
    for field in ("horizon", "samples", "iterations", "seed", "num_threads"):
        with pytest.raises(ValueError, match=f"{field} must be an int"):
            MPPIConfig(**{field: 4.0})
    with pytest.raises(ValueError, match="noise_sigma"):
        MPPI(UnicycleTask(), MPPIConfig(noise_sigma=(1.0, 2.0)))


def test_noise_dtype_draws_standard_normals_in_that_dtype_seeded() -> None:
    """float32 draws (the default) are float64 draws' cheaper twins: seeded the same way, cast, scaled."""
    task = QuadrotorRoomTask()
    for noise_dtype, draw in (("float32", torch.float32), ("float64", torch.float64)):
        agent = MPPI(task, MPPIConfig(samples=8, horizon=4, noise_dtype=noise_dtype, include_nominal=False))
        agent.reset(seed=7)
        noise = agent.sample_noise(1)
        gen = torch.Generator().manual_seed(7)
        want = torch.randn((1, 8, 4, task.nu), generator=gen, dtype=draw).to(torch.float64) * agent._sigma
        assert noise.dtype == torch.float64
        torch.testing.assert_close(noise, want, rtol=0, atol=0)
    with pytest.raises(ValueError, match="noise_dtype"):
        MPPIConfig(noise_dtype="float16")  # type: ignore[arg-type]
