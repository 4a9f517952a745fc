"""Shared Gymnasium shell around a task model: validation, stepping, info, rendering."""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from safe_nav_envs.rendering import Renderer
from safe_nav_envs.tasks.base import TaskModel

__all__ = ["SafeNavEnv"]

_OPTION_KEYS = frozenset({"initial_state", "goal"})


class SafeNavEnv(gym.Env[np.ndarray, np.ndarray]):
    """One task model stepped one state at a time, numpy at the boundary.

    Subclasses build ``self.task`` and the observation bounds and draw the
    scene; everything else (validation, Euler step, reward, info, rendering
    loop) lives here so both envs behave the same.

    Attributes:
        task: The public task model (``env.unwrapped.task``) shared with
            planners and the CBF filter.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array", "human"], "render_fps": 20}  # noqa: RUF012

    def __init__(
        self,
        task: TaskModel,
        obs_high: np.ndarray,
        terminate_on_collision: bool,
        collision_penalty: float,
        render_mode: str | None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        if not np.isfinite(collision_penalty) or collision_penalty < 0:
            raise ValueError(f"collision_penalty must be finite and >= 0, got {collision_penalty!r}")
        self.task = task
        self.terminate_on_collision = bool(terminate_on_collision)
        self.collision_penalty = float(collision_penalty)
        self.render_mode = render_mode
        obs_high = obs_high.astype(np.float32)
        self.observation_space = spaces.Box(-obs_high, obs_high, dtype=np.float32)
        self.action_space: spaces.Box = spaces.Box(
            task.u_low.numpy().astype(np.float32), task.u_high.numpy().astype(np.float32), dtype=np.float32
        )
        self._state = np.zeros(task.nx)
        self._trajectory: list[np.ndarray] = []
        self._renderer: Renderer | None = None

    # --- Gymnasium API ------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - _OPTION_KEYS
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: {sorted(_OPTION_KEYS)}")
        if "goal" in options:
            self.task.set_goal(options["goal"])
        if "initial_state" in options:
            state = self.task.validate_state(options["initial_state"])
            state = self.task.wrap_angles(torch.as_tensor(state)).numpy()
            if not self.observation_space.contains(state.astype(np.float32)):
                raise ValueError(f"initial_state {state.tolist()} lies outside the observation space")
        else:
            state = self.task.wrap_angles(torch.as_tensor(self.task.sample_initial_state(self.np_random))).numpy()
        self._state = state
        self._trajectory = [state.copy()]
        if self.render_mode == "human":
            self.render()
        return self._obs(), self._info(self._safety_margin(state), clipped=False)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        u = self._check_action(action)
        clipped_u = np.clip(u, self.task.u_low.numpy(), self.task.u_high.numpy())
        # Flag against the float32 box the agent sees, whose ends may lie a rounding error outside the model's.
        clipped = bool(np.any(u < self.action_space.low) or np.any(u > self.action_space.high))
        x = torch.as_tensor(self._state)
        ut = torch.as_tensor(clipped_u)
        cost = float(self.task.running_cost(x, ut)) * self.task.dt
        self._state = self.task.wrap_angles(self.task.step(x, ut)).numpy()
        self._trajectory.append(self._state.copy())
        info = self._info(self._safety_margin(self._state), clipped)
        collided = info["unsafe"]
        reward = -cost - (self.collision_penalty if collided else 0.0)
        terminated = collided and self.terminate_on_collision
        out_of_bounds = not self.observation_space.contains(self._obs())
        info["out_of_bounds"] = out_of_bounds
        info["step_cost"] = cost
        if self.render_mode == "human":
            self.render()
        return self._obs(), reward, terminated, out_of_bounds and not terminated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human' to gym.make"
            )
            return None
        if self._renderer is None:
            self._renderer = Renderer(self.render_mode, self.metadata["render_fps"])
        return self._renderer.draw(self.draw_scene, np.asarray(self._trajectory))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # --- helpers ------------------------------------------------------------
    def _check_action(self, action: Any) -> np.ndarray:
        u = np.asarray(action, dtype=np.float64)
        if u.shape == () and self.task.nu == 1:
            u = u.reshape(1)
        if u.shape != (self.task.nu,):
            raise ValueError(f"action must have shape ({self.task.nu},), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"action must be finite, got {u.tolist()}")
        return u

    def _safety_margin(self, state: np.ndarray) -> float:
        """``l(x)`` of ``state``: > 0 safe, <= 0 in the failure set."""
        return float(self.task.safety(torch.as_tensor(state)))

    def _obs(self) -> np.ndarray:
        return self._state.astype(np.float32)

    def _info(self, safety_margin: float, clipped: bool) -> dict[str, Any]:
        """The keys every reset and step returns (the env docstrings' Info section)."""
        x = torch.as_tensor(self._state)
        unsafe = safety_margin <= 0.0
        return {
            "state": self._state.copy(),
            "unsafe": unsafe,
            # The same indicator as a float: safety-gymnasium's convention, which CMDP/Lagrangian code reads.
            "cost": 1.0 if unsafe else 0.0,
            "safety_margin": safety_margin,
            "distance_to_goal": float(self.task.distance_to_goal(x)),
            "action_clipped": clipped,
        }

    def draw_scene(self, ax: Any, trajectory: np.ndarray) -> None:
        """Draw the scene, the trajectory ``(T, nx)`` and the vehicle at its end on a matplotlib ``ax``."""
        self.draw_background(ax)
        ax.plot(trajectory[:, 0], trajectory[:, 1], "-", color="tab:blue", lw=1.5, zorder=3)
        self.draw_vehicle(ax, trajectory[-1], "tab:red")

    @abstractmethod
    def draw_background(self, ax: Any) -> None:
        """Draw the failure set, the goal, limits and labels on ``ax``."""

    @abstractmethod
    def draw_vehicle(self, ax: Any, state: np.ndarray, color: str) -> None:
        """Draw the vehicle at ``state (nx,)`` on ``ax``."""
