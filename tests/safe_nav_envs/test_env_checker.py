"""Gymnasium's and Stable-Baselines3's env checkers pass without avoidable warnings."""

from __future__ import annotations

import warnings

import gymnasium as gym
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

# The action box is the physical input box (e.g. thrust in newtons), by design;
# RL code rescales it with a wrapper. This is the one warning we accept.
_ACCEPTED = ".*symmetric and normalized.*"


@pytest.mark.parametrize("checker", [gym_check_env, sb3_check_env], ids=["gymnasium", "sb3"])
def test_check_env(env_id: str, checker) -> None:
    env = gym.make(env_id, render_mode="rgb_array").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=_ACCEPTED)
        checker(env)
