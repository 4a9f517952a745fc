"""The argument checks every ``wrappers.cbf`` module shares: finite numbers, counts, and functions on a state batch."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

__all__ = ["check_on_batches", "finite_number", "finite_positive", "positive_int", "state_batch"]


def finite_number(name: str, value: object) -> float:
    """``value`` as a finite float (a bool is not a number here).

    Raises:
        ValueError: naming ``name``: not a real number, or not finite.
    """
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def finite_positive(name: str, value: object, allow_zero: bool = False) -> float:
    """``value`` as a finite float ``> 0`` (``>= 0`` with ``allow_zero``).

    Raises:
        ValueError: naming ``name`` and the bound.
    """
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
        raise ValueError(f"{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def positive_int(name: str, value: object) -> int:
    """``value`` as an int ``>= 1`` (a bool is not a count).

    Raises:
        ValueError: naming ``name``.
    """
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return int(value)


def state_batch(x: object, nx: int) -> np.ndarray:
    """``x`` as a C-contiguous float64 state batch ``(B, nx)``.

    Raises:
        ValueError: ``x`` is not of shape ``(B, nx)``, naming the shape it has.
    """
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != nx:
        raise ValueError(f"x must have shape (B, {nx}), got {arr.shape}")
    return arr


def check_on_batches(
    name: str, fn: Callable[..., Tensor], nx: int, sizes: tuple[int, ...], want: Callable[[int], tuple[int, ...]]
) -> None:
    """Call ``fn`` on zero arguments of batches 1 and 2 and check its output's shape and finiteness.

    Args:
        name: The function's name in the messages (``"f"``, ``"step"``, ...).
        fn: Called with one zero float64 tensor ``(batch, size)`` per entry of ``sizes``.
        nx: The state dimension (for the message).
        sizes: The trailing size of each argument (``(nx,)`` for ``f``, ``(nx, nu)`` for a step).
        want: ``batch -> the output shape``.

    Raises:
        ValueError: naming ``name``: it fails, returns the wrong shape or a non-finite value.
    """
    for batch in (1, 2):
        args = [torch.zeros(batch, size, dtype=torch.float64) for size in sizes]
        try:
            with torch.no_grad():
                out = fn(*args)
        except Exception as exc:  # any failure on a well-formed batch means a bad function
            raise ValueError(f"{name} failed on a state batch of shape ({batch}, {nx}): {exc}") from exc
        shape = tuple(out.shape) if isinstance(out, Tensor) else None
        if shape != want(batch):
            raise ValueError(f"{name} must map a batch ({batch}, {nx}) to {want(batch)}, got {shape}")
        if not bool(torch.isfinite(out).all()):
            raise ValueError(f"{name} returned a non-finite value at the zero state")
