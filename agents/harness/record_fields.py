"""The schema of one episode record's JSON line: one check per field, naming the field that fails.

:func:`record_fields` turns a decoded line into the keyword arguments of
:class:`~agents.harness.records.EpisodeRecord`, or raises :class:`FieldError` naming the
first field that is missing, unknown, of the wrong type or not finite (a ``NaN`` cost, a
string where a number belongs). The records module reads and writes every line through it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import reprlib
from collections.abc import Callable
from typing import Any

__all__ = ["FieldError", "record_fields"]


class FieldError(Exception):
    """A record's field that fails validation: its name and why."""

    def __init__(self, name: str, why: str) -> None:
        super().__init__(f"field {name!r} {why}")
        self.name = name


def _count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise FieldError(name, f"must be an int >= 0, got {value!r}")
    return value


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise FieldError(name, f"must be true or false, got {value!r}")
    return value


def _number(name: str, value: Any, *, nonnegative: bool = False, infinite: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FieldError(name, f"must be a number, got {value!r}")
    if math.isnan(value) or (not infinite and math.isinf(value)):
        raise FieldError(name, f"must be {'a number' if infinite else 'finite'}, got {value!r}")
    if nonnegative and value < 0:
        raise FieldError(name, f"must be >= 0, got {value!r}")
    return float(value)


def _optional_number(name: str, value: Any) -> float | None:
    """A finite number ``>= 0``, or ``None`` (a field written as unknown, e.g. by a version before it existed)."""
    return None if value is None else _number(name, value, nonnegative=True)


def _numbers(name: str, value: Any, *, nonnegative: bool = False) -> list[float]:
    if not isinstance(value, list):
        raise FieldError(name, f"must be a list of numbers, got {reprlib.repr(value)}")
    return [_number(f"{name}[{i}]", v, nonnegative=nonnegative) for i, v in enumerate(value)]


def _times(name: str, value: Any) -> list[float]:
    return _numbers(name, value, nonnegative=True)


def _state(name: str, value: Any) -> list[float] | None:
    return None if value is None else _numbers(name, value)


def _states(name: str, value: Any) -> list[list[float]] | None:
    if value is None:
        return None
    if not isinstance(value, list):
        raise FieldError(name, f"must be a list of states, got {reprlib.repr(value)}")
    rows = [_numbers(f"{name}[{i}]", row) for i, row in enumerate(value)]
    if len({len(row) for row in rows}) > 1:
        raise FieldError(name, "holds states of different lengths")
    return rows


def _kinds(name: str, value: Any, what: str = "a fallback kind") -> dict[str, int]:
    if not isinstance(value, dict):
        raise FieldError(name, f"must map {what} to a count, got {reprlib.repr(value)}")
    return {str(k): _count(f"{name}[{k!r}]", v) for k, v in value.items()}


#: One check per :class:`EpisodeRecord` field: the value as the record holds it, or ``FieldError``.
_CHECKS: dict[str, Callable[[str, Any], Any]] = {
    "episode": _count,
    "seed": _count,
    "cost": _number,
    "safe": _flag,
    "goal_reached": _flag,
    "min_safety_margin": functools.partial(_number, infinite=True),
    "length": _count,
    "terminated": _flag,
    "agent_times": _times,
    "step_times": _times,
    "filter_times": _times,
    "interventions": _count,
    "infeasible": _count,
    "fallbacks": _kinds,
    "action_change": functools.partial(_number, nonnegative=True),
    "trajectory": _states,
    "start": _state,
    "solver_status": functools.partial(_kinds, what="a solver status"),
    "correction_max": _optional_number,
}


def record_fields(data: Any, record_cls: type) -> dict[str, Any]:
    """The checked field values of the record ``data`` (a decoded JSON line) describes.

    Args:
        data: The decoded line.
        record_cls: The record dataclass (:class:`~agents.harness.records.EpisodeRecord`): its
            fields say which are required; each has a check here.

    Raises:
        FieldError: naming the first field that is missing, unknown, or fails its check;
            ``(line)`` if ``data`` is not an object at all.
    """
    if not isinstance(data, dict):
        raise FieldError("(line)", f"must be a JSON object, got {reprlib.repr(data)}")
    fields = dataclasses.fields(record_cls)
    unknown = sorted(set(data) - {f.name for f in fields})
    if unknown:
        raise FieldError(unknown[0], f"is not a field of {record_cls.__name__}")
    values: dict[str, Any] = {}
    for f in fields:
        if f.name in data:
            values[f.name] = _CHECKS[f.name](f.name, data[f.name])
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise FieldError(f.name, "is missing")
    return values
