"""The RL wrappers of :mod:`wrappers.rl` for a Gymnasium ``VectorEnv``: one batch, the same numbers.

Each wrapper here is the vector form of its single-env namesake and computes with the
same plain function (no second copy of a transform), row by row equal to a
``DummyVecEnv``/``SyncVectorEnv`` of the single wrappers:

- :class:`VectorEpisodeSuccess` (:func:`~wrappers.rl.running_success`),
- :class:`VectorNormalizeAction` (:func:`~wrappers.rl.denormalize_action`),
- :class:`VectorShapedObservation` (:meth:`~wrappers.rl.ObservationShaping.transform`),
- :class:`VectorGoalProgressReward` (:func:`~wrappers.rl.goal_progress`).

They work in every :class:`~gymnasium.vector.AutoresetMode` (read from
``env.metadata["autoreset_mode"]``; missing means ``NEXT_STEP``, as Gymnasium's
``RecordEpisodeStatistics`` assumes). In ``SAME_STEP`` mode an env that ends is reset
within the step: its step info is in ``infos["final_info"]`` and its last observation in
``infos["final_obs"]``, while the top-level info of that env is its new episode's reset
info. The per-step keys a wrapper adds (``min_<key>``, ``is_success``,
``reward_unshaped``, ``normalized_action_clipped``) therefore go into ``final_info`` for
the envs that ended and into the top level for the others, and the per-episode state
restarts from the reset info. That is why these are not Gymnasium's
``TransformObservation``/``TransformAction``: its observation wrappers refuse
``SAME_STEP`` (and would leave ``final_obs`` raw), and neither puts an info key where the
step's info is.

Like :mod:`wrappers.rl`, this module depends on gymnasium and numpy only.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space

from wrappers.rl import (
    ObservationShaping,
    _box_action,
    _clipped_flag,
    _finite_box_bounds,
    _progress_settings,
    _success_threshold,
    goal_progress,
    running_success,
)

__all__ = [
    "EpisodeVectorWrapper",
    "StepRows",
    "VectorEpisodeSuccess",
    "VectorGoalProgressReward",
    "VectorNormalizeAction",
    "VectorShapedObservation",
    "autoreset_mode",
    "put_info",
]

#: A goal getter for a vector env: ``(goal_dim,)`` shared by every env, or ``(N, goal_dim)``.
VectorGoalGetter = Callable[[], Any]


def autoreset_mode(env: VectorEnv[Any, Any, Any]) -> AutoresetMode:
    """``env.metadata["autoreset_mode"]`` (a string is converted), ``NEXT_STEP`` if missing.

    Raises:
        ValueError: An entry that is no autoreset mode.
    """
    mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
    try:
        return mode if isinstance(mode, AutoresetMode) else AutoresetMode(mode)
    except ValueError:
        raise ValueError(f"env.metadata['autoreset_mode'] is {mode!r}, not an AutoresetMode") from None


def put_info(infos: dict[str, Any], key: str, values: Any, rows: np.ndarray) -> None:
    """Set ``infos[key][rows] = values[rows]`` with its ``_key`` mask, keeping what other rows reported.

    Args:
        infos: A vector info dict (changed in place).
        key: The entry.
        values: ``(N, ...)`` values, of which only ``rows`` are used.
        rows: ``(N,)`` bool, the envs that report ``key``.
    """
    values = np.asarray(values)
    if not np.any(rows):
        return  # as SyncVectorEnv: a key no env reports is not created
    if key not in infos:
        infos[key] = np.zeros_like(values)
        infos[f"_{key}"] = np.zeros(rows.shape, dtype=bool)
    infos[key][rows] = values[rows]
    infos[f"_{key}"] = infos[f"_{key}"] | rows


class StepRows:
    """Which envs did what in one vector step, and where their step info is.

    Attributes:
        infos: The step's vector info dict.
        stepped: ``(N,)`` bool, envs that took a step (all but next-step autoresets).
        ended: ``(N,)`` bool, envs whose episode ended at this step.
        restarted: ``(N,)`` bool, envs whose top-level info is a new episode's reset info
            (same-step mode: the ended envs; next-step mode: those that ended at the last step).
        same_step: Same-step mode: the ended envs' step info is ``infos["final_info"]``.
    """

    def __init__(
        self, infos: dict[str, Any], stepped: np.ndarray, ended: np.ndarray, restarted: np.ndarray, same_step: bool
    ) -> None:
        self.infos, self.stepped, self.ended, self.restarted = infos, stepped, ended, restarted
        self.same_step = same_step
        self._final = self.ended if same_step else np.zeros_like(ended)  # step info in final_info

    def value(self, key: str, rows: np.ndarray | None = None) -> np.ndarray:
        """The step info's ``key`` of the envs ``rows`` (default: every env that stepped), ``(N, ...)``.

        Entries of other envs are unspecified.

        Raises:
            KeyError: If one of those envs did not report ``key``.
        """
        want = self.stepped if rows is None else rows & self.stepped
        parts = [(self.infos, want & ~self._final), (self.infos.get("final_info", {}), want & self._final)]
        out: np.ndarray | None = None
        for infos, part in parts:
            if not np.any(part):
                continue
            if key not in infos or not np.all(infos[f"_{key}"][part]):
                raise KeyError(f"the step info has no {key!r} for envs {np.flatnonzero(part).tolist()}")
            if out is None:
                out = np.array(infos[key])
            else:
                out[part] = infos[key][part]
        if out is None:
            raise KeyError(f"no env stepped, so there is no step value of {key!r}")
        return out

    def put(self, key: str, values: Any, rows: np.ndarray | None = None) -> None:
        """Add ``key`` to the step info of the envs ``rows`` (default: every env that stepped)."""
        rows = self.stepped if rows is None else rows & self.stepped
        put_info(self.infos, key, values, rows & ~self._final)
        if np.any(rows & self._final):
            put_info(self.infos["final_info"], key, values, rows & self._final)


class EpisodeVectorWrapper(VectorWrapper[Any, Any, Any, Any, Any]):
    """Base of wrappers that keep per-env episode state, in any autoreset mode.

    Subclasses implement :meth:`start` (new episodes began in some envs: read their reset
    info) and :meth:`on_step` (a step: read and add step info, change rewards); this base
    tracks which envs stepped, ended and restarted (:class:`StepRows`) and handles
    ``reset(options={"reset_mask": mask})`` (only the masked envs restart).
    """

    def __init__(self, env: VectorEnv[Any, Any, Any]) -> None:
        super().__init__(env)
        self.autoreset_mode = autoreset_mode(env)
        self._ended = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: Any = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        mask = (options or {}).get("reset_mask")  # read first: SyncVectorEnv pops it from the caller's dict
        rows = np.ones(self.num_envs, dtype=bool) if mask is None else np.array(mask, dtype=bool)
        obs, infos = self.env.reset(seed=seed, options=options)
        self._ended &= ~rows
        self.start(rows, infos)
        return obs, infos

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        ended = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        next_step = self.autoreset_mode == AutoresetMode.NEXT_STEP
        restarted = self._ended.copy() if next_step else np.zeros_like(ended)
        same_step = self.autoreset_mode == AutoresetMode.SAME_STEP
        if same_step:
            restarted = ended.copy()
        rows = StepRows(infos, ~self._ended if next_step else np.ones_like(ended), ended, restarted, same_step)
        rewards = self.on_step(rows, np.asarray(rewards))
        if np.any(restarted):
            self.start(restarted, infos)
        self._ended = ended
        return obs, rewards, terminated, truncated, infos

    def start(self, rows: np.ndarray, infos: dict[str, Any]) -> None:
        """New episodes began in the envs ``rows`` ``(N,)`` bool; ``infos`` (top level) holds their reset info."""
        raise NotImplementedError

    def on_step(self, rows: StepRows, rewards: np.ndarray) -> np.ndarray:
        """One step (before :meth:`start` of the envs that restarted within it); returns the rewards ``(N,)``."""
        raise NotImplementedError


def _reset_value(infos: dict[str, Any], key: str, rows: np.ndarray, who: str) -> np.ndarray:
    if key not in infos or not np.all(infos[f"_{key}"][rows]):
        raise KeyError(f"info has no {key!r}; {who} needs it at reset and every step")
    return np.asarray(infos[key], dtype=np.float64)


class VectorEpisodeSuccess(EpisodeVectorWrapper):
    """:class:`~wrappers.rl.EpisodeSuccess` per env: ``is_success`` at each episode's end, ``min_<key>`` always.

    Args:
        env: A vector env whose reset and step infos carry ``key`` for every env.
        threshold: Success when ``info[key] <= threshold`` at some step (the reset state counts too).
        key: The info entry to watch.
    """

    def __init__(self, env: VectorEnv[Any, Any, Any], threshold: float, key: str = "distance_to_goal") -> None:
        super().__init__(env)
        self.threshold = _success_threshold(threshold)
        self.key = key
        self._min = np.full(self.num_envs, np.inf)

    def start(self, rows: np.ndarray, infos: dict[str, Any]) -> None:
        self._min[rows] = _reset_value(infos, self.key, rows, type(self).__name__)[rows]
        put_info(infos, f"min_{self.key}", self._min, rows)

    def on_step(self, rows: StepRows, rewards: np.ndarray) -> np.ndarray:
        try:
            value = rows.value(self.key)
        except KeyError as err:
            raise KeyError(f"{err.args[0]}; {type(self).__name__} needs it at reset and every step") from None
        low, success = running_success(self._min, value, self.threshold)
        self._min = np.where(rows.stepped, low, self._min)
        rows.put(f"min_{self.key}", low)
        rows.put("is_success", success, rows.ended)
        return rewards


class VectorGoalProgressReward(EpisodeVectorWrapper):
    """:class:`~wrappers.rl.GoalProgressReward` per env: ``weight (d - gamma d')`` plus the one-off goal bonus.

    The rewards become float64 (the shaping's precision); ``info["reward_unshaped"]`` keeps the
    env's. Arguments as :class:`~wrappers.rl.GoalProgressReward`'s (same checks and errors).
    """

    def __init__(
        self,
        env: VectorEnv[Any, Any, Any],
        weight: float,
        gamma: float,
        key: str = "distance_to_goal",
        bonus: float = 0.0,
        threshold: float | None = None,
    ) -> None:
        super().__init__(env)
        self.weight, self.gamma, self.bonus, self.threshold = _progress_settings(weight, gamma, bonus, threshold)
        self.key = key
        self._d = np.zeros(self.num_envs)
        self._reached = np.zeros(self.num_envs, dtype=bool)

    def start(self, rows: np.ndarray, infos: dict[str, Any]) -> None:
        self._d[rows] = _reset_value(infos, self.key, rows, type(self).__name__)[rows]
        self._reached[rows] = self._d[rows] <= self.threshold  # a start inside the region earns no bonus

    def on_step(self, rows: StepRows, rewards: np.ndarray) -> np.ndarray:
        try:
            d_next = rows.value(self.key).astype(np.float64)
        except KeyError as err:
            raise KeyError(f"{err.args[0]}; {type(self).__name__} needs it at reset and every step") from None
        reward = rewards.astype(np.float64)
        rows.put("reward_unshaped", reward)
        shaped, reached = goal_progress(
            reward, self._d, d_next, self._reached, self.weight, self.gamma, self.bonus, self.threshold
        )
        self._d = np.where(rows.stepped, d_next, self._d)
        self._reached = np.where(rows.stepped, reached, self._reached)
        return np.where(rows.stepped, shaped, reward)


class VectorNormalizeAction(EpisodeVectorWrapper):
    """:class:`~wrappers.rl.NormalizeAction` for a batch: the agent acts in ``[-1, 1]^nu`` in every env.

    ``-1``/``+1`` map exactly onto the env's ``low``/``high``; an env whose action row has a
    NaN or inf gets it unchanged (the env rejects it); ``info["normalized_action_clipped"]``
    flags rows with an entry outside ``[-1, 1]``.

    Args:
        env: A vector env with a finite Box ``single_action_space``.

    Raises:
        TypeError, ValueError: A single action space that is not a finite Box.
    """

    def __init__(self, env: VectorEnv[Any, Any, Any]) -> None:
        super().__init__(env)
        single = env.single_action_space
        self._low, self._high = _finite_box_bounds(single, "single action space")
        self._dtype = single.dtype
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=single.shape, dtype=self._dtype)  # type: ignore[arg-type]
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._last: np.ndarray = np.zeros(0)

    def actions(self, actions: Any) -> np.ndarray:
        """Map normalised actions ``(N, nu)`` onto the env's box, in its dtype."""
        return _box_action(actions, self._low, self._high, self._dtype)

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        self._last = np.asarray(actions)
        return super().step(self.actions(actions))

    def start(self, rows: np.ndarray, infos: dict[str, Any]) -> None:
        del rows, infos  # no episode state

    def on_step(self, rows: StepRows, rewards: np.ndarray) -> np.ndarray:
        flag = np.broadcast_to(_clipped_flag(self._last.reshape(self.num_envs, -1)), (self.num_envs,))
        rows.put("normalized_action_clipped", flag)
        return rewards


class VectorShapedObservation(VectorWrapper[Any, Any, Any, Any, Any]):
    """:class:`~wrappers.rl.ShapedObservation` for a batch, including same-step ``final_obs``.

    Args:
        env: A vector env with a finite Box ``single_observation_space`` of raw states.
        shaping: Which coordinates are angles and which form the position.
        goal_fn: Returns the current goal, ``(goal_dim,)`` for every env or ``(N, goal_dim)`` per
            env (e.g. ``lambda: env.unwrapped.goals``); read on every observation. Required
            when ``shaping.position_indices`` is non-empty.

    Raises:
        ValueError: A missing ``goal_fn``; TypeError/ValueError: a raw space that is not a finite Box.
    """

    def __init__(
        self, env: VectorEnv[Any, Any, Any], shaping: ObservationShaping, goal_fn: VectorGoalGetter | None = None
    ) -> None:
        super().__init__(env)
        shaping.check_goal_source(goal_fn)
        self.shaping = shaping
        self.goal_fn = goal_fn
        self.single_observation_space = shaping.shaped_space(env.single_observation_space)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)

    def observations(self, observations: Any, rows: np.ndarray | None = None) -> np.ndarray:
        """Shape the raw observations of every env ``(N, n)``, or of the envs ``rows`` (int indices)."""
        goal = None if self.goal_fn is None else np.asarray(self.goal_fn(), dtype=np.float64)
        if goal is not None and goal.ndim == 2 and rows is not None:
            goal = goal[rows]
        return self.shaping.transform(observations, goal)

    def reset(self, *, seed: Any = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        obs, infos = self.env.reset(seed=seed, options=options)
        return self.observations(obs), infos

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        if "final_obs" in infos:
            done = np.flatnonzero(infos["_final_obs"])
            if done.size:
                final = infos["final_obs"].copy()  # a new object array: the env's stays as it gave it
                shaped = self.observations(np.stack(list(final[done])), done)
                for i, row in zip(done, shaped, strict=True):
                    final[i] = row
                infos["final_obs"] = final
        return self.observations(obs), rewards, terminated, truncated, infos
