"""Gymnasium wrappers that make a raw-state control env learnable by RL.

The SafeNav envs observe the full raw state and act in physical units, which
is what planners and the CBF filter want. RL wants bounded, continuous
features and actions in ``[-1, 1]``. These wrappers provide that shaping
outside the envs, so the planners keep the raw interface:

- :class:`ShapedObservation` (configured by a frozen :class:`ObservationShaping`):
  every angle becomes ``(cos, sin)`` (no jump at ``+-pi``) and the
  goal-relative position ``goal - position`` is appended (read live from a goal
  getter, so a goal moved by ``reset(options=...)`` is seen at once).
- :class:`NormalizeAction`: the agent acts in ``[-1, 1]^nu``; the wrapper maps
  that affinely onto the env's box, *exactly* onto ``low``/``high`` at ``-1``/``+1``.
- :class:`GoalProgressReward`: adds the potential-based shaping term
  ``w (d - gamma d')`` of the goal distance (Ng et al., 1999): a dense signal for
  progress that leaves the optimal policy of the discounted task unchanged.
- :class:`EpisodeSuccess`: marks ``info["is_success"]`` at the end of an
  episode if a distance in ``info`` came within a threshold, the key SB3's
  ``EvalCallback`` reports as a success rate.

The same transforms are available as plain functions
(:meth:`ObservationShaping.transform`, :func:`normalize_action`,
:func:`denormalize_action`, :func:`goal_progress`, :func:`running_success`) so an
agent can apply them to raw observations without a wrapped env, and so the vector
versions of these wrappers (:mod:`wrappers.rl_vector`) compute with the same code.
This module depends on gymnasium and numpy only: it never imports
``safe_nav_envs`` or ``agents``; task knowledge comes in through the angle indices
and the goal getter.

Why not ``gymnasium.wrappers.RescaleAction``: it inverts ``y = a x + b`` as
``(y - b) / a`` in the box's dtype, which does not land exactly on the bounds
for general boxes (many random float32 boxes miss ``high`` or ``low`` by one
ulp, DECISIONS.md#normalize-action-exact). It happens to be exact for the two
SafeNav boxes, but
"``+1`` is the upper bound" should not depend on the numbers, so
:func:`denormalize_action` uses the interpolation ``(1 - t) low + t high``,
which is exact at ``t = 0`` and ``t = 1`` in IEEE arithmetic.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = [
    "EpisodeSuccess",
    "GoalProgressReward",
    "NormalizeAction",
    "ObservationShaping",
    "ShapedObservation",
    "denormalize_action",
    "goal_progress",
    "normalize_action",
    "running_success",
]

GoalGetter = Callable[[], Sequence[float] | np.ndarray]


def _finite_box_bounds(space: spaces.Space[Any], what: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(space, spaces.Box):
        raise TypeError(f"{what} must be a gymnasium.spaces.Box, got {type(space).__name__}")
    low = np.asarray(space.low, dtype=np.float64)
    high = np.asarray(space.high, dtype=np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError(f"{what} must have finite bounds, got low={low.tolist()}, high={high.tolist()}")
    if np.any(low >= high):
        raise ValueError(f"{what} needs low < high in every component, got low={low.tolist()}, high={high.tolist()}")
    return low, high


def denormalize_action(action: np.ndarray | Sequence[float], low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map a normalised action in ``[-1, 1]`` onto the box ``[low, high]``.

    Computed in float64 as ``(1 - t) low + t high`` with ``t = (a + 1) / 2``, so
    ``-1 -> low`` and ``+1 -> high`` exactly; entries outside ``[-1, 1]`` are
    clipped first (SB3 already squashes or clips, this is a guard).

    Args:
        action: Normalised action ``(..., nu)``.
        low: Lower bounds ``(nu,)``.
        high: Upper bounds ``(nu,)``.

    Returns:
        The action in physical units, float64 ``(..., nu)``, inside ``[low, high]``.
    """
    low = np.asarray(low, dtype=np.float64)
    high = np.asarray(high, dtype=np.float64)
    t = (np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0) + 1.0) * 0.5
    # The final clip only guards against a rounding overshoot strictly inside the box.
    return np.clip((1.0 - t) * low + t * high, low, high)


