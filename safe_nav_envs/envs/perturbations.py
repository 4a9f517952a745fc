"""The envs' perturbation options: disturbance, model mismatch, action and observation noise.

One home for what every SafeNav env (and, through it, the vector env) offers as
constructor options, all off by default:

- ``disturbance`` (``"none"`` | ``"uniform"`` | ``"gust"``) with ``disturbance_bound`` and
  ``gust_steps``: an additive disturbance on the state derivative,
  ``x_dot = f(x) + g(x) u + D d`` with ``D = task.disturbance_matrix()``, applied in the
  Euler step as ``x' = step(x, u) + dt D d``, ``||d||_2 <= disturbance_bound`` in the units
  of the disturbed state rates (``task.disturbance_dims``). ``"uniform"`` draws ``d``
  uniformly in that ball at every step; ``"gust"`` draws a direction uniform on the sphere
  and holds ``d`` of magnitude exactly ``disturbance_bound`` in it for ``gust_steps`` steps,
  then draws a new direction (the first gust at the first step of an episode). The gust is
  at the bound because the bound is what a robust filter is told: a persistent push at it
  is the largest disturbance such a filter's guarantee covers and, held, it builds up a
  velocity or position error that a zero-mean per-step draw averages out
  (DECISIONS.md#env-perturbations).
- ``model_mismatch``: relative factors on the task's physical parameters (those its
  ``MISMATCH_PARAMETERS`` lists). The env steps a plant ``task.mismatched(factors)``, the
  true model, while ``env.unwrapped.task`` stays the nominal model that planners and the
  filter are given. Fixed for the env's lifetime (not redrawn per episode).
- ``action_noise``: the applied input is ``clip(clip(u) + n)`` in the input box, with ``n``
  Gaussian per input, standard deviation ``action_noise`` times that input's half-range
  ``(u_high - u_low) / 2``, drawn per step.
- ``observation_noise``: Gaussian noise (one standard deviation for every state coordinate,
  or one per coordinate, in state units) on the observation and on ``info["state"]``; angles
  wrapped, the noisy state clipped into the observation box. The true state is in
  ``info["true_state"]``.

Randomness: the draws never come from the env's ``np_random``, so the starts are those of
the unperturbed env (paired comparisons across scenarios see the same starts). At every
reset, :meth:`NoiseStream.restart` spawns three child generators of ``np_random``
(``Generator.spawn``: from its seed sequence, without advancing its stream), one each for
the disturbance, the action noise and the observation noise, so the sequence of one does
not depend on whether the others are on. The same seed gives the same sequences; each
later reset without a seed spawns the next children.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal, NamedTuple, get_args

import numpy as np

from safe_nav_envs.tasks.base import TaskModel

__all__ = ["DisturbanceKind", "NoiseStream", "Perturbations", "StepDraws", "stack_draws"]

DisturbanceKind = Literal["none", "uniform", "gust"]
_KINDS: tuple[str, ...] = get_args(DisturbanceKind)


class StepDraws(NamedTuple):
    """One step's perturbation draws of one env (``(dim,)``) or a batch (``(N, dim)``); ``None`` where off.

    Attributes:
        action: Additive input noise ``(..., nu)``, in input units (already scaled).
        disturbance: The disturbance ``d`` ``(..., nd)``, in the units of the disturbed rates.
        observation: Additive observation noise ``(..., nx)``, in state units.
    """

    action: np.ndarray | None
    disturbance: np.ndarray | None
    observation: np.ndarray | None


def stack_draws(draws: Sequence[StepDraws]) -> StepDraws:
    """Per-env draws stacked into one batch ``(len(draws), dim)`` per field."""

    def stacked(index: int) -> np.ndarray | None:
        rows = [d[index] for d in draws]
        return None if rows[0] is None else np.stack(rows)  # type: ignore[arg-type]  # all None or none

    return StepDraws(stacked(0), stacked(1), stacked(2))


def _nonnegative(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a float >= 0, got {value!r}")
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return float(value)


def _observation_std(value: Any, task: TaskModel) -> tuple[float, ...]:
    """``observation_noise`` as one std per state coordinate; ``()`` when every std is zero (off)."""
    if isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool):
        stds = (_nonnegative("observation_noise", value),) * task.nx
    else:
        arr = np.asarray(value, dtype=object)
        if arr.shape != (task.nx,):
            raise ValueError(
                f"observation_noise must be a float >= 0 or one per state coordinate {task.state_names} "
                f"(shape ({task.nx},)), got {value!r}"
            )
        stds = tuple(_nonnegative(f"observation_noise[{i}]", v) for i, v in enumerate(arr.tolist()))
    return stds if any(s > 0 for s in stds) else ()


@dataclass(frozen=True)
class Perturbations:
    """The validated perturbation options of one env (see the module docstring); all off by default.

    Build it with :meth:`validated`, which raises ``ValueError`` naming every bad value.

    Attributes:
        disturbance: ``"none"``, ``"uniform"`` or ``"gust"``.
        disturbance_bound: The bound on ``||d||_2`` (``0.0`` when ``"none"``).
        gust_steps: Steps a gust is held (used by ``"gust"`` only).
        model_mismatch: Parameter name -> factor (empty: none).
        action_noise: Std of the input noise as a fraction of each input's half-range.
        observation_noise: Std per state coordinate, ``()`` when off.
    """

    disturbance: DisturbanceKind = "none"
    disturbance_bound: float = 0.0
    gust_steps: int = 10
    model_mismatch: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    action_noise: float = 0.0
    observation_noise: tuple[float, ...] = ()

    @classmethod
    def validated(
        cls,
        task: TaskModel,
        disturbance: str = "none",
        disturbance_bound: float = 0.0,
        gust_steps: int = 10,
        model_mismatch: Mapping[str, float] | None = None,
        action_noise: float = 0.0,
        observation_noise: float | Sequence[float] = 0.0,
    ) -> Perturbations:
        """The options checked against ``task``.

        Raises:
            ValueError: an unknown ``disturbance``; a negative or non-finite bound or noise; a
                bound without a disturbance; ``gust_steps`` not an int >= 1; a disturbance on a
                task without ``disturbance_dims``; a mismatch the task refuses
                (:meth:`~safe_nav_envs.tasks.base.TaskModel.validate_mismatch`); an
                ``observation_noise`` of the wrong length.
        """
        if disturbance not in _KINDS:
            raise ValueError(f"disturbance must be one of {', '.join(map(repr, _KINDS))}, got {disturbance!r}")
        bound = _nonnegative("disturbance_bound", disturbance_bound)
        if disturbance == "none" and bound > 0:
            raise ValueError(
                f"disturbance_bound={disturbance_bound!r} has no effect with disturbance='none'; "
                "choose disturbance='uniform' or 'gust'"
            )
        if disturbance != "none" and not task.disturbance_dims:
            raise ValueError(f"{type(task).__name__} declares no disturbance_dims: it cannot take a disturbance")
        if isinstance(gust_steps, bool) or not isinstance(gust_steps, int | np.integer) or gust_steps < 1:
            raise ValueError(f"gust_steps must be an int >= 1, got {gust_steps!r}")
        factors = {} if model_mismatch is None else task.validate_mismatch(model_mismatch)
        return cls(
            disturbance=disturbance,  # type: ignore[arg-type]
            disturbance_bound=bound,
            gust_steps=int(gust_steps),
            model_mismatch=MappingProxyType(factors),
            action_noise=_nonnegative("action_noise", action_noise),
            observation_noise=_observation_std(observation_noise, task),
        )

    @property
    def active(self) -> bool:
        """Whether any option is on (then the info carries ``true_state``, ``applied_action``, ``disturbance``)."""
        return self.random or bool(self.model_mismatch)

    @property
    def random(self) -> bool:
        """Whether any option draws random numbers (a disturbance, action or observation noise)."""
        return self.disturbance != "none" or self.action_noise > 0 or bool(self.observation_noise)

    def plant(self, task: TaskModel) -> TaskModel:
        """The model the env steps: ``task`` itself, or its mismatched copy."""
        return task.mismatched(self.model_mismatch) if self.model_mismatch else task


class NoiseStream:
    """One env's perturbation draws: three generators spawned at every reset, and the gust in force.

    Args:
        perturbations: The env's options (``perturbations.random``; else nothing is drawn).
        task: The nominal task (input box, ``nx``, ``disturbance_dims``).
    """

    def __init__(self, perturbations: Perturbations, task: TaskModel) -> None:
        self.perturbations = perturbations
        self._action_std = perturbations.action_noise * (task.u_high.numpy() - task.u_low.numpy()) / 2
        self._observation_std = np.asarray(perturbations.observation_noise, dtype=np.float64)
        self._nd = len(task.disturbance_dims)
        self._rngs: list[np.random.Generator] | None = None
        self._gust = np.zeros(self._nd)
        self._gust_left = 0

    @property
    def started(self) -> bool:
        """Whether :meth:`restart` has been called."""
        return self._rngs is not None

    def restart(self, rng: np.random.Generator) -> np.ndarray | None:
        """Start an episode's draws from ``rng`` (the env's ``np_random``, whose stream is not advanced).

        Returns:
            The observation noise of the reset observation ``(nx,)``, or ``None`` when off.
        """
        self._rngs = rng.spawn(3)
        self._gust_left = 0
        return self._observation()

    def draw(self) -> StepDraws:
        """One step's draws, in a fixed order per generator."""
        if self._rngs is None:
            raise RuntimeError("NoiseStream.draw before restart")
        p = self.perturbations
        action = self._rngs[1].standard_normal(self._action_std.size) * self._action_std if p.action_noise else None
        return StepDraws(action, self._disturbance(), self._observation())

    def _disturbance(self) -> np.ndarray | None:
        p = self.perturbations
        if p.disturbance == "none":
            return None
        assert self._rngs is not None
        rng = self._rngs[0]
        if p.disturbance == "uniform":
            # Uniform in the ball: a uniform direction, radius bound * U^(1/nd).
            return _unit(rng, self._nd) * (p.disturbance_bound * rng.random() ** (1.0 / self._nd))
        if self._gust_left == 0:
            self._gust = _unit(rng, self._nd) * p.disturbance_bound
            self._gust_left = p.gust_steps
        self._gust_left -= 1
        return self._gust.copy()

    def _observation(self) -> np.ndarray | None:
        if not self._observation_std.size:
            return None
        assert self._rngs is not None
        return self._rngs[2].standard_normal(self._observation_std.size) * self._observation_std


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    """A direction uniform on the unit sphere of ``R^n`` (a normalised Gaussian; redrawn at ~0)."""
    while True:
        v = rng.standard_normal(n)
        norm = float(np.linalg.norm(v))
        if norm > 1e-12:
            return v / norm
