"""``wrappers.rl_vector``: the vector wrappers equal ``SyncVectorEnv`` of the single ones, in every autoreset mode."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import safe_nav_envs  # noqa: F401 - registers the envs
from agents.policy import observation_shaping
from wrappers import EpisodeSuccess, GoalProgressReward, NormalizeAction, ShapedObservation, goal_progress
from wrappers.rl_vector import (
    VectorEpisodeSuccess,
    VectorGoalProgressReward,
    VectorNormalizeAction,
    VectorShapedObservation,
)

torch.set_num_threads(1)

ENV_ID = "SafeNav/Unicycle-v0"
RADIUS, WEIGHT, BONUS = 1.0, 5.0, 2.0  # a wide goal region (starts are ~0.9-1.3 away): successes occur


def _single() -> gym.Env:
    env = gym.make(ENV_ID, max_episode_steps=12)
    task = env.unwrapped.task
    env = EpisodeSuccess(env, RADIUS)
    env = NormalizeAction(env)
    env = ShapedObservation(env, observation_shaping(task), goal_fn=lambda: task.goal.numpy())
    return GoalProgressReward(env, WEIGHT, 1.0, bonus=BONUS, threshold=RADIUS)


def _vector(n: int, mode: AutoresetMode) -> gym.vector.VectorEnv:
    env = gym.make_vec(ENV_ID, num_envs=n, autoreset_mode=mode, max_episode_steps=12)
    base = env.unwrapped
    env = VectorEpisodeSuccess(env, RADIUS)
    env = VectorNormalizeAction(env)
    env = VectorShapedObservation(env, observation_shaping(base.task), goal_fn=lambda: base.goals)
    return VectorGoalProgressReward(env, WEIGHT, 1.0, bonus=BONUS, threshold=RADIUS)


def _same(a: Any, b: Any, path: str = "") -> None:
    """Equal structure, keys, dtypes, shapes and values (bitwise)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (path, sorted(set(a) ^ set(b)))
        for key in a:
            _same(a[key], b[key], f"{path}/{key}")
    elif isinstance(a, np.ndarray) and a.dtype == object:
        assert isinstance(b, np.ndarray) and b.dtype == object and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{path}[{i}]")
    elif a is None:
        assert b is None, path
    else:
        x, y = np.asarray(a), np.asarray(b)
        assert (x.dtype, x.shape) == (y.dtype, y.shape), (path, x.dtype, y.dtype, x.shape, y.shape)
        np.testing.assert_array_equal(x, y, err_msg=path)


@pytest.mark.parametrize("mode", list(AutoresetMode), ids=lambda m: m.name)
def test_the_vector_stack_equals_sync_vector_env_of_the_single_stack(mode: AutoresetMode) -> None:
    n = 3
    sync = SyncVectorEnv([_single for _ in range(n)], autoreset_mode=mode)
    vec = _vector(n, mode)
    assert vec.single_observation_space == sync.single_observation_space
    assert vec.single_action_space == sync.single_action_space
    (o1, i1), (o2, i2) = sync.reset(seed=4), vec.reset(seed=4)
    _same(o1, o2)
    _same(i1, i2)
    rng = np.random.default_rng(1)
    seen: set[str] = set()
    for _ in range(80):
        actions = rng.uniform(-1.1, 1.1, (n, *sync.single_action_space.shape)).astype(np.float32)  # some clipped
        s, v = sync.step(actions), vec.step(actions)
        for a, b in zip(s, v, strict=True):
            _same(a, b)
        info = v[-1].get("final_info", v[-1])
        seen |= {k for k in ("is_success", "reward_unshaped") if k in info and np.any(info[k])}
        ended = s[2] | s[3]
        if mode == AutoresetMode.DISABLED and ended.any():
            # One dict each: SyncVectorEnv pops "reset_mask" from the options it is given.
            reset = sync.reset(options={"reset_mask": ended}), vec.reset(options={"reset_mask": ended})
            for a, b in zip(*reset, strict=True):
                _same(a, b)
    assert seen == {"is_success", "reward_unshaped"}  # successes happened, so they were compared


def test_goal_progress_pays_the_bonus_once_per_episode() -> None:
    d, d_next, before = [2.0, 0.2, 0.2], [1.0, 0.1, 0.1], [False, False, True]
    reward, reached = goal_progress([1.0, 1.0, 1.0], d, d_next, before, 2.0, 1.0, bonus=3.0, threshold=0.15)
    np.testing.assert_allclose(reward, [1.0 + 2.0, 1.0 + 0.2 + 3.0, 1.0 + 0.2], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(reached, [False, True, True])


def test_missing_info_keys_and_bad_settings_raise_like_the_single_wrappers() -> None:
    env = gym.make_vec(ENV_ID, num_envs=2)
    with pytest.raises(ValueError, match="weight must be finite"):
        VectorGoalProgressReward(env, -1.0, 1.0)
    with pytest.raises(ValueError, match="threshold must be finite"):
        VectorEpisodeSuccess(env, float("nan"))
    with pytest.raises(ValueError, match="goal_fn is required"):
        VectorShapedObservation(env, observation_shaping(env.unwrapped.task))
    with pytest.raises(KeyError, match="no 'nope'"):
        VectorEpisodeSuccess(env, 0.1, key="nope").reset(seed=0)


def test_the_wrappers_work_on_a_sync_vector_env_too() -> None:
    # SyncVectorEnv pops "reset_mask" from the options it is given: the wrappers must read it first.
    n = 3

    def wrap(env: gym.vector.VectorEnv) -> gym.vector.VectorEnv:
        return VectorGoalProgressReward(VectorEpisodeSuccess(env, RADIUS), WEIGHT, 1.0, bonus=BONUS, threshold=RADIUS)

    mode = AutoresetMode.DISABLED
    sync = wrap(SyncVectorEnv([lambda: gym.make(ENV_ID, max_episode_steps=12) for _ in range(n)], autoreset_mode=mode))
    vec = wrap(gym.make_vec(ENV_ID, num_envs=n, autoreset_mode=mode, max_episode_steps=12))
    for a, b in zip(sync.reset(seed=2), vec.reset(seed=2), strict=True):
        _same(a, b)
    rng = np.random.default_rng(3)
    resets = 0
    for _ in range(40):
        actions = rng.uniform(-1.0, 1.0, (n, *sync.single_action_space.shape)).astype(np.float32)
        s, v = sync.step(actions), vec.step(actions)
        for a, b in zip(s, v, strict=True):
            _same(a, b)
        ended = s[2] | s[3]
        if ended.any() and not ended.all():
            resets += 1
            reset = sync.reset(options={"reset_mask": ended}), vec.reset(options={"reset_mask": ended.copy()})
        elif ended.all():
            reset = sync.reset(), vec.reset()
        else:
            continue
        for a, b in zip(*reset, strict=True):
            _same(a, b)
    assert resets > 0
