"""The backup set of a backup-set CBF: controller, invariant set, constraints and rollout settings.

:class:`BackupSet` is what :class:`~wrappers.cbf.backup.BackupConditions` rolls out (Gurriet et al.
2020; Chen, Jankovic, Santillo, Ames 2021); the construction and its guarantees are in
:mod:`wrappers.cbf.backup`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from torch import Tensor

__all__ = ["BackupSet"]


def _finite_positive(name: str, value: object, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ValueError(f"{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def _positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class BackupSet:
    """A backup controller, its invariant backup set, the safety constraints and the rollout settings.

    Attributes:
        controller: Backup controller ``pi_b``, batch-first torch ``(..., nx) -> (..., nu)``;
            smooth (its derivative enters the sensitivity) and inside the input box
            (it is not clipped in the rollout: a clip would make the gradient vanish).
        safety: Safety constraints ``l``, ``(..., nx) -> (..., nc)`` or ``(...)`` (one
            constraint); ``l(x) >= 0`` is safe, in the constraints' own units (m for a distance).
        terminal: Backup set ``h_S``, ``(..., nx) -> (...)`` or ``(..., nt)`` (several
            conditions, all ``>= 0`` in ``S``); ``S`` must be forward invariant under ``pi_b``
            and inside ``{l >= 0}``.
        dt: Euler step of the rollout in s, ``> 0`` (use the plant's step).
        steps: Rollout length; the horizon is ``T = steps * dt`` s. ``>= 1``.
        sample_every: Every ``sample_every``-th rollout step ``k`` (``k = sample_every,
            2 sample_every, ... <= steps``) gives one implicit barrier per constraint;
            ``1 <= sample_every <= steps``.
        alpha: Linear class-K gain in 1/s of every condition ``h_dot >= -alpha h``, ``> 0``.
        margin: Tightening ``h - margin`` of every implicit barrier, in the units of ``l``
            and ``h_S``, ``>= 0``. It absorbs the Euler rollout, the finite sample grid
            and the held input between plant steps.
    """

    controller: Callable[[Tensor], Tensor]
    safety: Callable[[Tensor], Tensor]
    terminal: Callable[[Tensor], Tensor]
    dt: float
    steps: int
    sample_every: int = 1
    alpha: float = 5.0
    margin: float = 0.0

    def __post_init__(self) -> None:
        for name in ("controller", "safety", "terminal"):
            if not callable(getattr(self, name)):
                raise ValueError(f"{name} must be a callable on torch states (..., nx), got {getattr(self, name)!r}")
        object.__setattr__(self, "dt", _finite_positive("dt", self.dt))
        object.__setattr__(self, "steps", _positive_int("steps", self.steps))
        object.__setattr__(self, "sample_every", _positive_int("sample_every", self.sample_every))
        if self.sample_every > self.steps:
            raise ValueError(f"sample_every must be <= steps ({self.steps}), got {self.sample_every}")
        object.__setattr__(self, "alpha", _finite_positive("alpha", self.alpha))
        object.__setattr__(self, "margin", _finite_positive("margin", self.margin, allow_zero=True))

    @property
    def horizon(self) -> float:
        """``T = steps * dt`` in s."""
        return self.steps * self.dt

    @property
    def sample_steps(self) -> tuple[int, ...]:
        """The rollout steps ``k_j`` whose constraints become barriers."""
        return tuple(range(self.sample_every, self.steps + 1, self.sample_every))
