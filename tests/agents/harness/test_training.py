"""Tests for ``agents.harness.training`` helpers (the training runs are tested in ``tests/scripts``)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import gymnasium as gym
import pytest
import torch

from agents.harness.training import set_silent_logger


@pytest.mark.parametrize("silent", [True, False])
def test_a_silent_logger_leaves_no_sb3_folder_in_the_tempdir(
    silent: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    model = PPO("MlpPolicy", gym.make("Pendulum-v1"), n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    if silent:
        set_silent_logger(model)
    model.learn(64)
    made = sorted(p.name for p in tmp_path.glob("SB3-*"))
    # without it, SB3's default logger makes one empty folder per learn() (the check can fail)
    assert (made == []) is silent, made
