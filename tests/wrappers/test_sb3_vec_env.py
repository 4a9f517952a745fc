"""``wrappers.sb3.SB3VecEnv``: DummyVecEnv's semantics on a Gymnasium vector env, and its clear errors."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import safe_nav_envs  # noqa: F401 - registers the envs
from wrappers.rl_vector import VectorEpisodeSuccess
from wrappers.sb3 import SB3VecEnv, VectorMonitor, info_rows

torch.set_num_threads(1)

ENV_ID = "SafeNav/Unicycle-v0"
STEPS = 8  # a short time limit, so both truncations and collisions (terminations) occur


def _vector(n: int, mode: str = "vector_entry_point", **kwargs: Any) -> gym.vector.VectorEnv:
    if mode == "sync":
        vector_kwargs = {"autoreset_mode": AutoresetMode.SAME_STEP}
        return gym.make_vec(ENV_ID, n, vectorization_mode="sync", vector_kwargs=vector_kwargs, **kwargs)
    return gym.make_vec(ENV_ID, num_envs=n, autoreset_mode=AutoresetMode.SAME_STEP, **kwargs)


def _same(a: Any, b: Any, path: str = "") -> None:
    """Equal keys, shapes and values (numbers compared as numbers: python floats vs numpy scalars)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (path, sorted(set(a) ^ set(b)))
        for key in a:
            _same(a[key], b[key], f"{path}/{key}")
    else:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=path)


@pytest.mark.parametrize("mode", ["vector_entry_point", "sync"])
def test_steps_like_dummy_vec_env_of_single_envs(mode: str) -> None:
    n, seed = 3, 11
    dummy = DummyVecEnv([lambda: gym.make(ENV_ID, max_episode_steps=STEPS) for _ in range(n)])
    vec = SB3VecEnv(_vector(n, mode, max_episode_steps=STEPS))
    assert (vec.num_envs, vec.observation_space, vec.action_space) == (n, dummy.observation_space, dummy.action_space)
    for env in (dummy, vec):
        assert env.seed(seed) == [seed + i for i in range(n)]
    obs = dummy.reset(), vec.reset()
    np.testing.assert_array_equal(*obs)
    assert obs[1].dtype == np.float32
    for a, b in zip(dummy.reset_infos, vec.reset_infos, strict=True):
        _same(a, b)
    rng = np.random.default_rng(0)
    truncated = terminated = 0
    for _ in range(60):
        actions = rng.uniform(dummy.action_space.low, dummy.action_space.high, (n, *dummy.action_space.shape))
        actions = actions.astype(np.float32)
        (o1, r1, d1, i1), (o2, r2, d2, i2) = dummy.step(actions), vec.step(actions)
        np.testing.assert_array_equal(o1, o2)  # an ended env: the new episode's first observation
        assert r2.dtype == np.float32 and d2.dtype == np.bool_
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(d1, d2)
        for a, b in zip(i1, i2, strict=True):
            _same(a, b)  # terminal_observation, TimeLimit.truncated and the final step's info
        for a, b in zip(dummy.reset_infos, vec.reset_infos, strict=True):
            _same(a, b)
        truncated += sum(info["TimeLimit.truncated"] for info in i2)
        terminated += sum(bool(d) and not info["TimeLimit.truncated"] for d, info in zip(d2, i2, strict=True))
    assert truncated > 0 and terminated > 0  # both kinds of episode end were compared


def test_seeds_and_options_are_used_once() -> None:
    n = 2
    vec = SB3VecEnv(_vector(n))
    vec.seed(5)
    first = vec.reset()
    for i in range(n):
        np.testing.assert_array_equal(first[i], gym.make(ENV_ID).reset(seed=5 + i)[0])
    again = vec.reset()  # no seed now: each env's generator goes on, as DummyVecEnv's reset() without a seed
    single = gym.make(ENV_ID)
    single.reset(seed=5)
    np.testing.assert_array_equal(again[0], single.reset()[0])
    start = np.array([-1.5, 0.3, 0.0])
    vec.set_options({"initial_state": start})
    np.testing.assert_allclose(vec.reset(), np.tile(start, (n, 1)), atol=1e-7)
    assert not np.allclose(vec.reset(), np.tile(start, (n, 1)))  # the options were used once
    vec.set_options([{"initial_state": start}, {}])
    with pytest.raises(ValueError, match="one options dict"):
        vec.reset()


