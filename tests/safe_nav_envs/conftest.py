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


#: A model mismatch per env: factors on every parameter each task lets the env scale.
MISMATCH = {"SafeNav/Unicycle-v0": {"speed": 1.1}, "SafeNav/QuadrotorRoom-v0": {"mass": 1.2, "inertia": 0.8}}
#: The perturbation options one at a time and all together (``"all"``), by name.
PERTURBATION_SETS = ("uniform", "gust", "mismatch", "action_noise", "observation_noise", "all")


@pytest.fixture
def perturbations(env_id: str) -> dict[str, dict]:
    """Env kwargs per name of :data:`PERTURBATION_SETS` for ``env_id``."""
    sets: dict[str, dict] = {
        "uniform": {"disturbance": "uniform", "disturbance_bound": 0.4},
        "gust": {"disturbance": "gust", "disturbance_bound": 0.4, "gust_steps": 3},
        "mismatch": {"model_mismatch": MISMATCH[env_id]},
        "action_noise": {"action_noise": 0.2},
        "observation_noise": {"observation_noise": 0.02},
    }
    sets["all"] = {k: v for name in PERTURBATION_SETS[:-1] if name != "uniform" for k, v in sets[name].items()}
    return sets
