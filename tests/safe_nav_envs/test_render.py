"""Rendering with matplotlib's Agg canvas."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest


def test_rgb_array_frames(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(3):
        env.step(env.action_space.sample())
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape == first.shape
    assert not np.array_equal(frame, first)  # the vehicle moved
    assert env.metadata["render_fps"] > 0 and "human" in env.metadata["render_modes"]
    env.close()


def test_render_without_mode_warns_and_returns_none(env_id: str) -> None:
    env = gym.make(env_id)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.unwrapped.render() is None
