"""Shared Gymnasium shell around a task model: validation, stepping, info, rendering."""

from __future__ import annotations

import reprlib
from abc import abstractmethod
from typing import Any, ClassVar, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from safe_nav_envs.envs.perturbations import (
    PERTURBATION_OPTIONS,
    NoiseStreams,
    Perturbations,
    PerturbationsArg,
    StepDraws,
    first_row,
    merge_renamed_perturbations,
)
from safe_nav_envs.ranges import check_flag, check_nonnegative
from safe_nav_envs.rendering import Renderer
from safe_nav_envs.tasks.base import TaskModel

__all__ = ["SafeNavEnv", "TaskEnv"]

_OPTION_KEYS = frozenset({"initial_state", "goal"})
#: What an action of each refused numpy dtype kind holds, for :meth:`SafeNavEnv._check_action`'s message.
_ACTION_KINDS = {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes", "O": "Python objects"}


def _scalars(info: dict[str, np.ndarray]) -> dict[str, Any]:
    """An unbatched :meth:`SafeNavEnv._batch_info` as the single env returns it: Python scalars, vectors copied."""
    return {k: v.copy() if v.ndim else v.item() for k, v in info.items()}


class SafeNavEnv(gym.Env[np.ndarray, np.ndarray]):
    """One task model stepped one state at a time, numpy at the boundary.

    Subclasses build ``self.task`` and the observation bounds and draw the
    scene, and pass on the one ``perturbations`` argument; everything else (validation,
    Euler step, perturbations, reward, info, rendering loop) lives here so both
    envs behave the same.

    Attributes:
        task: The public task model (``env.unwrapped.task``) shared with
            planners and the CBF filter: the nominal model, also under ``model_mismatch``.
        perturbations: The validated perturbation options
            (:class:`~safe_nav_envs.envs.perturbations.Perturbations`; all off by default).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array", "human"], "render_fps": 20}  # noqa: RUF012

    def __init__(
        self,
        task: TaskModel,
        obs_high: np.ndarray,
        terminate_on_collision: bool,
        collision_penalty: float,
        render_mode: str | None,
        *,
        perturbations: PerturbationsArg = None,
        **renamed: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.collision_penalty = check_nonnegative("collision_penalty", collision_penalty)
        self.terminate_on_collision = check_flag("terminate_on_collision", terminate_on_collision)
        self.task = task
        self.perturbations = Perturbations.of(
            task,
            merge_renamed_perturbations(perturbations, renamed),
            observation_high=np.asarray(obs_high, dtype=np.float32).tolist(),
        )
        self._plant = self.perturbations.plant(task)  # the true model; task itself without a mismatch
        # Starts from which the perturbed plant can be saved (TaskModel.start_certified); none without perturbations.
        task.start_disturbance_bound = self.perturbations.disturbance_bound
        task.start_mismatch = dict(self.perturbations.model_mismatch) or None
        self._check_some_start_survives()
        self._disturbance_matrix = task.disturbance_matrix().numpy()
        self._noise = NoiseStreams(self.perturbations, task, 1) if self.perturbations.random else None
        self.render_mode = render_mode
        obs_high = obs_high.astype(np.float32)
        self.observation_space: spaces.Box = spaces.Box(-obs_high, obs_high, dtype=np.float32)
        self.action_space: spaces.Box = spaces.Box(
            task.u_low.numpy().astype(np.float32), task.u_high.numpy().astype(np.float32), dtype=np.float32
        )
        self._state = np.zeros(task.nx)
        self._observed = self._state  # the observation's state: noisy under observation_noise
        self._trajectory: list[np.ndarray] = []
        self._renderer: Renderer | None = None

    #: Candidate starts drawn, in batches of :attr:`START_PROBE_BATCH`, to find one the perturbed plant leaves.
    START_PROBES: int = 1024
    START_PROBE_BATCH: int = 128

    def _check_some_start_survives(self) -> None:
        """Refuse perturbations of the plant under which the start distribution keeps no start.

        The starts are drawn through ``TaskModel.start_certified``, which a perturbation of the
        plant cuts (a disturbance: to the starts certified robustly at its bound); past what the
        vehicle can survive it keeps none, and the rejection sampler would draw forever at the
        first reset. With a disturbance or a model mismatch, candidates are drawn from a
        generator of their own (the env's streams are untouched), :attr:`START_PROBES` at most,
        in batches; the first accepted one ends the check. A task with its own sampler (not the
        candidate/accept pair) is not checked.

        Raises:
            ValueError: naming the perturbation options when no candidate is accepted.
        """
        task, p = self.task, self.perturbations
        if (p.disturbance == "none" and not p.model_mismatch) or not task.batched_starts:
            return
        rng = np.random.default_rng(0)
        batch = self.START_PROBE_BATCH
        for _ in range(max(1, self.START_PROBES // batch)):
            candidates = np.stack([task.initial_candidate(rng) for _ in range(batch)])
            if bool(torch.as_tensor(task.initial_accepted(torch.as_tensor(candidates))).any()):
                return
        options = [f"disturbance_bound={p.disturbance_bound:g}"] if p.disturbance != "none" else []
        options += [f"model_mismatch={dict(p.model_mismatch)}"] if p.model_mismatch else []
        raise ValueError(
            f"{', '.join(options)}: none of {self.START_PROBES} candidate starts of {type(task).__name__} is "
            "certified for the perturbed plant (TaskModel.start_certified), so no start can be drawn: from none "
            "can the filter keep the vehicle safe under so strong a perturbation; choose a weaker one"
        )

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
            state = self._checked_start(options["initial_state"])
        else:
            state = self._draw_start(self.np_random)
        self._state = state
        self._trajectory = [state.copy()]
        noise = None if self._noise is None else self._noise.restart([0], [self.np_random])
        info = self._batch_info(state, np.zeros((), dtype=bool), None, None if noise is None else noise[0])
        self._observed = info["state"]
        if self.render_mode == "human":
            self.render()
        return self._obs(), _scalars(info)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        u = self._check_action(action)
        draws = None
        if self._noise is not None:
            row = np.zeros(1, dtype=np.int64)
            if self._noise.unstarted(row).size:  # stepped before any reset
                self._noise.restart([0], [self.np_random])
            draws = first_row(self._noise.draw(row))
        state, reward, terminated, out_of_bounds, info = self._batch_step(self._state, u, None, draws)
        self._state = state
        self._observed = info["state"]
        self._trajectory.append(state.copy())
        if self.render_mode == "human":
            self.render()
        return self._obs(), float(reward), bool(terminated), bool(out_of_bounds and not terminated), _scalars(info)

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

    # --- the batch-first core, shared with SafeNavVectorEnv -------------------
    # Every function below takes states (..., nx) and actions (..., nu) for any batch shape:
    # the single env calls them with batch shape (), the vector env with (N,), so both step,
    # reward, flag and start exactly alike (no second copy of the logic).
    def _check_action(self, action: Any, batch: tuple[int, ...] = ()) -> np.ndarray:
        """``action`` as float64 ``(*batch, nu)``: real numbers (ints or floats) of the right shape.

        A task with one input also accepts shape ``batch`` (a scalar for the single env).
        The vector env checks finiteness itself, on the envs it steps.

        Raises:
            ValueError: ``None``, complex numbers (their imaginary part would be dropped),
                booleans, strings or other objects, each named; a wrong shape; unbatched, a NaN/inf.
        """
        want = (*batch, self.task.nu)
        raw = None if action is None else np.asarray(action)
        if raw is None or raw.dtype.kind not in "iuf":
            got = "None" if raw is None else f"{_ACTION_KINDS.get(raw.dtype.kind, raw.dtype)}: {reprlib.repr(action)}"
            raise ValueError(f"action must be real numbers (int or float) of shape {want}, got {got}")
        u = raw.astype(np.float64, copy=False)
        if u.shape == batch and self.task.nu == 1:
            u = u.reshape(want)
        if u.shape != want:
            raise ValueError(f"action must have shape {want}, got {u.shape}")
        if not batch and not np.all(np.isfinite(u)):
            raise ValueError(f"action must be finite, got {u.tolist()}")
        return u

    def _batch_step(
        self,
        states: np.ndarray,
        u: np.ndarray,
        goal_task: TaskModel | None = None,
        draws: StepDraws | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """One Euler step of ``states (..., nx)`` under checked, finite ``u (..., nu)``.

        Args:
            states: The (true) states before the step, float64.
            u: The actions, clipped here into the input box (and flagged).
            goal_task: The task whose ``running_cost`` and ``distance_to_goal`` to use
                (default ``self.task``; the vector env passes a view with per-env goals).
            draws: The perturbation draws of this step, of the batch shape
                (:class:`~safe_nav_envs.envs.perturbations.NoiseStreams`); ``None`` when none is drawn.

        Returns:
            ``(next_states, reward, collided_and_terminating, out_of_bounds, info)``, each
            with the batch shape; ``next_states`` are the true states, ``info`` holds the keys
            of the Info section, as arrays.
        """
        task = self.task
        low, high = task.u_low.numpy(), task.u_high.numpy()
        clipped_u = np.clip(u, low, high)
        # Flag against the float32 box the agent sees, whose ends may lie a rounding error outside the model's.
        clipped = np.any((u < self.action_space.low) | (u > self.action_space.high), axis=-1)
        if draws is not None and draws.action is not None:
            clipped_u = np.clip(clipped_u + draws.action, low, high)  # actuator noise on the input it was given
        x = torch.as_tensor(states)
        ut = torch.as_tensor(clipped_u)
        cost = (task if goal_task is None else goal_task).running_cost(x, ut).numpy() * task.dt
        stepped = self._plant.step(x, ut)
        if draws is not None and draws.disturbance is not None:
            stepped = stepped + torch.as_tensor(draws.disturbance @ self._disturbance_matrix.T) * task.dt
        next_states = task.wrap_angles(stepped).numpy()
        info = self._batch_info(next_states, clipped, goal_task, None if draws is None else draws.observation)
        unsafe = info["unsafe"]
        reward = -cost - np.where(unsafe, self.collision_penalty, 0.0)
        terminated = unsafe & self.terminate_on_collision
        # observation_space.contains of the true state, row by row.
        obs = next_states.astype(np.float32)
        space = self.observation_space
        out_of_bounds = ~np.all((obs >= space.low) & (obs <= space.high), axis=-1)
        info["out_of_bounds"] = out_of_bounds
        info["step_cost"] = cost
        if self.perturbations.active:
            info["applied_action"] = clipped_u.copy()
            nd = len(task.disturbance_dims)
            none = np.zeros((*states.shape[:-1], nd))
            info["disturbance"] = none if draws is None or draws.disturbance is None else draws.disturbance.copy()
        return next_states, reward, terminated, out_of_bounds, info

    def _batch_info(
        self,
        states: np.ndarray,
        clipped: np.ndarray,
        goal_task: TaskModel | None = None,
        observation_noise: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """The keys every reset and step returns (the env docstrings' Info section), as arrays of the batch shape.

        Everything is computed on the true ``states``; ``state`` is the observed state (with
        ``observation_noise`` added, angles wrapped, clipped into the observation box).
        """
        x = torch.as_tensor(states)
        safety_margin = self.task.safety(x).numpy()
        unsafe = safety_margin <= 0.0
        info = {
            "state": states.copy() if observation_noise is None else self._noisy(states, observation_noise),
            "unsafe": unsafe,
            # The same indicator as a float: safety-gymnasium's convention, which CMDP/Lagrangian code reads.
            "cost": np.where(unsafe, 1.0, 0.0),
            "safety_margin": safety_margin,
            "distance_to_goal": (self.task if goal_task is None else goal_task).distance_to_goal(x).numpy(),
            "action_clipped": clipped,
        }
        if self.perturbations.active:
            info["true_state"] = states.copy()  # for evaluation only: no controller sees it
        return info

    def _noisy(self, states: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """``states + noise``, angles wrapped, clipped into the observation box (a sensor saturates)."""
        noisy = self.task.wrap_angles(torch.as_tensor(states + noise)).numpy()
        space = self.observation_space
        return np.clip(noisy, space.low.astype(np.float64), space.high.astype(np.float64))

    def _as_start(self, state: np.ndarray) -> np.ndarray:
        """A start ``(nx,)`` as the env holds it: angles wrapped."""
        return self.task.wrap_angles(torch.as_tensor(state)).numpy()

    def _draw_start(self, rng: np.random.Generator) -> np.ndarray:
        """One start ``(nx,)`` of the task's start distribution, drawn from ``rng``."""
        return self._as_start(self.task.sample_initial_state(rng))

    def _checked_start(self, value: Any) -> np.ndarray:
        """A user's ``initial_state`` ``(nx,)``, validated, angles wrapped; ``ValueError`` if outside the box."""
        state = self._as_start(self.task.validate_state(value))
        if not self.observation_space.contains(state.astype(np.float32)):
            raise ValueError(f"initial_state {state.tolist()} lies outside the observation space")
        return state

    def _obs(self) -> np.ndarray:
        return self._observed.astype(np.float32)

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


class TaskEnv(SafeNavEnv):
    """A SafeNav env made from its task class's own keyword arguments: every registered task's env.

    ``TaskEnv`` subclasses name their task class and observation box and draw the scene; the
    constructor takes the task's arguments once, as the task takes them (``gym.make(id, **kwargs)``
    passes them on), and the env's own: ``terminate_on_collision``, ``collision_penalty``,
    ``render_mode`` and the one ``perturbations`` argument
    (:meth:`~safe_nav_envs.envs.perturbations.Perturbations.of`). The six perturbation options
    given as separate keywords (the env arguments before ``perturbations``) still work one release,
    with a ``DeprecationWarning``.

    Raises:
        TypeError: a keyword that is neither the env's nor the task's (the task class names it).
        ValueError: a bad value (the task, the env or the perturbations name it).
    """

    #: The task model class the env is built on; its constructor's keyword arguments are the env's.
    task_class: ClassVar[type[TaskModel]]

    def __init__(
        self,
        *,
        terminate_on_collision: bool = True,
        collision_penalty: float = 10.0,
        render_mode: str | None = None,
        perturbations: PerturbationsArg = None,
        **task_kwargs: Any,
    ) -> None:
        renamed = {name: task_kwargs.pop(name) for name in PERTURBATION_OPTIONS if name in task_kwargs}
        task = self.task_class(**task_kwargs)
        super().__init__(
            task,
            self.observation_high(task),
            terminate_on_collision,
            collision_penalty,
            render_mode,
            perturbations=perturbations,
            **renamed,
        )

    @classmethod
    @abstractmethod
    def observation_high(cls, task: Any) -> np.ndarray:
        """The observation box's half-widths ``(nx,)`` for ``task`` (the box is ``[-high, high]``)."""