def normalize_action(action: np.ndarray | Sequence[float], low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map an action in ``[low, high]`` to ``[-1, 1]`` (the inverse of :func:`denormalize_action`).

    Args:
        action: Action in physical units ``(..., nu)``.
        low: Lower bounds ``(nu,)``.
        high: Upper bounds ``(nu,)``.

    Returns:
        The normalised action, float64 ``(..., nu)``, clipped to ``[-1, 1]``.
    """
    low = np.asarray(low, dtype=np.float64)
    high = np.asarray(high, dtype=np.float64)
    u = np.asarray(action, dtype=np.float64)
    return np.clip(2.0 * (u - low) / (high - low) - 1.0, -1.0, 1.0)


def _box_action(action: np.ndarray, low: np.ndarray, high: np.ndarray, dtype: Any) -> np.ndarray:
    """:func:`denormalize_action` in ``dtype``, each action row ``(..., nu)`` with a non-finite entry passed as is.

    A NaN or inf must reach the env unclipped so that the env rejects it with its own error.
    """
    a = np.asarray(action, dtype=np.float64)
    out = denormalize_action(a, low, high)
    bad = ~np.all(np.isfinite(a), axis=-1)
    if np.any(bad):
        out[bad] = a[bad]
    return out.astype(dtype)


def _clipped_flag(action: np.ndarray) -> np.ndarray:
    """``info["normalized_action_clipped"]``: any entry of an action row ``(..., nu)`` outside ``[-1, 1]``."""
    return np.any(np.abs(np.asarray(action, dtype=np.float64)) > 1.0, axis=-1)


def goal_progress(
    reward: Any,
    distance: Any,
    next_distance: Any,
    reached: Any,
    weight: float,
    gamma: float,
    bonus: float = 0.0,
    threshold: float = float("inf"),
) -> tuple[np.ndarray, np.ndarray]:
    """The reward of :class:`GoalProgressReward` for one step, elementwise over any batch shape.

    ``reward + weight * (distance - gamma * next_distance)``, plus ``bonus`` where the goal
    region (``next_distance <= threshold``) is entered for the first time in the episode.

    Args:
        reward: The env's reward ``(...)``.
        distance: Distance to the goal before the step ``(...)``.
        next_distance: Distance after the step ``(...)``.
        reached: Whether the region was reached earlier in the episode ``(...)``, bool.
        weight: Scale of the potential.
        gamma: Discount of the shaping term.
        bonus: One-off reward on entering the region (0: none).
        threshold: Radius of the goal region.

    Returns:
        ``(shaped reward float64 (...), reached after the step bool (...))``.
    """
    d_next = np.asarray(next_distance, dtype=np.float64)
    shaped = np.asarray(reward, dtype=np.float64) + weight * (np.asarray(distance, dtype=np.float64) - gamma * d_next)
    hit = np.logical_and(bonus > 0, np.logical_and(~np.asarray(reached, dtype=bool), d_next <= threshold))
    # Adding 0.0 where there is no bonus leaves every reward bit for bit as it was.
    return shaped + np.where(hit, bonus, 0.0), np.logical_or(reached, hit)


def _progress_settings(
    weight: float, gamma: float, bonus: float, threshold: float | None
) -> tuple[float, float, float, float]:
    """:class:`GoalProgressReward`'s checked ``(weight, gamma, bonus, threshold)`` (``None`` threshold: ``inf``)."""
    if not (np.isfinite(weight) and weight >= 0):
        raise ValueError(f"weight must be finite and >= 0, got {weight!r}")
    if not 0 < gamma <= 1:
        raise ValueError(f"gamma must lie in (0, 1], got {gamma!r}")
    if not (np.isfinite(bonus) and bonus >= 0):
        raise ValueError(f"bonus must be finite and >= 0, got {bonus!r}")
    if bonus > 0 and (threshold is None or not threshold > 0):
        raise ValueError(f"a goal bonus needs a threshold > 0, got {threshold!r}")
    return float(weight), float(gamma), float(bonus), float("inf") if threshold is None else float(threshold)


def _success_threshold(threshold: float) -> float:
    if not np.isfinite(threshold):
        raise ValueError(f"threshold must be finite, got {threshold!r}")
    return float(threshold)


def running_success(running_min: Any, value: Any, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """:class:`EpisodeSuccess`'s update, elementwise: the running minimum of ``value``, and is it ``<= threshold``?

    Args:
        running_min: The minimum so far ``(...)`` (``inf`` at the start of an episode).
        value: The new value ``(...)``.
        threshold: Success threshold.

    Returns:
        ``(new minimum float64 (...), success bool (...))``.
    """
    low = np.minimum(np.asarray(running_min, dtype=np.float64), np.asarray(value, dtype=np.float64))
    return low, low <= threshold


@dataclass(frozen=True)
class ObservationShaping:
    """How a raw state observation becomes an RL feature vector.

    The shaped vector is ``[plain coordinates, cos/sin of each angle, goal - position, body-frame goal]``:
    the non-angle coordinates in their original order, then ``cos(a_i), sin(a_i)``
    for each angle index in order, then ``goal - obs[position_indices]`` (omitted
    when ``position_indices`` is empty). Absolute position is kept because the
    obstacles and walls are fixed in the world frame.

    With ``body_frame_angle`` set, ``goal - position`` rotated into the frame of
    that angle (the heading) is appended as well: ``(dx cos a + dy sin a,
    -dx sin a + dy cos a)``. Steering towards the goal is then a function of
    two inputs instead of a product of four, which an MLP learns much faster.

    Attributes:
        angle_indices: Indices of the raw observation that are angles.
        position_indices: Indices of the raw observation that form the position
            the goal refers to (``(0, 1)`` for both SafeNav tasks), or ``()`` for
            no goal-relative block.
        body_frame_angle: Index of the heading angle for the body-frame goal
            vector, or None (needs exactly two position indices).
    """

    angle_indices: tuple[int, ...] = ()
    position_indices: tuple[int, ...] = (0, 1)
    body_frame_angle: int | None = None

    def __post_init__(self) -> None:
        for name in ("angle_indices", "position_indices"):
            idx = tuple(int(i) for i in getattr(self, name))
            if any(i < 0 for i in idx) or len(set(idx)) != len(idx):
                raise ValueError(f"{name} must be distinct non-negative indices, got {getattr(self, name)}")
            # Normalise lists (e.g. from JSON) to tuples so the config stays hashable.
            object.__setattr__(self, name, idx)
        if set(self.angle_indices) & set(self.position_indices):
            raise ValueError("an index cannot be both an angle and a position coordinate")
        if self.body_frame_angle is not None:
            if len(self.position_indices) != 2:
                raise ValueError("body_frame_angle needs exactly two position_indices (a planar position)")
            if int(self.body_frame_angle) < 0 or self.body_frame_angle in self.position_indices:
                raise ValueError(f"body_frame_angle must be a non-position index >= 0, got {self.body_frame_angle}")
            object.__setattr__(self, "body_frame_angle", int(self.body_frame_angle))

    def _extra(self) -> int:
        return 2 if self.body_frame_angle is not None else 0

    def check_goal_source(self, goal_fn: object) -> None:
        """A wrapper's check of its goal getter: one is needed when there is a goal-relative block.

        Raises:
            ValueError: ``goal_fn`` is ``None`` while :attr:`position_indices` is non-empty.
        """
        if self.position_indices and goal_fn is None:
            raise ValueError("goal_fn is required when shaping.position_indices is non-empty")

    def shaped_size(self, raw_size: int) -> int:
        """Length of the shaped vector for a raw observation of length ``raw_size``."""
        self._check_size(raw_size)
        return raw_size + len(self.angle_indices) + len(self.position_indices) + self._extra()

    def transform(self, obs: np.ndarray, goal: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
        """Shape one raw observation ``(n,)`` (or a batch ``(..., n)``) into float32 features.

        Args:
            obs: Raw observation(s).
            goal: Goal position, one entry per position index ``(k,)``, or one goal per
                observation of a batch ``(..., k)``; required when ``position_indices`` is non-empty.

        Returns:
            The shaped features, float32 ``(..., shaped_size(n))``.

        Raises:
            ValueError: On a size mismatch, a missing goal, or a non-finite value.
        """
        x = np.asarray(obs, dtype=np.float64)
        if x.ndim == 0:
            raise ValueError("observation must be at least 1-D")
        n = x.shape[-1]
        self._check_size(n)
        if not np.all(np.isfinite(x)):
            raise ValueError(f"observation must be finite, got {x.tolist()}")
        plain = [i for i in range(n) if i not in self.angle_indices]
        parts = [x[..., plain]]
        if self.angle_indices:
            ang = x[..., list(self.angle_indices)]
            # Interleave (cos a_i, sin a_i) per angle.
            parts.append(np.stack((np.cos(ang), np.sin(ang)), axis=-1).reshape(*ang.shape[:-1], -1))
        if self.position_indices:
            if goal is None:
                raise ValueError("a goal is required: position_indices is non-empty")
            g = np.asarray(goal, dtype=np.float64)
            k = len(self.position_indices)
            if g.shape not in ((k,), (*x.shape[:-1], k)) or not np.all(np.isfinite(g)):
                raise ValueError(
                    f"goal must be finite with shape ({k},) or (batch..., {k}) = {(*x.shape[:-1], k)}, got {g.tolist()}"
                )
            rel = g - x[..., list(self.position_indices)]
            parts.append(rel)
            if self.body_frame_angle is not None:
                c, s = np.cos(x[..., self.body_frame_angle]), np.sin(x[..., self.body_frame_angle])
                dx, dy = rel[..., 0], rel[..., 1]
                parts.append(np.stack((c * dx + s * dy, -s * dx + c * dy), axis=-1))
        return np.concatenate(parts, axis=-1).astype(np.float32)

    def shaped_space(self, raw_space: spaces.Space[Any]) -> spaces.Box:
        """The Box of shaped observations for a raw Box (finite bounds required).

        Plain coordinates keep their bounds, cos/sin lie in ``[-1, 1]``, and
        ``goal - position`` lies in ``[low - high, high - low]`` of the position
        coordinates (any goal inside the raw box).
        """
        low, high = _finite_box_bounds(raw_space, "observation space")
        n = low.shape[0]
        self._check_size(n)
        plain = [i for i in range(n) if i not in self.angle_indices]
        k = 2 * len(self.angle_indices)
        pos = list(self.position_indices)
        span = high[pos] - low[pos]
        # A rotated vector is bounded by the norm of the position span in every component.
        body = np.full(self._extra(), float(np.linalg.norm(span))) if self._extra() else np.zeros(0)
        new_low = np.concatenate((low[plain], -np.ones(k), -span, -body))
        new_high = np.concatenate((high[plain], np.ones(k), span, body))
        return spaces.Box(new_low.astype(np.float32), new_high.astype(np.float32), dtype=np.float32)

    def _check_size(self, n: int) -> None:
        heading = () if self.body_frame_angle is None else (self.body_frame_angle,)
        used = self.angle_indices + self.position_indices + heading
        if used and max(used) >= n:
            raise ValueError(f"observation of size {n} has no index {max(used)} (shaping {self})")


class ShapedObservation(gym.ObservationWrapper[np.ndarray, Any, np.ndarray]):
    """Replace angles by ``(cos, sin)`` and append the goal-relative position.

    Example::

        task = env.unwrapped.task
        env = ShapedObservation(env, ObservationShaping(task.angle_indices), goal_fn=lambda: task.goal.numpy())

    Args:
        env: An env with a finite Box observation space of raw states.
        shaping: Which coordinates are angles and which form the position.
        goal_fn: Returns the current goal; called on every observation so a
            goal changed at reset is picked up. Required when
            ``shaping.position_indices`` is non-empty.
    """

    def __init__(self, env: gym.Env[np.ndarray, Any], shaping: ObservationShaping, goal_fn: GoalGetter | None = None):
        super().__init__(env)
        shaping.check_goal_source(goal_fn)
        self.shaping = shaping
        self.goal_fn = goal_fn
        self.observation_space = shaping.shaped_space(env.observation_space)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        """Shape one raw observation."""
        goal = None if self.goal_fn is None else self.goal_fn()
        return self.shaping.transform(observation, goal)


class NormalizeAction(gym.ActionWrapper[Any, np.ndarray, np.ndarray]):
    """Let the agent act in ``[-1, 1]^nu``; map affinely onto the env's finite Box.

    ``-1`` maps to ``low`` and ``+1`` to ``high`` exactly (see
    :func:`denormalize_action`). A normalised action outside ``[-1, 1]`` is
    clipped and flagged in ``info["normalized_action_clipped"]``; NaN is passed
    through so the env rejects it with its own error.

    Args:
        env: An env with a finite Box action space.
    """

    def __init__(self, env: gym.Env[Any, np.ndarray]):
        super().__init__(env)
        self._low, self._high = _finite_box_bounds(env.action_space, "action space")
        self._dtype = env.action_space.dtype
        shape = env.action_space.shape
        self.action_space = spaces.Box(-1.0, 1.0, shape=shape, dtype=self._dtype)  # type: ignore[arg-type]

    def action(self, action: np.ndarray) -> np.ndarray:
        """Map a normalised action to the env's box, in the env's dtype."""
        return _box_action(action, self._low, self._high, self._dtype)

    def reverse_action(self, action: np.ndarray) -> np.ndarray:
        """Map an env action back to ``[-1, 1]``."""
        return normalize_action(action, self._low, self._high).astype(self._dtype)

    def step(self, action: np.ndarray) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        info["normalized_action_clipped"] = bool(_clipped_flag(action))
        return obs, reward, terminated, truncated, info


class EpisodeSuccess(gym.Wrapper[Any, Any, Any, Any]):
    """Set ``info["is_success"]`` when an episode ends: did ``info[key]`` ever reach ``<= threshold``?

    Also keeps ``info["min_" + key]`` (the running minimum) on every step, so a
    monitor can log how close the episode came. SB3's ``EvalCallback`` turns
    ``is_success`` into ``eval/success_rate``.

    Args:
        env: Any env whose reset and step infos carry ``key``.
        threshold: Success when ``info[key] <= threshold`` at some step (the
            reset state counts too).
        key: The info entry to watch (``"distance_to_goal"`` for SafeNav).
    """

    def __init__(self, env: gym.Env[Any, Any], threshold: float, key: str = "distance_to_goal"):
        super().__init__(env)
        self.threshold = _success_threshold(threshold)
        self.key = key
        self._min = np.inf

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._min = self._value(info)
        info[f"min_{self.key}"] = self._min
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        low, success = running_success(self._min, self._value(info), self.threshold)
        self._min = float(low)
        info[f"min_{self.key}"] = self._min
        if terminated or truncated:
            info["is_success"] = bool(success)
        return obs, reward, terminated, truncated, info

    def _value(self, info: dict[str, Any]) -> float:
        if self.key not in info:
            raise KeyError(f"info has no {self.key!r}; EpisodeSuccess needs it at reset and every step")
        return float(info[self.key])


class GoalProgressReward(gym.Wrapper[Any, Any, Any, Any]):
    """Add potential-based progress shaping ``weight * (d - gamma * d')`` to the reward.

    With the potential ``Phi(s) = -weight * d(s)`` (``d`` = ``info[key]``, the
    distance to the goal), the shaping term ``gamma Phi(s') - Phi(s)`` leaves the
    optimal policy of the ``gamma``-discounted task unchanged (Ng, Harada and
    Russell, 1999) but rewards every step of progress at once, which the sparse
    safety penalty otherwise drowns (a learner that has hit the obstacle a few
    times settles for circling safely). Pass the learner's own ``gamma``. The
    term is applied on terminal steps too (``Phi`` of the terminal state is not
    zeroed): zeroing it would pay ``weight * d`` for crashing, cancelling the
    collision penalty. The unshaped reward stays in ``info["reward_unshaped"]``.

    Optionally a one-off ``bonus`` is paid on the first step of an episode that
    ends within ``threshold`` of the goal. It is *not* potential-based: it makes
    the learner care about actually entering the goal region (the evaluation's
    goal-reached metric), which the integrated-distance cost barely
    distinguishes from passing 0.05 m further away.

    Args:
        env: Any env whose reset and step infos carry ``key``.
        weight: Scale of the potential, ``>= 0`` (0 disables the shaping).
        gamma: Discount of the shaping term, in ``(0, 1]`` (the learner's for exact invariance).
        key: The info entry holding the distance to the goal.
        bonus: One-off reward for entering the goal region, ``>= 0``.
        threshold: Radius of the goal region for the bonus (required when ``bonus > 0``).
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        weight: float,
        gamma: float,
        key: str = "distance_to_goal",
        bonus: float = 0.0,
        threshold: float | None = None,
    ):
        super().__init__(env)
        self.weight, self.gamma, self.bonus, self.threshold = _progress_settings(weight, gamma, bonus, threshold)
        self.key = key
        self._d = 0.0
        self._reached = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._d = self._distance(info)
        self._reached = self._d <= self.threshold  # a start inside the region earns no bonus
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        d_next = self._distance(info)
        info["reward_unshaped"] = float(reward)
        shaped, reached = goal_progress(
            float(reward), self._d, d_next, self._reached, self.weight, self.gamma, self.bonus, self.threshold
        )
        self._d, self._reached = d_next, bool(reached)
        return obs, float(shaped), terminated, truncated, info

    def _distance(self, info: dict[str, Any]) -> float:
        if self.key not in info:
            raise KeyError(f"info has no {self.key!r}; GoalProgressReward needs it at reset and every step")
        return float(info[self.key])
