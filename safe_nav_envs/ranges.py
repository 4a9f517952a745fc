"""The documented ranges of the envs' physical options, and the checks every option goes through.

One home for what the env constructors accept beyond "a finite number": a value outside
these ranges is not a harder scenario but an unphysical plant (a car many orders of
magnitude faster than its model leaves the scene in one step, and its episode reads as
safe), so it is refused with a ``ValueError`` that names the option, the range and the value.

- :data:`MISMATCH_FACTOR_RANGE`: each ``model_mismatch`` factor (the true parameter over
  the model's), ``[0.1, 10]``: an order of magnitude either way.
- :data:`DISTURBANCE_BOUND_RANGE`: ``disturbance_bound``, ``[0, 10]`` in the units of the
  disturbed state rates (``task.disturbance_dims``: the unicycle's position rates in m/s,
  ten times its speed; the quadrotor's and the robots' accelerations in m/s^2, about the
  gravity the quadrotor's full thrust can oppose).
  Within it, the env also refuses a bound (or a mismatch) under which its start
  distribution keeps no start (the starts are cut to those certified for the perturbed
  plant: past what the vehicle survives there is none, and the first reset would draw forever).
- :data:`ACTION_NOISE_RANGE`: ``action_noise``, ``[0, 1]``: the std as a fraction of each
  input's half-range, so at most the half-range itself (beyond it the clipped input is
  mostly at the box's ends: noise no longer, bang-bang).
- ``observation_noise``: each coordinate's std at most the observation box's half-width
  of that coordinate (a sensor's noise cannot exceed what it can report; the noisy state is
  clipped into that box), checked by :func:`check_in_range` with that bound.

Booleans are booleans (:func:`check_flag`): ``terminate_on_collision="no"`` is refused,
not read as ``True``.
"""

from __future__ import annotations

import math
from typing import Any, Final

import numpy as np

__all__ = [
    "ACTION_NOISE_RANGE",
    "DISTURBANCE_BOUND_RANGE",
    "MISMATCH_FACTOR_RANGE",
    "check_flag",
    "check_in_range",
    "check_nonnegative",
]

#: ``(low, high)`` of each ``model_mismatch`` factor (true parameter / model parameter).
MISMATCH_FACTOR_RANGE: Final[tuple[float, float]] = (0.1, 10.0)
#: ``(low, high)`` of ``disturbance_bound``, in the units of the disturbed state rates.
DISTURBANCE_BOUND_RANGE: Final[tuple[float, float]] = (0.0, 10.0)
#: ``(low, high)`` of ``action_noise``, a fraction of each input's half-range.
ACTION_NOISE_RANGE: Final[tuple[float, float]] = (0.0, 1.0)

_REALS: Final = (int, float, np.integer, np.floating)


def check_nonnegative(name: str, value: Any) -> float:
    """``value`` as a float if it is a finite real number ``>= 0``.

    Raises:
        ValueError: naming ``name``: a bool, a string, ``None`` or any other non-real value;
            NaN, infinity or a negative number.
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, _REALS):
        raise ValueError(f"{name} must be a float >= 0, got {value!r}")
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return float(value)


def check_in_range(name: str, value: float, bounds: tuple[float, float], what: str = "") -> float:
    """``value`` if ``low <= value <= high`` for ``bounds = (low, high)``: the documented range of ``name``.

    The caller has checked that ``value`` is a finite real number (its own message for that
    stays); this adds the physical bound.

    Args:
        name: The option as the user wrote it, e.g. ``"model_mismatch['speed']"``.
        value: The value.
        bounds: ``(low, high)``, inclusive.
        what: Why the range is what it is, appended in brackets (e.g. the box coordinate it comes from).

    Raises:
        ValueError: naming ``name``, the range and ``value`` when it lies outside.
    """
    low, high = bounds
    if not low <= value <= high:
        why = f" ({what})" if what else ""
        raise ValueError(f"{name} must lie in [{low:g}, {high:g}]{why}, got {value!r}")
    return float(value)


def check_flag(name: str, value: Any) -> bool:
    """``value`` if it is a boolean (``bool`` or ``numpy.bool_``).

    Raises:
        ValueError: naming ``name`` for anything else (``"no"``, ``0``, ``None``): a string
            ``"no"`` would otherwise read as ``True``.
    """
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)
