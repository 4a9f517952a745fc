"""Shared fixtures for the environment tests."""

from __future__ import annotations

import gymnasium as gym
import pytest

import safe_nav_envs

ENV_IDS = [p.id for p in safe_nav_envs.profiles()]


@pytest.fixture(params=ENV_IDS)
def env_id(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def env(env_id: str) -> gym.Env:
    e = gym.make(env_id)
    yield e
    e.close()
