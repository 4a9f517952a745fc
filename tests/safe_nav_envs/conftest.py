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


#: A model mismatch per env: factors on every parameter each task lets the env scale (none for the multi-robot task).
MISMATCH = {"SafeNav/Unicycle-v0": {"speed": 1.1}, "SafeNav/QuadrotorRoom-v0": {"mass": 1.2, "inertia": 0.8}}
#: The perturbation options one at a time and all together (``"all"``), by name.
PERTURBATION_SETS = ("uniform", "gust", "mismatch", "action_noise", "observation_noise", "all")


class _Perturbations(dict):
    """The sets by name; asking for ``"mismatch"`` of a task without mismatch parameters skips the test."""

    def __init__(self, env_id: str, sets: dict[str, dict]) -> None:
        super().__init__(sets)
        self.env_id = env_id

    def __missing__(self, name: str) -> dict:
        if name == "mismatch":
            pytest.skip(f"{self.env_id} has no model-mismatch parameters")
        raise KeyError(name)


@pytest.fixture
def perturbations(env_id: str) -> dict[str, dict]:
    """Env kwargs per name of :data:`PERTURBATION_SETS` for ``env_id`` (``"all"`` without a mismatch if it has none)."""
    sets: dict[str, dict] = {
        "uniform": {"disturbance": "uniform", "disturbance_bound": 0.4},
        "gust": {"disturbance": "gust", "disturbance_bound": 0.4, "gust_steps": 3},
        "action_noise": {"action_noise": 0.2},
        "observation_noise": {"observation_noise": 0.02},
    }
    if env_id in MISMATCH:
        sets["mismatch"] = {"model_mismatch": MISMATCH[env_id]}
    sets["all"] = {
        k: v for name in PERTURBATION_SETS[:-1] if name != "uniform" and name in sets for k, v in sets[name].items()
    }
    return _Perturbations(env_id, sets)
