"""A new task is three places: its task model, its env, one registration; then every tool runs it.

The double integrator below is written exactly as a user would add a task (the
docs/extending.md shows the same three pieces), registered through the
public :func:`safe_nav_envs.register_task`, and then run through ``safe-nav
compare --quick``, like every other registered task.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torch import Tensor

import safe_nav_envs
from agents.harness.cli import main
from safe_nav_envs import TaskEnv, TaskModel, TaskProfile
from wrappers import Barrier


# --- place 1: the task model -------------------------------------------------------------------------------------
class DoubleIntegratorTask(TaskModel):
    """A cart on a rail, ``p_ddot = u``, ``|u| <= 1``: drive to ``p = 1`` without passing the wall at ``p = 1.5``."""

    nx, nu = 2, 1
    position_indices = (0,)
    state_names = ("p", "v")
    constraint_names = ("wall",)

    def __init__(self, goal: tuple[float, ...] = (1.0,), wall: float = 1.5) -> None:
        super().__init__(0.05, (-1.0,), (1.0,), goal)
        self.wall = wall

    def f(self, x: Tensor) -> Tensor:
        return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), -1)

    def g(self, x: Tensor) -> Tensor:
        return torch.stack((torch.zeros_like(x[..., 0]), torch.ones_like(x[..., 0])), -1).unsqueeze(-1)

    def constraints(self, x: Tensor) -> Tensor:
        return (self.wall - x[..., 0]).unsqueeze(-1)

    def barriers(self) -> list[Barrier]:
        return [Barrier(lambda x: self.wall - x[..., 0], relative_degree=2, alphas=(2.0, 2.0), name="wall")]

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([rng.uniform(-1.0, -0.5), rng.uniform(0.0, 0.5)])


# --- place 2: the env ----------------------------------------------------------------------------------------------
class DoubleIntegratorEnv(TaskEnv):
    """The cart as a Gymnasium env (the shared shell does the stepping, validation and info).

    ``TaskEnv`` takes the task's own arguments (``gym.make(id, goal=(1.2,))``) and the env's
    (``terminate_on_collision``, ``collision_penalty``, ``render_mode``, ``perturbations``).
    """

    task_class = DoubleIntegratorTask

    @classmethod
    def observation_high(cls, task: DoubleIntegratorTask) -> np.ndarray:
        return np.array([10.0, 10.0])

    def draw_background(self, ax: Any) -> None:
        ax.axvline(self.task.wall, color="0.3", lw=4)  # type: ignore[attr-defined]
        ax.plot(float(self.task.goal[0]), 0.0, "o", color="tab:green")
        ax.set_xlim(-1.2, 1.8)
        ax.set_ylim(-0.5, 1.0)

    def draw_vehicle(self, ax: Any, state: np.ndarray, color: str) -> None:
        ax.plot(state[0], state[1], "s", color=color)


# --- place 3: one registration -------------------------------------------------------------------------------------
PROFILE = TaskProfile(
    id="SafeNavTest/DoubleIntegrator-v0",
    short="double_integrator",
    entry_point=DoubleIntegratorEnv,
    task_class=DoubleIntegratorTask,
    max_episode_steps=30,
    goal_radius=0.05,
    penalty_weight=10.0,
    penalty_margin=0.05,
)


@pytest.fixture(scope="module")
def registered() -> TaskProfile:
    return safe_nav_envs.register_task(PROFILE)


def test_the_new_task_is_a_checked_gymnasium_env(registered: TaskProfile) -> None:
    env = gym.make(registered.id)
    check_env(env.unwrapped, skip_render_check=True)
    assert safe_nav_envs.profile_for(env) is registered
    assert env.unwrapped.task.goal_dim == 1  # type: ignore[attr-defined]
    env.close()


def test_the_new_task_has_a_vector_env_too(registered: TaskProfile) -> None:
    """The registration alone gives gym.make_vec: the generic vector env, equal to SyncVectorEnv of single envs."""
    vec = gym.make_vec(registered.id, num_envs=3)
    sync = gym.make_vec(registered.id, num_envs=3, vectorization_mode="sync")
    assert isinstance(vec, safe_nav_envs.SafeNavVectorEnv) and vec.max_episode_steps == registered.max_episode_steps
    np.testing.assert_array_equal(vec.reset(seed=0)[0], sync.reset(seed=0)[0])
    for k in range(2 * registered.max_episode_steps):  # through a time-limit autoreset (the task's own sampler)
        actions = np.full((3, 1), np.sin(k), dtype=np.float32)
        for a, b in zip(vec.step(actions)[:4], sync.step(actions)[:4], strict=True):
            np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_every_registered_task_runs_through_compare_quick(registered: TaskProfile, tmp_path: Path) -> None:
    assert registered in safe_nav_envs.profiles()
    for profile in safe_nav_envs.profiles():
        out = tmp_path / profile.short
        # The built-in tasks run every default method in the CLI's own tests; here one planner, filtered,
        # and a stress controller show that each registered task goes through the whole tool chain.
        methods = None if profile is registered else ["GMPC-CBF", "random-CBF"]
        argv = ["compare", "--quick", "--envs", profile.short, "--out", str(out)]
        assert main(argv + (["--methods", *methods] if methods else [])) == 0
        rows = list(csv.DictReader((out / "table.csv").open()))
        expected = ["GMPC", "MPPI", "MPPI-CBF", "GMPC-CBF"] if methods is None else methods
        assert sorted((r["task"], r["method"]) for r in rows) == sorted((profile.short, m) for m in expected)
        for name in expected:
            assert (out / "records" / profile.short / f"{name.lower()}.jsonl").exists()
    # No policy is shipped for the new task: compare leaves the policy rows out instead of failing; its profile
    # has no paper barriers (hocbf_form None), so no -HOCBF rows either, and no filter-change table.
    assert registered.hocbf_form is None
    rows = list(csv.DictReader((tmp_path / registered.short / "table.csv").open()))
    assert not any(r["method"].startswith("SAC") or r["method"].endswith("HOCBF") for r in rows)
    assert list(csv.DictReader((tmp_path / registered.short / "filter_change.csv").open())) == []
