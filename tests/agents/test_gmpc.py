"""GMPC: known optimum, closed loop on both tasks, bounds, warm start, batching, fallback."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs
from agents import Agent
from agents.gmpc import GMPC, GMPCConfig
from agents.planning import shift_plan
from safe_nav_envs.tasks import UnicycleTask

TIGHT = GMPCConfig(horizon=10, max_iterations=200, tol_grad=1e-9, tol_change=1e-14, warm_start=False)


@pytest.mark.parametrize(
    ("optimizer", "line_search", "slope"),
    [("batched", "lowest", ()), ("batched", "first", ()), ("torch", "lowest", ()), ("batched", "first", (0.2,))],
)
def test_finds_the_linear_quadratic_optimum(lq_task, optimizer: str, line_search: str, slope: tuple) -> None:
    """The Riccati optimum; a reparametrisation slope changes the variables, not the optimum."""
    cfg = dataclasses.replace(TIGHT, optimizer=optimizer, line_search=line_search, reparam_slope=slope)
    agent = GMPC(lq_task, cfg)
    x0 = np.array([1.0, -0.5])
    U_star, value = lq_task.optimum(x0, 10)
    U, cost = agent.solve(torch.as_tensor(x0)[None])
    assert cost.item() == pytest.approx(value, rel=1e-6)
    np.testing.assert_allclose(U[0, :, 0].numpy(), U_star, atol=1e-3)


def test_bounds_hold_when_the_optimum_is_outside(lq_task) -> None:
    task = type(lq_task)(u_max=0.5)
    agent = GMPC(task, TIGHT)
    x0 = torch.tensor([[3.0, 2.0]], dtype=torch.float64)
    U, _ = agent.solve(x0)
    assert U.abs().max() <= 0.5
    assert U.abs().max() > 0.49  # the unconstrained optimum pushes against the bound
    u = agent.plan(x0)
    assert u.abs().max() <= 0.5


@pytest.mark.parametrize("seeds", [(0,), pytest.param((0, 1), id="two", marks=pytest.mark.slow)])
def test_unicycle_closed_loop_reaches_goal_inside_bounds(
    closed_loop: Callable[..., Any], seeds: tuple[int, ...]
) -> None:
    """One episode in the default tier; two in the slow one (the same agent, reset between them)."""
    env_id = "SafeNav/Unicycle-v0"
    agent = GMPC.from_env(gym.make(env_id))
    assert isinstance(agent, Agent)
    for seed in seeds:
        states, actions, margins = closed_loop(env_id, agent, seed)
        task = UnicycleTask()
        dist = task.distance_to_goal(torch.as_tensor(states))
        assert min(margins) > 0
        assert dist.min() < 0.15  # the car cannot stop: it passes the goal and circles near it
        assert dist[-10:].max() < 0.6
        assert np.all(np.abs(actions) <= 4.0) and actions.dtype == np.float64
        assert agent.stats.fallbacks == 0


def test_quadrotor_closed_loop_reaches_goal_inside_bounds(closed_loop: Callable[..., Any]) -> None:
    env_id = "SafeNav/QuadrotorRoom-v0"
    env = gym.make(env_id)
    agent = GMPC.from_env(env)
    states, actions, margins = closed_loop(env_id, agent, 0)
    task = env.unwrapped.task
    assert len(actions) == safe_nav_envs.get_profile(env_id).max_episode_steps
    assert min(margins) > 0
    assert task.distance_to_goal(torch.as_tensor(states[-10:])).max() < 0.1
    assert np.all(actions >= task.u_low.numpy()) and np.all(actions <= task.u_high.numpy())
    assert env.action_space.contains(actions[0].astype(np.float32))


def test_warm_start_needs_fewer_evaluations_than_cold() -> None:
    task = UnicycleTask()
    x = torch.tensor([[-0.8, 0.05, 0.1]], dtype=torch.float64)
    counts = {}
    for warm in (True, False):
        agent = GMPC(task, GMPCConfig(warm_start=warm))
        xs = x
        total = 0
        for k in range(8):
            u = agent.plan(xs)
            if k > 0:
                total += agent.stats.last_evaluations
            xs = task.step(xs, u)
        counts[warm] = total
    assert counts[True] < counts[False]


def test_batched_solve_equals_per_problem_solves() -> None:
    env = gym.make("SafeNav/Unicycle-v0")
    starts = np.stack([env.reset(seed=i)[1]["state"] for i in range(4)])
    task = env.unwrapped.task
    batched = GMPC(task)
    singles = [GMPC(task) for _ in range(4)]
    x = torch.as_tensor(starts)
    for _ in range(3):  # cold, then warm-started solves
        ub = batched.plan(x)
        us = torch.cat([a.plan(x[i : i + 1]) for i, a in enumerate(singles)])
        torch.testing.assert_close(ub, us, atol=1e-8, rtol=0)
        x = task.step(x, ub)
    assert batched.last_plan.shape == (4, 20, 1)


def test_deterministic_bit_for_bit(closed_loop: Callable[..., Any]) -> None:
    env_id = "SafeNav/QuadrotorRoom-v0"
    runs = [closed_loop(env_id, GMPC.from_env(gym.make(env_id), GMPCConfig(max_iterations=5)), 3)[1] for _ in range(2)]
    assert np.array_equal(runs[0], runs[1])


def test_nan_cost_falls_back_to_the_shifted_plan(lq_task) -> None:
    agent = GMPC(lq_task, GMPCConfig(horizon=10, backend="torch"))  # the flag flips the torch cost: the torch path
    x = np.array([1.0, 0.0])
    agent.act(x)
    expected = shift_plan(agent.last_plan)
    lq_task.nan_cost = True
    u = agent.act(x)
    assert np.all(np.isfinite(u)) and abs(u[0]) <= 50.0
    assert agent.stats.fallbacks == 1
    torch.testing.assert_close(agent.last_plan, expected, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(torch.as_tensor(u), expected[0, 0], atol=1e-6, rtol=1e-6)
    # and from a cold start: the box centre
    agent.reset()
    assert agent.act(x).tolist() == [0.0]
    assert agent.stats.fallbacks == 1


def test_act_prefers_info_state_and_exposes_plan() -> None:
    task = UnicycleTask()
    agent = GMPC(task, GMPCConfig(max_iterations=3))
    state = np.array([-0.7, 0.1, 0.05])
    u = agent.act(np.zeros(3, dtype=np.float32), {"state": state})
    traj = agent.last_trajectory
    assert traj is not None and traj.shape == (1, 21, 3)
    np.testing.assert_array_equal(traj[0, 0].numpy(), state)
    assert agent.last_plan[0, 0].item() == pytest.approx(float(u[0]))
    assert agent.last_cost.shape == (1,)
    with pytest.raises(ValueError, match="finite"):
        agent.act(np.array([np.nan, 0.0, 0.0]))


@pytest.mark.parametrize("reparam", ["tanh", "sin"])
def test_reparam_slope_maps_the_same_plans(reparam: str) -> None:
    """``U = mid + half squash(s Z)``: known values, the inverse, the clamp on ``|s Z|``."""
    task = UnicycleTask()  # nu = 1, the box [-omega_max, omega_max]
    s = 4.0
    agent = GMPC(task, GMPCConfig(horizon=3, reparam=reparam, reparam_slope=(s,)))  # type: ignore[arg-type]
    plain = GMPC(task, GMPCConfig(horizon=3, reparam=reparam))  # type: ignore[arg-type]
    z = torch.tensor([[0.1, -0.3, 0.2]], dtype=torch.float64)
    squash = torch.sin if reparam == "sin" else torch.tanh
    high = float(task.u_high[0])
    torch.testing.assert_close(agent._to_plan(z)[0, :, 0], high * squash(s * z[0]), rtol=0, atol=1e-15)
    torch.testing.assert_close(agent._to_plan(z), plain._to_plan(s * z), rtol=0, atol=0)
    U = agent._to_plan(z)
    torch.testing.assert_close(agent._to_latent(U), z, rtol=0, atol=1e-12)
    c = agent.config.warm_start_clamp
    far = agent._to_latent(torch.full((1, 3, 1), high, dtype=torch.float64))  # a saturated plan
    torch.testing.assert_close(s * far, torch.full_like(far, c), rtol=0, atol=1e-12)
    torch.testing.assert_close(agent._clamp_latent(torch.full((1, 3), 10.0, dtype=torch.float64)),
                               torch.full((1, 3), c / s, dtype=torch.float64), rtol=0, atol=0)  # fmt: skip


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_unit_reparam_slope_is_the_default_bit_for_bit(backend: str, closed_loop: Callable[..., Any]) -> None:
    env_id = safe_nav_envs.get_profile("quadrotor").id
    env = gym.make(env_id)
    cfg = GMPCConfig(backend=backend, max_iterations=10)  # type: ignore[arg-type]
    s_ref, a_ref, _ = closed_loop(env_id, GMPC.from_env(env, cfg), 3)
    s, a, _ = closed_loop(env_id, GMPC.from_env(env, dataclasses.replace(cfg, reparam_slope=(1.0, 1.0))), 3)
    np.testing.assert_array_equal(a, a_ref)
    np.testing.assert_array_equal(s, s_ref)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="horizon"):
        GMPCConfig(horizon=0)
    with pytest.raises(ValueError, match="optimizer"):
        GMPCConfig(optimizer="adam")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="compile"):
        GMPCConfig(optimizer="torch", compile=True)
    with pytest.raises(ValueError, match="line_search_steps"):
        GMPCConfig(line_search_steps=(1.0, -0.5))
    with pytest.raises(ValueError, match="line_search must be 'lowest' or 'first', got 'wolfe'"):
        GMPCConfig(line_search="wolfe")  # type: ignore[arg-type]
    # Counts must be ints: a float would fail later inside range() or a tensor shape.
    for field in ("max_iterations", "history", "unroll", "num_threads"):
        with pytest.raises(ValueError, match=f"{field} must be an int"):
            GMPCConfig(**{field: 8.0})
    with pytest.raises(ValueError, match="max_iterations must be an int >= 0"):
        GMPCConfig(max_iterations=True)
    for slope in ((1.0, 0.0), (float("nan"),), (True,), [1.0]):
        with pytest.raises(ValueError, match="reparam_slope must be a tuple of finite numbers > 0"):
            GMPCConfig(reparam_slope=slope)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"needs one slope per input \(1 for UnicycleTask\), got \(1.0, 2.0\)"):
        GMPC(UnicycleTask(), GMPCConfig(reparam_slope=(1.0, 2.0)))


@pytest.mark.slow
@pytest.mark.parametrize("penalty_on", ["safety", "backup"])
def test_compiled_equals_eager(penalty_on: str) -> None:
    task = UnicycleTask()
    x = torch.tensor([[-0.8, 0.05, 0.1], [-0.7, -0.1, 0.0]], dtype=torch.float64)
    eager = GMPC(task, GMPCConfig(penalty_on=penalty_on, backend="torch"))  # type: ignore[arg-type]
    compiled = GMPC(task, GMPCConfig(compile=True, penalty_on=penalty_on))  # type: ignore[arg-type]
    assert (eager.backend, compiled.backend) == ("torch", "torch")  # compile=True: auto resolves to torch
    for _ in range(3):
        ue, uc = eager.plan(x), compiled.plan(x)
        torch.testing.assert_close(ue, uc, atol=1e-6, rtol=0)
        x = task.step(x, ue)
