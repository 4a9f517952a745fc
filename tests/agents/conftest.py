"""Shared fixtures for the planner tests: a linear-quadratic task with a known optimum, a closed loop."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import Tensor

from agents import Agent
from safe_nav_envs.tasks.base import TaskModel


class LinearQuadraticTask(TaskModel):
    """A double integrator ``x = (p, v)``, ``p_dot = v``, ``v_dot = u`` with a quadratic cost.

    ``r(x, u) = |x|^2 + rho u^2``, ``phi(x) = |x|^2``; one constraint far away,
    so the safety penalty is zero and the optimum of the planner's cost is the
    least-squares solution of the stacked linear rollout.
    """

    nx = 2
    nu = 1
    state_names = ("p", "v")
    constraint_names = ("far",)

    def __init__(self, u_max: float = 50.0, rho: float = 0.1) -> None:
        super().__init__(0.1, (-u_max,), (u_max,), (0.0, 0.0))
        self.rho = rho
        self.nan_cost = False

    def f(self, x: Tensor) -> Tensor:
        return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        out = torch.zeros((*x.shape[:-1], 2, 1), dtype=x.dtype)
        out[..., 1, 0] = 1.0
        return out

    def running_cost(self, x: Tensor, u: Tensor) -> Tensor:
        cost = (x * x).sum(-1) + self.rho * (u * u).sum(-1)
        return cost * float("nan") if self.nan_cost else cost

    def terminal_cost(self, x: Tensor) -> Tensor:
        return (x * x).sum(-1)

    def constraints(self, x: Tensor) -> Tensor:
        return torch.full((*x.shape[:-1], 1), 100.0, dtype=x.dtype)

    def barriers(self) -> list:
        return []

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1, 1, size=2)

    def optimum(self, x0: np.ndarray, H: int) -> tuple[np.ndarray, float]:
        """The exact minimiser ``U (H,)`` and minimum of the planner's cost (no bounds)."""
        A = np.array([[1.0, self.dt], [0.0, 1.0]])
        B = np.array([[0.0], [self.dt]])
        # x_k = A^k x0 + sum_{j<k} A^{k-1-j} B u_j, stacked for k = 0 .. H.
        Phi = np.stack([np.linalg.matrix_power(A, k) for k in range(H + 1)])  # (H+1, 2, 2)
        Gam = np.zeros((H + 1, 2, H))
        for k in range(H + 1):
            for j in range(k):
                Gam[k, :, j] = (np.linalg.matrix_power(A, k - 1 - j) @ B)[:, 0]
        # cost = sum_k |Phi_k x0 + Gam_k U|^2 (k = 0..H, the terminal term included) + rho |U|^2
        M = Gam.reshape(-1, H)
        c = (Phi @ x0).reshape(-1)
        U = np.linalg.solve(M.T @ M + self.rho * np.eye(H), -M.T @ c)
        value = float(np.sum((M @ U + c) ** 2) + self.rho * U @ U)
        return U, value


@pytest.fixture
def lq_task() -> LinearQuadraticTask:
    return LinearQuadraticTask()


#: ``(env_id, agent, seed) -> (states (T+1, nx), actions (T, nu), margins (T,))`` of one episode.
ClosedLoop = Callable[[str, Agent, int], tuple[np.ndarray, np.ndarray, list[float]]]


def _closed_loop(env_id: str, agent: Agent, seed: int) -> tuple[np.ndarray, np.ndarray, list[float]]:
    env = gym.make(env_id)
    obs, info = env.reset(seed=seed)
    agent.reset(seed)
    states, actions, margins = [info["state"]], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        a = agent.act(obs, info)
        actions.append(a)
        obs, _, terminated, truncated, info = env.step(a)
        states.append(info["state"])
        margins.append(info["safety_margin"])
    return np.array(states), np.array(actions), margins


@pytest.fixture
def closed_loop() -> ClosedLoop:
    """Runs one episode of an agent on a registered env."""
    return _closed_loop
