"""agents.harness.pytorch_mppi_baseline: pytorch_mppi on the task model scores plans with our penalised cost."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
from agents.harness.pytorch_mppi_baseline import PytorchMPPI, pytorch_mppi_available
from agents.mppi import MPPI, MPPIConfig

pytest.importorskip("pytorch_mppi")

TASKS = ("SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0")


@pytest.mark.parametrize("env_id", TASKS)
def test_its_trajectory_cost_is_the_penalised_cost_of_the_same_plans(env_id: str) -> None:
    env = gym.make(env_id)
    mppi = MPPI.from_env(env, MPPIConfig(samples=16, penalty_on="backup"))
    agent = PytorchMPPI.from_env(env, mppi.config, mppi.cost)
    x = torch.as_tensor(env.reset(seed=3)[1]["state"])
    gen = torch.Generator().manual_seed(0)
    U = agent._mid + 0.5 * torch.randn(5, mppi.config.horizon, agent.task.nu, generator=gen, dtype=torch.float64)
    U = torch.minimum(torch.maximum(U, agent._low), agent._high)
    expected, X = mppi.cost(x.unsqueeze(0), U)
    agent._x0 = x
    # pytorch_mppi hands the hook the states after each step, (M, K, H, nx), and the inputs (M, K, H, nu).
    assert torch.equal(agent._trajectory_cost(X[None, :, 1:], U[None]), expected[None])


@pytest.mark.parametrize("env_id", TASKS)
def test_it_copies_the_mppi_settings_and_acts_in_the_box_reproducibly(env_id: str) -> None:
    env = gym.make(env_id)
    config = MPPIConfig(samples=32, horizon=7, temperature=0.1, noise_scale=0.5)
    agent = PytorchMPPI.from_env(env, config)
    lib = agent.mppi
    assert (lib.K, lib.T, lib.lambda_) == (32, 7, 0.1)
    half = (agent._high - agent._low) / 2
    assert torch.allclose(torch.diag(lib.noise_sigma), (0.5 * half) ** 2)
    obs, info = env.reset(seed=1)
    runs = []
    for _ in range(2):
        agent.reset(seed=5)
        runs.append(np.stack([agent.act(obs, info) for _ in range(3)]))
    assert np.array_equal(runs[0], runs[1])  # reset(seed) reseeds its noise
    low, high = env.action_space.low, env.action_space.high
    assert runs[0].dtype == np.float64 and np.all((runs[0] >= low) & (runs[0] <= high))


def test_a_wrong_noise_sigma_is_a_value_error() -> None:
    env = gym.make(TASKS[0])
    with pytest.raises(ValueError, match="noise_sigma must have"):
        PytorchMPPI.from_env(env, MPPIConfig(noise_sigma=(1.0,) * 5))


def test_it_says_whether_the_package_is_there() -> None:
    assert pytorch_mppi_available() is True
