"""Robust CBF conditions for an additive bounded disturbance: the disturbance model and the tightening.

The plant is ``x_dot = f(x) + g(x) u + D d`` with ``D (nx, nd)`` constant and ``||d||_2 <= d_max``
(in the units of ``x_dot`` per unit of ``d``; the SafeNav tasks' ``D`` selects the coordinates a
disturbance acts on: ``TaskModel.disturbance_matrix()``). A condition ``a(x) + b(x) u >= 0`` that
came from ``h_dot >= -alpha(h)`` for some barrier-like function ``psi`` (an explicit barrier's
highest-order ``psi_{rho-1}``, or a backup-set CBF's implicit barrier ``l(phi_b(tau_j, x))``) picks
up the term ``grad psi(x)^T D d`` under the disturbance. This module is the one home of what the
filter subtracts from ``a`` for it, given the projections ``p = grad psi(x)^T D (nd,)`` that the
condition evaluators derive (:class:`~wrappers.cbf.conditions.BarrierConditions` symbolically,
:class:`~wrappers.cbf.backup.BackupConditions` as extra forward directions of the rollout
sensitivity, both with an eager-autograd reference):

- **robust CBF** (Jankovic 2018, "Robust control barrier functions for constrained stabilization
  of nonlinear systems", Automatica 96): ``a <- a - d_max ||p||_2``. The worst case of
  ``p . d`` over the ball is exactly ``-d_max ||p||``, so ``psi_dot >= -alpha(psi)`` holds for every
  admissible ``d`` (continuous time). For a relative-degree-1 barrier this is sound. For the
  highest order ``psi_{rho-1}`` of a HOCBF it is sound when ``d`` enters only at the highest order
  (``grad psi_i^T D = 0`` for ``i < rho - 1``: the quadrotor walls with acceleration
  disturbances), a heuristic otherwise (the unicycle's eq. 9 barrier with position-rate
  disturbances: ``d`` also moves ``b`` and ``psi_1``'s own definition, which the tightening of
  the last order does not cover).
- **input-to-state safety** (Kolathaya & Ames 2019, "Input-to-state safety with control barrier
  functions", IEEE L-CSS 3(1)): ``a <- a - ||p||^2 / epsilon``. By Young's inequality
  ``p . d >= -||p||^2 / epsilon - epsilon ||d||^2 / 4``, so ``psi_dot >= -alpha(psi) - epsilon
  ||d||_inf^2 / 4`` for *any* bounded ``d``: the set ``{psi >= -alpha^{-1}(epsilon ||d||^2 / 4)}``
  (inflated) is kept invariant. Kolathaya & Ames state it for a matched disturbance
  ``x_dot = f + g (u + d)``, where ``p = L_g psi`` and the term reads ``||L_g h||^2 / epsilon``;
  the disturbance here enters through ``D``, so the same argument needs ``p = L_D psi =
  grad psi^T D`` (with ``D = g`` it is theirs). Sound in the same cases as the robust CBF.

Both terms may be combined (``disturbance_bound > 0`` and ``iss_epsilon`` set). What the
backup-set CBF adds for its trajectory (the disturbed backup trajectory drifts away from the
nominal one) lives in :mod:`wrappers.cbf.backup`, on top of this.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from wrappers.cbf.checks import finite_number

__all__ = ["Disturbance", "combine_disturbances", "disturbance_matrix", "make_disturbance", "step_error_disturbance"]


def disturbance_matrix(value: object, nx: int | None) -> np.ndarray | None:
    """Validate a disturbance matrix ``D (nx, nd)``: float64, finite, ``nd >= 1``; ``None`` stays ``None``.

    Args:
        value: ``D`` (numpy, torch or nested sequences) or ``None`` (the caller's default).
        nx: The state dimension it must match, or ``None`` when it is not known yet.

    Raises:
        ValueError: not 2-D, no column, the wrong number of rows, or a non-finite entry.
    """
    if value is None:
        return None
    detach = getattr(value, "detach", None)
    if detach is not None:  # a torch tensor, duck-typed
        value = detach().cpu().numpy()
    arr = np.array(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 1 or (nx is not None and arr.shape[0] != nx):
        want = f"({'nx' if nx is None else nx}, nd)"
        raise ValueError(f"disturbance_matrix must have shape {want} with nd >= 1, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"disturbance_matrix must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True, eq=False)
class Disturbance:
    """An additive disturbance ``D d``, ``||d||_2 <= bound``, and how the conditions are tightened against it.

    Attributes:
        bound: ``d_max >= 0`` in the units of ``d`` (the robust CBF term, Jankovic 2018).
        matrix: ``D (nx, nd)`` float64, finite (a copy, read-only).
        iss_epsilon: ``epsilon > 0`` of the input-to-state-safe term ``||grad psi^T D||^2 / epsilon``
            (Kolathaya & Ames 2019), or ``None`` for none.

    Raises:
        ValueError: a negative or non-finite bound, a bad matrix, a non-positive or non-finite epsilon,
            or neither term active (use ``None`` for the nominal filter, so its path stays untouched).
    """

    bound: float
    matrix: np.ndarray
    iss_epsilon: float | None = None

    def __post_init__(self) -> None:
        bound = finite_number("disturbance_bound", self.bound)
        if bound < 0:
            raise ValueError(f"disturbance_bound must be finite and >= 0, got {self.bound!r}")
        eps = self.iss_epsilon
        if eps is not None:
            eps = finite_number("iss_epsilon", eps)
            if eps <= 0:
                raise ValueError(f"iss_epsilon must be finite and > 0 (or None), got {self.iss_epsilon!r}")
        if bound == 0 and eps is None:
            raise ValueError("a Disturbance needs disturbance_bound > 0 or an iss_epsilon; the nominal filter is None")
        mat = disturbance_matrix(self.matrix, None)
        assert mat is not None
        mat.setflags(write=False)
        object.__setattr__(self, "bound", bound)
        object.__setattr__(self, "iss_epsilon", eps)
        object.__setattr__(self, "matrix", mat)

    @property
    def nx(self) -> int:
        """Rows of ``D``: the state dimension."""
        return int(self.matrix.shape[0])

    @property
    def nd(self) -> int:
        """Columns of ``D``: the disturbance dimension."""
        return int(self.matrix.shape[1])

    def same_as(self, other: Disturbance | None) -> bool:
        """Whether ``other`` is the same model (bound, epsilon and ``D`` exactly)."""
        return (
            other is not None
            and self.bound == other.bound
            and self.iss_epsilon == other.iss_epsilon
            and self.matrix.shape == other.matrix.shape
            and bool(np.array_equal(self.matrix, other.matrix))
        )

    def tightening(self, proj: np.ndarray) -> np.ndarray:
        """What is subtracted from ``a``: ``d_max ||p|| + ||p||^2 / epsilon`` of ``p (..., m, nd)`` -> ``(..., m)``.

        Non-finite projections give a non-finite tightening (the filter then treats the state as
        it treats any non-finite condition: infeasible, the backup action or
        ``SafetyFilterConfig.nonfinite``, never NaN out, never the nominal input).
        """
        sq = np.einsum("...k,...k->...", proj, proj)
        out = self.bound * np.sqrt(sq) if self.bound > 0 else np.zeros_like(sq)
        if self.iss_epsilon is not None:
            out = out + sq / self.iss_epsilon
        return out

    def tighten(self, a: np.ndarray, proj: np.ndarray) -> np.ndarray:
        """``a - tightening(proj)``: the robust conditions' ``a (..., m)`` (a new array)."""
        return a - self.tightening(proj)


def make_disturbance(bound: float, iss_epsilon: float | None, matrix: object, nx: int | None) -> Disturbance | None:
    """The filter's disturbance model from its config and ``D``; ``None`` for the nominal filter.

    Args:
        bound: ``SafetyFilterConfig.disturbance_bound``.
        iss_epsilon: ``SafetyFilterConfig.iss_epsilon``.
        matrix: ``D (nx, nd)``, or ``None`` for the identity (every state rate disturbed).
        nx: The state dimension (needed for the identity and the shape check), or ``None``
            when not known yet (then ``matrix`` must be given, or the model waits: ``None`` is
            returned only for a nominal config).

    Raises:
        ValueError: as :class:`Disturbance`, or the identity is wanted but ``nx`` is unknown.
    """
    mat = disturbance_matrix(matrix, nx)
    if bound == 0 and iss_epsilon is None:
        return None
    if mat is None:
        if nx is None:
            raise ValueError("the identity disturbance matrix needs the state dimension (state_dim)")
        mat = np.eye(nx)
    return Disturbance(bound, mat, iss_epsilon)


def step_error_disturbance(step_error: Sequence[float], dt: float) -> Disturbance | None:
    """The disturbance of every step that a per-coordinate one-step error bound ``e (nx,)`` is (``None`` if all 0).

    A plant whose step differs from the model's by ``|e_k| <= e`` per coordinate is the model with
    the additive disturbance ``dt D d``, ``D = diag(e) / dt`` (the columns of ``e > 0``) and
    ``||d||_2 <= sqrt(n)`` for ``n`` such columns: the ball covers the box ``|d_i| <= 1``.
    """
    err = np.asarray(step_error, dtype=np.float64).reshape(-1)
    cols = np.flatnonzero(err > 0)
    if cols.size == 0:
        return None
    matrix = np.zeros((err.size, cols.size))
    matrix[cols, np.arange(cols.size)] = err[cols] / dt
    return Disturbance(math.sqrt(cols.size), matrix)


def combine_disturbances(*parts: Disturbance | None) -> Disturbance | None:
    """One disturbance model covering independent parts ``D_i d_i``, ``||d_i|| <= b_i`` (``None`` entries skipped).

    One part is returned as it is. Several: ``D = [b_1 D_1, ..., b_n D_n]`` with bound ``sqrt(n)``; the
    worst case of ``p . sum_i D_i d_i`` is ``sum_i b_i ||p^T D_i|| <= sqrt(n) ||p^T D||`` (Cauchy-Schwarz),
    so the tightening is sound and at most ``sqrt(n)`` times too large. The input-to-state-safe
    term, at most one part's ``iss_epsilon``, then acts on the stacked channel.

    Raises:
        ValueError: parts of different state dimensions, or more than one with an ``iss_epsilon``.
    """
    given = [p for p in parts if p is not None]
    if len(given) <= 1:
        return given[0] if given else None
    if len({p.nx for p in given}) != 1:
        raise ValueError(f"disturbances of different state dimensions: {[p.nx for p in given]}")
    eps = [p.iss_epsilon for p in given if p.iss_epsilon is not None]
    if len(eps) > 1:
        raise ValueError("at most one combined disturbance may carry an iss_epsilon")
    scaled = [p.matrix * p.bound for p in given if p.bound > 0]
    if not scaled:
        return given[0]
    return Disturbance(math.sqrt(len(scaled)), np.hstack(scaled), eps[0] if eps else None)
