"""Multi-start GMPC: never dearer than the single start, per-state selection, batch invariance, bookkeeping, config."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
from agents.gmpc import GMPC, GMPCConfig
from agents.planning import action_box, backup_plan, shift_plan

ENVS = ["SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"]
MULTI = GMPCConfig(initial_plans=("shifted", "centre", "backup"), perturbed_starts=2)


def _states(env_id: str, n: int, seed: int = 0) -> tuple[gym.Env, torch.Tensor]:
    """``n`` start states of ``env_id`` (reset seeds ``seed .. seed+n-1``), ``(n, nx)``."""
    env = gym.make(env_id)
    return env, torch.as_tensor(np.stack([env.reset(seed=seed + i)[1]["state"] for i in range(n)]))


def _random_plans(env: gym.Env, n: int, H: int, seed: int) -> torch.Tensor:
    """``n`` plans ``(n, H, nu)`` uniform in the input box (a fixed seed)."""
    task = env.unwrapped.task
    low, high = task.u_low.double(), task.u_high.double()
    u = torch.rand((n, H, task.nu), generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return low + (high - low) * u


@pytest.mark.parametrize(
    ("env_id", "fields"),
    [
        (ENVS[0], {}),
        (ENVS[1], {}),
        (ENVS[0], {"penalty_on": "backup"}),  # GMPC-CBF's filter-aware penalty
        (ENVS[1], {"optimizer": "torch", "max_iterations": 4}),  # torch.optim.LBFGS, one row at a time
    ],
    ids=["unicycle", "quadrotor", "unicycle-backup-penalty", "quadrotor-torch-lbfgs"],
)
def test_best_plan_is_never_worse_than_the_single_start_from_the_same_warm_start(
    env_id: str, fields: dict[str, object]
) -> None:
    """On random states and random warm starts: the multi-start cost <= the single-start one, and it is the plan's.

    The states are the env's starts moved by a random offset; the warm start is a random plan in the box.
    """
    env, x = _states(env_id, 6, seed=10)
    x = x + 0.05 * torch.randn(x.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    base = GMPCConfig(**{"max_iterations": 10, **fields})  # type: ignore[arg-type]
    single = GMPC(env.unwrapped.task, base)
    multi = GMPC(
        env.unwrapped.task,
        dataclasses.replace(base, initial_plans=MULTI.initial_plans, perturbed_starts=MULTI.perturbed_starts),
    )
    U0 = _random_plans(env, x.shape[0], single.config.horizon, seed=2)
    U_single, c_single = single.solve(x, U0)
    U_multi, c_multi = multi.solve(x, U0)
    assert torch.all(c_multi <= c_single + 1e-9 * (1 + c_single.abs()))
    assert bool((c_multi < c_single - 1e-6).any())  # some other start does win somewhere
    # The returned cost is the returned plan's penalised cost (the selection keeps plan and cost together).
    torch.testing.assert_close(multi.cost(x, U_multi)[0], c_multi, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(single.cost(x, U_single)[0], c_single, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("env_id", ENVS)
def test_a_state_plans_the_same_alone_or_in_a_batch(env_id: str) -> None:
    """Cold, then warm-started: the plan for each state of a batch of 3 equals its plan planned alone."""
    env, x = _states(env_id, 3)
    task = env.unwrapped.task
    cfg = dataclasses.replace(MULTI, max_iterations=8)
    batched = GMPC(task, cfg)
    alone = [GMPC(task, cfg) for _ in range(3)]
    for _ in range(2):
        ub = batched.plan(x)
        us = torch.cat([a.plan(x[i : i + 1]) for i, a in enumerate(alone)])
        torch.testing.assert_close(ub, us, atol=1e-8, rtol=0)
        torch.testing.assert_close(batched.last_plan, torch.cat([a.last_plan for a in alone]), atol=1e-8, rtol=0)
        assert batched.stats.last_starts == [a.stats.last_starts[0] for a in alone]
        x = task.step(x, ub)


def test_the_chosen_start_is_the_plan_the_cost_the_stats_and_the_next_warm_start() -> None:
    """With no iterations the solution is the cheapest start itself: checked against the starts' own costs."""
    env, x = _states("SafeNav/QuadrotorRoom-v0", 3)
    task = env.unwrapped.task
    agent = GMPC(task, GMPCConfig(initial_plans=("shifted", "centre", "backup"), max_iterations=0))
    as_start = GMPC(task, GMPCConfig(max_iterations=0))  # solve(x, U) = U clamped as a warm start, and its cost
    low, high = action_box(task)
    centre = ((low + high) / 2).expand(3, 20, task.nu)
    for step in range(3):
        # The starts: the shifted last plan (the box centre on the cold first step), the centre, the backup.
        shifted = centre if step == 0 else as_start.solve(x, shift_plan(agent.last_plan))[0]
        backup = as_start.solve(x, backup_plan(task, x, 20, low, high))[0]
        starts = torch.stack((shifted, centre, backup), dim=1)  # (B, K, H, nu)
        costs = agent.cost(x.unsqueeze(1), starts)[0]  # (B, K)
        u = agent.plan(x)
        best = costs.argmin(-1)
        assert agent.stats.last_starts == best.tolist()
        torch.testing.assert_close(agent.last_cost, costs.min(-1).values, atol=1e-12, rtol=1e-12)
        torch.testing.assert_close(agent.last_plan, starts[torch.arange(3), best], atol=1e-12, rtol=1e-12)
        torch.testing.assert_close(u, agent.last_plan[:, 0], atol=1e-12, rtol=0)
        assert agent.stats.last_iterations == [0, 0, 0]
        x = task.step(x, u)
    assert sum(agent.stats.start_wins) == 9


