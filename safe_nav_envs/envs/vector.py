"""``gym.make_vec(id, num_envs=N)``: ``N`` copies of any SafeNav env, stepped in one task-model call."""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import error, spaces
from gymnasium.envs.registration import load_env_creator
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from torch import Tensor

from safe_nav_envs.envs.base import _OPTION_KEYS, SafeNavEnv
from safe_nav_envs.envs.perturbations import NoiseStreams, StepDraws
from safe_nav_envs.envs.starts import StartStreams
from safe_nav_envs.rendering import Renderer
from safe_nav_envs.tasks.base import TaskModel

__all__ = ["SafeNavVectorEnv"]

_VECTOR_OPTION_KEYS = _OPTION_KEYS | {"reset_mask"}


class SafeNavVectorEnv(VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """``num_envs`` independent copies of one SafeNav env, stepped together as one batch.

    ## Description
    The vector form of any registered SafeNav task (``gym.make_vec(id, num_envs=N)``;
    every task registers it through :func:`safe_nav_envs.register_task`). It builds the
    task's single env once, from the same constructor arguments, and steps all ``N``
    states ``(N, nx)`` in one call of that env's batch-first core (one ``task.step``,
    ``task.running_cost``, ``task.safety`` and ``task.distance_to_goal`` on float64
    torch tensors, CPU), so dynamics, reward, flags, info and the start distribution
    are the single env's own code, not a copy. Env ``i`` reset with seed ``s + i``
    follows exactly the trajectory of ``gym.make(id)`` reset with seed ``s + i``, step
    for step and across autoresets (``tests/safe_nav_envs/test_vector_env.py``).

    ## Action Space
    ``batch_space`` of the single env's: ``Box`` of shape ``(N, nu)``, float32. Actions
    are clipped into the box and flagged (``info["action_clipped"]``) as in the single
    env; a wrong shape or a NaN/inf in the row of an env that steps raises
    ``ValueError`` naming the shape or the envs. A task with one input also accepts
    shape ``(N,)``.

    ## Observation Space
    ``batch_space`` of the single env's: ``Box`` of shape ``(N, nx)``, float32, the states
    of every env (the single env's Observation Space).

    ## Rewards
    The single env's, per env, float64 ``(N,)``; ``0.0`` for an env that autoresets at
    this step (next-step mode), as ``SyncVectorEnv`` reports it.

    ## Starting State
    The single env's start distribution, drawn from each env's own generator
    (``np_random[i]``, seeded as ``Env.reset(seed=...)`` seeds a single env's): the
    same starts in the same order. Starts are drawn for many envs at once (one batched
    acceptance test of the task's rejection sampler) and, for autoresets, a few ahead
    of need, which changes nothing but the time (:mod:`safe_nav_envs.envs.starts`).
    ``reset(seed=s)`` seeds env ``i`` with ``s + i``, ``seed=[s_0, ..., s_N-1]`` each
    (``None`` entries keep a generator), ``seed=None`` keeps every generator (fresh
    entropy the first time); an autoreset never reseeds, so it draws what the single
    env's next ``reset()`` would.

    ``reset(options=...)`` takes the single env's options, for every env or per env:
    ``initial_state`` ``(nx,)`` or ``(N, nx)``, ``goal`` ``(goal_dim,)`` or
    ``(N, goal_dim)`` (validated as the single env validates them; errors name the
    env), and ``reset_mask`` ``(N,)`` bool to reset only some envs (the others keep
    their state; options then apply to the masked envs only). A goal given for every
    env moves ``task.goal`` (``task.set_goal``, as the single env does, so it holds for
    later episodes); goals that differ between envs (``(N, goal_dim)``, or a goal with a
    partial ``reset_mask``) are kept per env in :attr:`goals` and the costs are evaluated
    with a view of the task whose ``goal`` is ``(N, goal_dim)``, which broadcasts
    against ``position(x)`` in ``distance_to_goal`` and the default ``running_cost``; a
    task whose costs do not broadcast that way raises ``ValueError`` on such a goal.
    While goals differ, ``task.goal`` keeps the last goal shared by all envs and is not
    what the envs use.

    ## Episode End
    Per env, as the single env made by ``gym.make``: terminated on entering the failure
    set if ``terminate_on_collision``; truncated when the state leaves the observation
    box or after ``max_episode_steps`` steps (``gym.make_vec`` passes the registration's,
    the profile's ``max_episode_steps``, as ``gym.make``'s ``TimeLimit`` applies it;
    ``None``, the default of a directly built vector env, as for a directly built
    single env: no limit). What happens next is ``autoreset_mode``
    (``metadata["autoreset_mode"]``), with the semantics of ``SyncVectorEnv``:

    - ``NEXT_STEP`` (default): the next ``step`` resets the ended envs instead of stepping
      them (their action is ignored, reward 0, not terminated or truncated, the reset's
      info);
    - ``SAME_STEP``: the ended envs are reset within the same ``step``, which returns the
      new starts, ``infos["final_obs"]`` (object array, the last observation of each
      ended env) and ``infos["final_info"]`` (the ended envs' step info, with masks);
    - ``DISABLED``: ``step`` raises ``gymnasium.error.ResetNeeded`` while an env has ended;
      reset it with ``reset(options={"reset_mask": mask})``.

    ## Arguments
    ``gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point",
    autoreset_mode=AutoresetMode.NEXT_STEP, max_episode_steps=None, **kwargs)``: every
    keyword argument of the single env (see its Arguments; validated by it, with its
    errors), plus ``num_envs``, ``autoreset_mode`` and ``max_episode_steps``. The
    ``perturbations`` argument (``disturbance``, ``model_mismatch``, ``action_noise``,
    ``observation_noise``, ...) are the single env's, its batch-first core applies them;
    env ``i`` draws from its own generator exactly the disturbance and noise of a single
    env seeded alike, across autoresets (:class:`~safe_nav_envs.envs.perturbations.NoiseStreams`). A
    ``vector_entry_point`` is registered for every task, so ``gym.make_vec(id, N)``
    (``vectorization_mode=None``) makes this env too; ``"sync"`` still makes
    ``SyncVectorEnv`` of single envs. Built directly:
    ``SafeNavVectorEnv(UnicycleEnv, num_envs=8, goal=(0.4, 0.1))`` (an env class, any
    callable returning a :class:`SafeNavEnv`, or a ``"module:Class"`` entry point).

    ``render_mode="rgb_array"`` renders one frame per env (``render()`` returns a
    tuple of ``N`` frames, each the single env's picture of that env's episode so far:
    the ``VectorEnv`` convention, which ``gymnasium.wrappers.vector.HumanRendering``
    and ``RecordVideo`` read); trajectories are kept only when a render mode is set.
    ``"human"`` is refused: wrap the ``rgb_array`` env in ``HumanRendering`` to watch.

    ## Info
    A dict of arrays, each key ``k`` with its boolean mask ``_k`` (``True`` for the envs
    that report it), as ``SyncVectorEnv`` builds it from single envs: the single env's
    keys (``state`` float64 ``(N, nx)``, the states the envs observe: the true ones unless
    ``observation_noise`` is on; ``unsafe``, ``cost``, ``safety_margin``,
    ``distance_to_goal``, ``action_clipped``; on a step ``out_of_bounds`` and
    ``step_cost``, masked out for envs that reset at this step; with a perturbation on,
    ``true_state`` and, on a step, ``applied_action`` and ``disturbance``), plus
    ``final_obs`` and ``final_info`` in same-step mode.

    Attributes:
        task: The task model shared by every env (``env.unwrapped.task``): the single
            env's, float64, for planners and the CBF filter.
        num_envs: Number of envs ``N``.
        autoreset_mode: The :class:`~gymnasium.vector.AutoresetMode`.
        max_episode_steps: The time limit in steps, or ``None``.
    """

    #: Starts each env keeps ready for its next autoresets (:class:`~safe_nav_envs.envs.starts.StartStreams`).
    START_DEPTH: int = 4

    def __init__(
        self,
        env: str | Callable[..., gym.Env],
        num_envs: int = 1,
        *,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        max_episode_steps: int | None = None,
        **env_kwargs: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        steps = max_episode_steps
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1):
            raise ValueError(f"max_episode_steps must be None or an int >= 1, got {steps!r}")
        try:
            mode = autoreset_mode if isinstance(autoreset_mode, AutoresetMode) else AutoresetMode(autoreset_mode)
        except ValueError:
            modes = [m.value for m in AutoresetMode]
            raise ValueError(
                f"autoreset_mode must be an AutoresetMode or one of {modes}, got {autoreset_mode!r}"
            ) from None
        creator = load_env_creator(env) if isinstance(env, str) else env
        single = creator(**env_kwargs)  # the single env's own argument checks and errors
        if not isinstance(single, SafeNavEnv):
            raise TypeError(f"the vector env needs a SafeNavEnv, {env!r} made {type(single).__name__}")
        if single.render_mode not in (None, "rgb_array"):
            single.close()
            raise ValueError(
                f"render_mode {single.render_mode!r}: the vector env renders 'rgb_array' frames only; "
                "wrap it in gymnasium.wrappers.vector.HumanRendering to watch them"
            )
        self._env = single
        self.task: TaskModel = single.task
        self.num_envs = int(num_envs)
        self.autoreset_mode = mode
        self.max_episode_steps = None if steps is None else int(steps)
        self.render_mode = single.render_mode
        self.metadata = {**single.metadata, "render_modes": ["rgb_array"], "autoreset_mode": mode}
        self.single_observation_space: spaces.Box = single.observation_space
        self.single_action_space: spaces.Box = single.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        n, nx = self.num_envs, self.task.nx
        self._starts = StartStreams(single, n, self.START_DEPTH)
        self._states = np.zeros((n, nx))
        # The single env's perturbation draws, one stream per env (None: the options draw nothing);
        # the observed states are the true ones (the same array) unless observation_noise is on.
        self._noise = NoiseStreams(single.perturbations, self.task, n) if single._noise else None
        self._observed = np.zeros((n, nx)) if single.perturbations.observation_noise else self._states
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._ended = np.zeros(n, dtype=bool)  # SyncVectorEnv's _autoreset_envs
        self._reset_once = False
        self._goals: Tensor | None = None  # (N, goal_dim) while the envs' goals differ, else task.goal
        self._trajectories: list[list[np.ndarray]] = [[] for _ in range(n)] if self.render_mode else []
        self._renderer: Renderer | None = None

    # --- generators and goals -------------------------------------------------
    @property  # type: ignore[misc]  # SyncVectorEnv's read-only tuple, not VectorEnv's settable generator
    def np_random(self) -> tuple[np.random.Generator, ...]:  # type: ignore[override]
        """Every env's start generator, as ``SyncVectorEnv.np_random`` returns its sub-envs'."""
        return tuple(self._starts.generator(i) for i in range(self.num_envs))

    @property
    def np_random_seed(self) -> tuple[int | None, ...]:  # type: ignore[override]
        """Every env's seed (drawn from fresh entropy for a generator not seeded yet)."""
        self.np_random  # noqa: B018 -- creates the generators not made yet, and their seeds
        return tuple(self._starts.seeds)

    @property
    def goals(self) -> np.ndarray:
        """Every env's goal, float64 ``(N, goal_dim)`` (a copy)."""
        if self._goals is None:
            return np.tile(self.task.goal.numpy(), (self.num_envs, 1))
        return self._goals.numpy().copy()

    def _goal_task(self, rows: np.ndarray | slice) -> TaskModel | None:
        """The task for the costs of envs ``rows``: ``None`` (``self.task``) or a view with their goals."""
        if self._goals is None:
            return None
        view = copy.copy(self.task)  # shares everything but the goal
        view.goal = self._goals[rows]
        return view

    # --- Gymnasium API --------------------------------------------------------
    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every env, or those of ``options["reset_mask"]``; see the class docstring for seeds and options.

        Returns:
            The observations of every env ``(N, nx)`` float32 (unchanged for unmasked envs)
            and the reset info of the reset envs.
        """
        n = self.num_envs
        seeds = self._seed_list(seed)
        options = {} if options is None else dict(options)  # never pop from the caller's dict
        mask = self._reset_mask(options.pop("reset_mask")) if "reset_mask" in options else np.ones(n, dtype=bool)
        unknown = set(options) - _VECTOR_OPTION_KEYS
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: {sorted(_VECTOR_OPTION_KEYS)}")
        envs = np.flatnonzero(mask)
        # Validate everything before changing anything.
        generators = {int(i): seeding.np_random(seeds[i]) for i in envs if seeds[i] is not None}
        goals = self._goal_option(options["goal"], envs) if "goal" in options else None
        initial = self._initial_option(options["initial_state"], envs) if "initial_state" in options else None
        for i, (rng, s) in generators.items():
            self._starts.use(i, rng, s)
        if goals is not None:
            self._set_goals(goals, envs)
        if initial is None:
            initial = self._starts.draw(envs.tolist(), ahead=not generators)
        self._ended[envs] = False
        self._reset_rows(envs, initial)
        self._reset_once = True
        info = self._env._batch_info(
            initial, np.zeros(envs.size, dtype=bool), self._goal_task(envs), self._restart_noise(envs)
        )
        self._observe(envs, info)
        infos = _merge({}, n, envs, info)
        return self._observed.astype(np.float32), infos

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every env (next-step mode: reset those that ended at the previous step instead).

        Returns:
            ``(obs (N, nx) float32, rewards (N,) float64, terminations (N,) bool,
            truncations (N,) bool, infos)``.

        Raises:
            gymnasium.error.ResetNeeded: before the first ``reset``, or (``DISABLED``) while an env has ended.
            ValueError: ``actions`` of the wrong shape, or not finite for an env that steps.
        """
        if not self._reset_once:
            raise error.ResetNeeded("Cannot call step() before reset()")
        n = self.num_envs
        u = self._env._check_action(actions, (n,))
        if self.autoreset_mode == AutoresetMode.DISABLED and self._ended.any():
            raise error.ResetNeeded(
                f"envs {np.flatnonzero(self._ended).tolist()} have ended and autoreset_mode is DISABLED: "
                "reset them first, reset(options={'reset_mask': mask})"
            )
        restart = self._ended.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.zeros(n, dtype=bool)
        rows = np.flatnonzero(~restart)
        bad = rows[~np.all(np.isfinite(u[rows]), axis=-1)]
        if bad.size:
            raise ValueError(f"actions must be finite; envs {bad.tolist()} got {u[bad].tolist()}")
        rewards = np.zeros(n)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        infos: dict[str, Any] = {}
        if rows.size:
            sub = slice(None) if rows.size == n else rows  # a view, not a gather, when every env steps
            states, reward, term, out_of_bounds, info = self._env._batch_step(
                self._states[sub], u[sub], self._goal_task(sub), self._draw_noise(rows)
            )
            self._states[sub] = states
            self._observe(sub, info)
            self._elapsed[sub] += 1
            trunc = out_of_bounds & ~term
            if self.max_episode_steps is not None:
                trunc |= self._elapsed[sub] >= self.max_episode_steps  # gym.make's TimeLimit
            rewards[sub], terminated[sub], truncated[sub] = reward, term, trunc
            if self._trajectories:
                for i, state in zip(rows, states, strict=True):
                    self._trajectories[i].append(state.copy())
            ended = term | trunc
            if self.autoreset_mode == AutoresetMode.SAME_STEP and ended.any():
                done = rows[ended]
                final_obs = np.full(n, None, dtype=object)
                for i, obs in zip(done, info["state"][ended].astype(np.float32), strict=True):
                    final_obs[i] = obs  # one array per env, as SyncVectorEnv keeps them
                infos = _merge(infos, n, rows[~ended], {k: v[~ended] for k, v in info.items()})
                infos["final_obs"], infos["_final_obs"] = final_obs, _mask(n, done)
                infos["final_info"] = _merge({}, n, done, {k: v[ended] for k, v in info.items()})
                infos["_final_info"] = _mask(n, done)
                restart[done] = True
            else:
                infos = _merge(infos, n, rows, info)
        restarted = np.flatnonzero(restart)
        if restarted.size:
            starts = self._starts.draw(restarted.tolist(), ahead=True)
            self._reset_rows(restarted, starts)
            reset_info = self._env._batch_info(
                starts, np.zeros(restarted.size, dtype=bool), self._goal_task(restarted), self._restart_noise(restarted)
            )
            self._observe(restarted, reset_info)
            infos = _merge(infos, n, restarted, reset_info)
        self._ended = terminated | truncated
        return self._observed.astype(np.float32), rewards, terminated, truncated, infos

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One RGB frame per env (``None``, with a warning, without a render mode)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to gym.make_vec")
            return None
        if self._renderer is None:
            self._renderer = Renderer("rgb_array", self.metadata["render_fps"])
        shared_goal = self.task.goal
        frames = []
        try:
            for i, trajectory in enumerate(self._trajectories):
                if self._goals is not None:
                    self.task.goal = self._goals[i]  # the scene draws task.goal: show env i's
                frame = self._renderer.draw(self._env.draw_scene, np.asarray(trajectory))
                assert frame is not None
                frames.append(frame)
        finally:
            self.task.goal = shared_goal
        return tuple(frames)

    def close_extras(self, **kwargs: Any) -> None:
        """Close the renderer and the single env."""
        del kwargs
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    # --- helpers --------------------------------------------------------------
    def _restart_noise(self, envs: np.ndarray) -> np.ndarray | None:
        """Start the perturbation draws of reset envs from their generators; their reset observation noise."""
        if self._noise is None:
            return None
        return self._noise.restart(envs.tolist(), [self._starts.generator(i) for i in envs])

    def _draw_noise(self, rows: np.ndarray) -> StepDraws | None:
        """This step's perturbation draws of the stepping envs ``rows``, each from its own stream."""
        if self._noise is None:
            return None
        fresh = self._noise.unstarted(rows).tolist()
        if fresh:  # stepped before it was ever reset, as a single env may be
            self._noise.restart(fresh, [self._starts.generator(i) for i in fresh])
        return self._noise.draw(rows)

    def _observe(self, rows: np.ndarray | slice, info: dict[str, np.ndarray]) -> None:
        """Keep the observed states of ``rows`` (``info["state"]``) when they differ from the true ones."""
        if self._observed is not self._states:
            self._observed[rows] = info["state"]

    def _reset_rows(self, envs: np.ndarray, states: np.ndarray) -> None:
        self._states[envs] = states
        self._elapsed[envs] = 0
        if self._trajectories:
            for i, state in zip(envs, states, strict=True):
                self._trajectories[i] = [state.copy()]

    def _seed_list(self, seed: int | Sequence[int | None] | None) -> list[int | None]:
        """SyncVectorEnv's seeds: ``None`` for all, ``s + i``, or one per env."""
        n = self.num_envs
        if seed is None:
            return [None] * n
        if isinstance(seed, int | np.integer):
            return [int(seed) + i for i in range(n)]
        seeds = list(seed)
        if len(seeds) != n:
            raise ValueError(
                f"If seeds are passed as a list the length must match num_envs={n} but got length={len(seeds)}."
            )
        return [None if s is None else int(s) if isinstance(s, np.integer) else s for s in seeds]

    def _reset_mask(self, mask: Any) -> np.ndarray:
        """``options["reset_mask"]``, checked as ``SyncVectorEnv`` checks it (same errors)."""
        n = self.num_envs
        if not isinstance(mask, np.ndarray):
            raise TypeError(f"`options['reset_mask']` must be a numpy array, got {type(mask)}")
        if mask.shape != (n,):
            raise ValueError(f"`options['reset_mask']` must have shape `({n},)`, got {mask.shape}")
        if mask.dtype != np.bool_:
            raise TypeError(f"`options['reset_mask']` must have `dtype=np.bool_`, got {mask.dtype}")
        if not np.any(mask):
            raise ValueError(
                "`options['reset_mask']` must contain a boolean array with at least one True value, "
                f"got reset_mask={mask}"
            )
        return mask

    def _per_env(self, name: str, value: Any, size: int) -> tuple[np.ndarray, bool]:
        """``value`` as ``(size,)`` for every env or ``(N, size)`` per env; ``(array, per_env)``."""
        arr = np.asarray(value.detach().cpu() if isinstance(value, Tensor) else value, dtype=np.float64)
        if arr.ndim == 2:
            if arr.shape != (self.num_envs, size):
                raise ValueError(f"{name} must have shape ({size},) or ({self.num_envs}, {size}), got {arr.shape}")
            return arr, True
        return arr, False

    def _goal_option(self, value: Any, envs: np.ndarray) -> np.ndarray:
        """The envs' goals after ``options["goal"]``: ``(N, goal_dim)``, every given row validated."""
        arr, per_env = self._per_env("goal", value, self.task.goal_dim)
        goals = self.goals
        if per_env:
            for i in envs:
                try:
                    goals[i] = self.task.validate_goal(arr[i]).numpy()
                except ValueError as err:
                    raise ValueError(f"env {i}: {err}") from err
        else:
            goals[envs] = self.task.validate_goal(arr).numpy()
        if not np.all(goals == goals[0]):
            self._check_goal_broadcast(torch.as_tensor(goals))
        return goals

    def _set_goals(self, goals: np.ndarray, envs: np.ndarray) -> None:
        """Give the envs ``goals (N, goal_dim)``: one shared goal moves ``task.goal``, differing ones stay here."""
        self._starts.discard()  # starts drawn ahead assumed the old goal
        if np.all(goals == goals[0]):
            self.task.set_goal(goals[0])
            self._goals = None
        else:
            self._goals = torch.as_tensor(goals)

    def _check_goal_broadcast(self, goals: Tensor) -> None:
        """Refuse per-env goals unless the costs of a goal view ``(N, goal_dim)`` equal the task's, env by env.

        The reference is the task itself with env ``i``'s goal, on env ``i``'s state, for env 0
        and the first env whose goal differs from it.
        """
        view = copy.copy(self.task)
        view.goal = goals
        x = torch.as_tensor(self._states)
        u = torch.zeros(self.num_envs, self.task.nu, dtype=x.dtype)
        refused = ValueError(
            f"{type(self.task).__name__}'s costs do not broadcast a per-env goal (N, goal_dim) against "
            "position(x); give every env the same goal"
        )
        try:
            batched = (view.distance_to_goal(x), view.running_cost(x, u))
        except (RuntimeError, IndexError, ValueError) as err:
            raise refused from err
        shared = self.task.goal
        try:
            for i in {0, int(torch.any(goals != goals[0], dim=-1).nonzero()[0, 0])}:
                self.task.goal = goals[i]
                one = (self.task.distance_to_goal(x[i]), self.task.running_cost(x[i], u[i]))
                pairs = zip(batched, one, strict=True)
                if not all(b.shape == (self.num_envs,) and torch.allclose(b[i], o) for b, o in pairs):
                    raise refused
        finally:
            self.task.goal = shared

    def _initial_option(self, value: Any, envs: np.ndarray) -> np.ndarray:
        """``options["initial_state"]`` for the reset envs, each row checked as the single env checks it."""
        arr, per_env = self._per_env("initial_state", value, self.task.nx)
        if not per_env:
            return np.tile(self._env._checked_start(arr), (envs.size, 1))
        rows = []
        for i in envs:
            try:
                rows.append(self._env._checked_start(arr[i]))
            except ValueError as err:
                raise ValueError(f"env {i}: {err}") from err
        return np.stack(rows)


def _mask(n: int, rows: np.ndarray) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    mask[rows] = True
    return mask


def _merge(infos: dict[str, Any], n: int, rows: np.ndarray, info: dict[str, np.ndarray]) -> dict[str, Any]:
    """Put the batched ``info`` of envs ``rows`` into ``infos`` with ``_key`` masks, as ``VectorEnv._add_info`` does."""
    if rows.size == 0:
        return infos  # no env reports these keys (SyncVectorEnv would not create them)
    for key, value in info.items():
        if key not in infos:
            infos[key] = np.zeros((n, *value.shape[1:]), dtype=value.dtype)
            infos[f"_{key}"] = np.zeros(n, dtype=bool)
        infos[key][rows] = value
        infos[f"_{key}"][rows] = True
    return infos