def test_per_env_helpers_act_on_the_one_vector_env() -> None:
    raw = _vector(3)
    vec = SB3VecEnv(VectorMonitor(VectorEpisodeSuccess(raw, 0.1)))
    assert vec.get_attr("task") == [raw.task] * 3
    assert vec.get_attr("threshold", indices=[0, 2]) == [0.1, 0.1]  # found on the wrapper that has it
    assert vec.has_attr("task") and not vec.has_attr("no_such_attribute")
    vec.set_attr("threshold", 0.2)
    assert vec.get_attr("threshold") == [0.2] * 3
    with pytest.raises(ValueError, match="indices must be every env"):
        vec.set_attr("threshold", 0.3, indices=[1])
    results = vec.env_method("reset", seed=0)  # called once: the envs are one object
    assert len(results) == 3 and results[0] is results[2]
    np.testing.assert_array_equal(results[0][0][1], gym.make(ENV_ID).reset(seed=1)[0])
    with pytest.raises(ValueError, match="indices must be every env"):
        vec.env_method("render", indices=0)
    assert vec.env_is_wrapped(VectorMonitor) == [True] * 3
    assert vec.env_is_wrapped(Monitor, indices=[1]) == [False]  # the single-env Monitor is never in the chain
    vec.close()


def test_images_are_the_vector_env_frames() -> None:
    vec = SB3VecEnv(_vector(2, render_mode="rgb_array"))
    vec.reset()
    images = vec.get_images()
    assert len(images) == 2 and all(isinstance(im, np.ndarray) and im.ndim == 3 for im in images)
    assert vec.render().shape[2] == 3  # tiled by VecEnv.render
    vec.close()


def test_info_rows_splits_masks_and_nested_dicts() -> None:
    infos = {
        "a": np.array([1.0, 2.0, 3.0]),
        "_a": np.array([True, False, True]),
        "final_info": {"b": np.array([0, 7, 0]), "_b": np.array([False, True, False])},
        "_final_info": np.array([False, True, False]),
    }
    assert info_rows(infos, 3) == [{"a": 1.0}, {"final_info": {"b": 7}}, {"a": 3.0}]
    assert info_rows(infos, 3, skip=("final_info",)) == [{"a": 1.0}, {}, {"a": 3.0}]


def test_a_vector_env_in_another_autoreset_mode_is_refused_with_the_fix() -> None:
    env = gym.make_vec(ENV_ID, num_envs=2)  # NEXT_STEP, the default
    with pytest.raises(ValueError, match=r"SAME_STEP.*autoreset_mode=AutoresetMode\.SAME_STEP"):
        SB3VecEnv(env)


def test_wrong_envs_and_spaces_are_refused() -> None:
    with pytest.raises(TypeError, match=r"gymnasium\.vector\.VectorEnv"):
        SB3VecEnv(gym.make(ENV_ID))  # type: ignore[arg-type]
    discrete = gym.make_vec(
        "CartPole-v1", 2, vectorization_mode="sync", vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP}
    )
    with pytest.raises(TypeError, match="Box action spaces"):
        SB3VecEnv(discrete)
    env = _vector(2)
    env.observation_space = gym.spaces.Box(-1.0, 1.0, (2, 7), np.float32)  # not the batched single space
    with pytest.raises(ValueError, match="not the single observation space"):
        SB3VecEnv(env)


def test_step_wait_needs_step_async() -> None:
    vec = SB3VecEnv(_vector(2))
    vec.reset()
    with pytest.raises(RuntimeError, match="step_async"):
        vec.step_wait()