@pytest.mark.parametrize("env_id", ENVS)
def test_the_default_config_acts_as_the_single_start_did(env_id: str) -> None:
    """Bit for bit: the default, the default with the new fields spelled out, and the bare single-start solve.

    Three closed-loop steps of a batch of 2 (warm-started after the first); the reference solves
    with ``GMPC._solve`` itself, the L-BFGS solve from the shifted plan as it was before multi-start.
    """
    env, x = _states(env_id, 2)
    task = env.unwrapped.task
    default = GMPC(task, GMPCConfig(max_iterations=6))
    spelled = GMPC(
        task,
        GMPCConfig(max_iterations=6, initial_plans=("shifted",), perturbed_starts=0, perturbation_scale=0.9),
    )
    reference = GMPC(task, GMPCConfig(max_iterations=6))
    solve = reference._solve

    def single_start(x: torch.Tensor, z0: torch.Tensor) -> tuple[torch.Tensor, ...]:
        z, cost, evaluations, iterations = solve(x, z0)
        return z, cost, evaluations, iterations, torch.zeros(x.shape[0], dtype=torch.long)

    reference._solve_starts = single_start  # type: ignore[assignment,method-assign]
    for _ in range(3):
        u = default.plan(x)
        for other in (spelled, reference):
            assert torch.equal(other.plan(x), u)
            assert torch.equal(other.last_plan, default.last_plan)
            assert torch.equal(other.last_cost, default.last_cost)
        x = task.step(x, u)
    assert default.stats.start_wins == [6] and default.stats.last_starts == [0, 0]


def test_the_default_is_the_single_start() -> None:
    cfg = GMPCConfig()
    assert cfg.initial_plans == ("shifted",) and cfg.perturbed_starts == 0
    task = gym.make("SafeNav/Unicycle-v0").unwrapped.task
    agent = GMPC(task, GMPCConfig(max_iterations=3, perturbed_starts=2))
    assert agent.start_names == ("shifted", "perturbed0", "perturbed1")
    assert GMPC(task).start_names == ("shifted",)


def test_perturbations_are_fixed_patterns() -> None:
    """The perturbed starts do not depend on the agent instance, the batch or the state."""
    env, x = _states("SafeNav/Unicycle-v0", 2)
    task = env.unwrapped.task
    a, b = GMPC(task, GMPCConfig(perturbed_starts=3)), GMPC(task, GMPCConfig(perturbed_starts=3))
    z0 = torch.zeros(2, 20, dtype=torch.float64)
    sa, sb = a._starts(x, z0), b._starts(x[1:], z0[1:])
    torch.testing.assert_close(sa[1:], sb, atol=0, rtol=0)
    torch.testing.assert_close(sa[0], sa[1], atol=0, rtol=0)  # the same pattern for every state
    assert not torch.equal(sa[0, 1], sa[0, 2])  # distinct patterns per start


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"initial_plans": ()}, "initial_plans"),
        ({"initial_plans": ("shifted", "zero")}, "initial_plans"),
        ({"initial_plans": ("shifted", "shifted")}, "initial_plans"),
        ({"initial_plans": ["shifted"]}, "initial_plans"),
        ({"perturbed_starts": -1}, "perturbed_starts"),
        ({"perturbed_starts": 2.0}, "perturbed_starts"),
        ({"perturbation_scale": 0.0}, "perturbation_scale"),
        ({"perturbation_scale": float("nan")}, "perturbation_scale"),
        ({"perturbation_scale": "0.5"}, "perturbation_scale"),
    ],
)
def test_bad_multi_start_config_is_a_clear_error(fields: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GMPCConfig(**fields)  # type: ignore[arg-type]


def test_backup_start_needs_a_backup_controller(lq_task) -> None:
    with pytest.raises(ValueError, match="initial_plans 'backup' needs a task with a backup controller"):
        GMPC(lq_task, GMPCConfig(initial_plans=("shifted", "backup")))


@pytest.mark.slow
def test_compiled_multi_start_equals_eager() -> None:
    """The compiled ``B * K`` solve picks the same starts, costs and inputs as the eager one (unicycle).

    Not on the quadrotor: there compiled and eager rounding grows over the 20-iteration budget into
    different plans by the third step, for the single start as well (DECISIONS.md#gmpc-multi-start).
    """
    env, x = _states(ENVS[0], 2)
    task = env.unwrapped.task
    eager = GMPC(task, dataclasses.replace(MULTI, backend="torch"))
    compiled = GMPC(task, dataclasses.replace(MULTI, compile=True))
    for _ in range(3):
        ue, uc = eager.plan(x), compiled.plan(x)
        assert eager.stats.last_starts == compiled.stats.last_starts
        torch.testing.assert_close(eager.last_cost, compiled.last_cost, atol=0, rtol=1e-9)
        torch.testing.assert_close(ue, uc, atol=1e-6, rtol=0)
        x = task.step(x, ue)
