"""``evaluate`` on a vector env gives the one-env records, whatever ``num_envs``."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

import safe_nav_envs  # noqa: F401  (registers the tasks)
from agents.harness.episodes import evaluate
from agents.harness.records import EpisodeRecord
from agents.stress_agent import StressAgent, StressAgentConfig

torch.set_num_threads(1)

TASKS = ["SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"]


def _strip_times(record: EpisodeRecord) -> dict[str, Any]:
    return asdict(replace(record, agent_times=[], step_times=[], filter_times=[]))


def _random(env: Any) -> StressAgent:
    return StressAgent.from_env(env, StressAgentConfig("random"))


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_records_equal_sequential_ones(task: str, mode: AutoresetMode) -> None:
    """Random inputs that collide (terminate_on_collision=True): episodes end at different steps."""
    single = gym.make(task, terminate_on_collision=True)
    seq = evaluate(_random(single), single, n_episodes=7, seed=3)
    assert len({r.length for r in seq.records}) > 1  # early ends are exercised
    venv = gym.make_vec(task, num_envs=3, terminate_on_collision=True, autoreset_mode=mode)
    vec = evaluate(_random(single), venv, n_episodes=7, seed=3)
    assert [_strip_times(r) for r in vec.records] == [_strip_times(r) for r in seq.records]
    assert all(len(r.agent_times) == r.length == len(r.step_times) for r in vec.records)


def test_initial_states_and_resume_across_num_envs(tmp_path: Path) -> None:
    task = gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False).unwrapped.task  # type: ignore[attr-defined]
    starts = task.start_sets()["head_on"]

    def initial(i: int) -> np.ndarray:
        return np.asarray(starts(np.random.default_rng(i)), dtype=np.float64)

    single = gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False)
    seq = evaluate(_random(single), single, n_episodes=5, seed=1, initial_states=initial)
    path = tmp_path / "run.jsonl"
    first = gym.make_vec("SafeNav/Unicycle-v0", num_envs=3, terminate_on_collision=False)
    evaluate(_random(single), first, n_episodes=2, seed=1, initial_states=initial, jsonl_path=path)
    second = gym.make_vec("SafeNav/Unicycle-v0", num_envs=2, terminate_on_collision=False)
    resumed = evaluate(_random(single), second, n_episodes=5, seed=1, initial_states=initial, jsonl_path=path)
    assert [_strip_times(r) for r in resumed.records] == [_strip_times(r) for r in seq.records]
    assert [r.start for r in resumed.records] == [initial(i).tolist() for i in range(5)]
    assert [json.loads(line)["episode"] for line in path.read_text().splitlines()] == list(range(5))


@pytest.mark.parametrize("steps", [15, pytest.param(None, id="full", marks=pytest.mark.slow)])
def test_batched_gmpc_on_the_vector_env_equals_sequential(steps: int | None) -> None:
    """The default tier's episodes end at 15 steps, the slow tier's run the env's 40."""
    from agents.gmpc import GMPC, GMPCConfig

    length = {} if steps is None else {"max_episode_steps": steps}
    single = gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False, **length)
    config = GMPCConfig(max_iterations=5)
    seq = evaluate(GMPC.from_env(single, config), single, n_episodes=3, seed=4)
    venv = gym.make_vec("SafeNav/Unicycle-v0", num_envs=3, terminate_on_collision=False, **length)
    vec = evaluate(GMPC.from_env(single, config), venv, n_episodes=3, seed=4)
    for a, b in zip(seq.records, vec.records, strict=True):
        assert (a.safe, a.length, a.goal_reached) == (b.safe, b.length, b.goal_reached)
        assert a.cost == pytest.approx(b.cost, rel=1e-9)


@pytest.mark.parametrize("task", ["unicycle", "quadrotor"])
def test_filtered_gmpc_offers_its_plans_on_the_vector_env_as_on_single_envs(task: str) -> None:
    """GMPC-CBF (plans offered to the filter, the batched filter's plan path) gives the single envs' records."""
    from agents.harness.comparison import build, build_vector
    from agents.harness.methods import parse_method

    method, kwargs, agent_fields = parse_method("GMPC-CBF"), {"max_episode_steps": 12}, {"max_iterations": 5}
    agent, env = build(method, task, env_kwargs=kwargs, agent_overrides=agent_fields)
    seq = evaluate(agent, env, n_episodes=3, seed=5)
    planner, venv = build_vector(method, task, 3, env_kwargs=kwargs, agent_overrides=agent_fields)
    vec = evaluate(planner, venv, n_episodes=3, seed=5)
    for a, b in zip(seq.records, vec.records, strict=True):
        same = (a.safe, a.length, a.goal_reached, a.interventions)
        assert same == (b.safe, b.length, b.goal_reached, b.interventions)
        assert a.cost == pytest.approx(b.cost, rel=1e-9)
    venv.close()
    env.close()


def test_bad_vector_envs() -> None:
    single = gym.make("SafeNav/Unicycle-v0")
    disabled = gym.make_vec("SafeNav/Unicycle-v0", num_envs=2, autoreset_mode=AutoresetMode.DISABLED)
    with pytest.raises(ValueError, match="DISABLED"):
        evaluate(_random(single), disabled, n_episodes=2)
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate(_random(single), gym.make_vec("SafeNav/Unicycle-v0", num_envs=2), n_episodes=0)
    cartpole = gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync")
    with pytest.raises(ValueError, match="task"):
        evaluate(_random(single), cartpole, n_episodes=1)
