"""Same seed, same episode, bit for bit."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


def _rollout(env_id: str, seed: int) -> list:
    env = gym.make(env_id)
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [(obs, info["state"], info["safety_margin"])]
    for _ in range(30):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        out.append((obs, reward, terminated, truncated, info["state"], info["safety_margin"]))
        if terminated or truncated:
            obs, info = env.reset()
            out.append((obs, info["state"]))
    return out


def _equal(a: object, b: object) -> bool:
    if isinstance(a, tuple):
        return all(_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


def test_same_seed_same_rollout(env_id: str) -> None:
    a, b = _rollout(env_id, 123), _rollout(env_id, 123)
    assert len(a) == len(b)
    assert all(_equal(x, y) for x, y in zip(a, b, strict=True))


def test_different_seed_different_start(env_id: str) -> None:
    env = gym.make(env_id)
    s0 = env.reset(seed=0)[1]["state"]
    s1 = env.reset(seed=1)[1]["state"]
    assert not np.array_equal(s0, s1)
