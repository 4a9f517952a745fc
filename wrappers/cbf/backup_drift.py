"""How far a disturbance moves the backup trajectory: the drift bound of the robust backup-set CBF (eager reference).

With ``x_dot = f + g u + D d``, ``||d||_2 <= d_max``, the backup trajectory the plant actually
follows is not the nominal rollout ``x_{k+1} = F(x_k)`` of the model's closed loop ``F(x) = F(x, pi_b(x))`` (the
explicit Euler ``x_k + dt (f + g pi_b)(x_k)`` for the SafeNav tasks) of
:mod:`wrappers.cbf.backup` but ``x'_{k+1} = F(x'_k) + dt D d_k``. The robust construction (Gurriet
et al. 2020, "Scalable safety-critical control of robotic systems", Proc. IEEE 108(1), section on
robustness; Chen, Jankovic, Santillo, Ames 2021, "Backup control barrier functions: formulation
and comparative study") certifies the *disturbed* trajectory by tightening every sampled value
``l(x_k)`` (and the backup set's ``h_S(x_K)``) by a bound on how much the disturbance can lower it.

Two bounds, and which one is used:

- **Lipschitz (Gronwall)**: ``||x'_k - x_k|| <= delta_k = dt d_max ||D|| sum_{i<k} (1 + L dt)^i``
  (``-> d_max ||D|| (e^{L tau} - 1) / L``, the continuous form), ``L`` a Lipschitz constant of the
  closed loop ``f + g pi_b``; tighten by ``L_l delta_k``. Sound given true ``L`` and ``L_l``, but
  vacuous where the backup is stiff: the quadrotor's attitude loop (gains 150 and 30 per second)
  makes ``L`` in the hundreds and ``e^{L T}`` astronomic for ``T = 2`` s. Not implemented as a
  filter option; :func:`lipschitz_drift` evaluates it for comparison (DECISIONS.md#robust-filter).
- **First-order (sensitivity), the one used**: linearising the disturbed rollout about the nominal
  one, ``x'_k - x_k ~= sum_{i=1..k} Phi(k, i) dt D d_{i-1}`` with the transition matrices
  ``Phi(k, i) = DF(x_{k-1}) ... DF(x_i)`` (``Phi(k, k) = I``), so the worst case of
  ``grad l(x_k) . (x'_k - x_k)`` over ``||d_i|| <= d_max`` is exactly
  ``-d_max * drift_k`` with ``drift_k = dt sum_{i=1..k} ||grad l(x_k)^T Phi(k, i) D||_2``
  (the disturbance of each rollout step chosen adversarially and independently). The compiled
  kernel (:mod:`wrappers.cbf.native`) stores ``DF`` along the rollout and runs the adjoint
  recursion ``w <- w DF`` backwards from every row. It is *exact* (hence sound) where the
  disturbance enters linearly and the constraint is convex along it: the unicycle, whose
  position-rate disturbance only shifts the position (``DF D = D``, so ``drift_k = k dt``) and
  whose ``l`` and ``h_S`` are convex distances in the position; it is a first-order
  approximation (a heuristic, exact to ``O(d_max^2)``) where the backup is nonlinear in the
  disturbed directions (the quadrotor's brake-and-hover). ``drift`` is treated as constant in the
  conditions' gradient (its own sensitivity is second order).

What remains a heuristic for both tasks: the backup *set* is not robustly invariant beyond the
horizon (under a persistent push, the unicycle's turning circle drifts with ``d`` and the hovering
quadrotor drifts at ``d / k_v``), so the certificate covers ``[0, T]``, not forever.

The verification (:meth:`~wrappers.cbf.backup.BackupConditions.accepts`) adds the plant step
itself: the next state is off by up to ``dt d_max`` along ``D`` (``init``: one more term,
``Phi(k, 0)``, the sensitivity from the next state).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from wrappers.cbf.backup_spec import BackupSpec

__all__ = ["drift_rows", "lipschitz_drift"]


def drift_rows(
    closed_step: Callable[[Tensor], Tensor],
    spec: BackupSpec,
    terminal: Callable[[Tensor], Tensor],
    x: Tensor,
    matrix: Tensor,
    every_step: bool,
    init: bool,
) -> tuple[Tensor, Tensor, Tensor]:
    """Eager autograd: the backup rows' values, their projections ``grad^T D`` and their drifts per unit ``d``.

    Args:
        closed_step: The backup's closed loop ``x -> F(x, pi_b(x))`` of the model, ``(..., nx) -> (..., nx)``.
        spec: The :class:`~wrappers.cbf.backup_spec.BackupSpec` (its safety, steps, sampling and ``dt``).
        terminal: The backup set ``h_S`` of this model.
        x: States ``(B, nx)``.
        matrix: ``D (nx, nd)``.
        every_step: The rows of every rollout step ``k = 0 .. steps`` (the certification's) instead
            of the sampled ones (the conditions'); the backup set's rows last either way.
        init: Count the disturbance of the plant step before the rollout too (the verification).

    Returns:
        ``values (B, R)`` (untightened: no ``margin``), ``proj (B, R, nd)`` (the gradient with
        respect to ``x`` times ``D``) and ``drift (B, R)`` (``dt sum_i ||grad_{x_i} value^T D||``,
        :mod:`wrappers.cbf.backup_drift`), detached.
    """
    steps, dt = int(spec.steps), float(spec.dt)
    nc = _as_rows(spec.safety, x[:1]).shape[-1]
    ks = list(range(steps + 1)) if every_step else list(spec.sample_steps)
    nt = _as_rows(terminal, x[:1]).shape[-1]
    r = len(ks) * nc + nt
    b = x.shape[0]
    # One backward for every row: copy j of the state feeds only row j through the diagonal.
    xr = x.detach().to(torch.float64).unsqueeze(1).expand(b, r, -1).clone().requires_grad_(True)
    with torch.enable_grad():
        states = [xr]
        y = xr
        for _ in range(steps):
            y = closed_step(y)
            states.append(y)
        cols: list[Tensor] = []
        j = 0
        for k in ks:
            rows = _as_rows(spec.safety, states[k])
            for c in range(nc):
                cols.append(rows[:, j, c])
                j += 1
        term = _as_rows(terminal, states[steps])
        for c in range(nt):
            cols.append(term[:, j, c])
            j += 1
        values = torch.stack(cols, -1)  # (B, R)
        grads = torch.autograd.grad(values.sum(), states, allow_unused=True)
    mat = matrix.to(torch.float64)
    zero = torch.zeros_like(xr)
    per_step = [torch.linalg.vector_norm((zero if gi is None else gi) @ mat, dim=-1) for gi in grads]  # (B, R) each
    drift = torch.stack(per_step[0 if init else 1 :], 0).sum(0) * dt  # steps >= 1: never empty
    proj = (zero if grads[0] is None else grads[0]) @ mat
    return values.detach(), proj.detach(), drift.detach()


def _as_rows(fn: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    out = fn(x)
    return out.unsqueeze(-1) if out.dim() == x.dim() - 1 else out


def lipschitz_drift(lipschitz: float, bound: float, dt: float, steps: int, matrix_norm: float = 1.0) -> np.ndarray:
    """The Gronwall bound ``delta_k = dt d_max ||D|| sum_{i<k} (1 + L dt)^i`` on ``||x'_k - x_k||``, ``k = 0 .. steps``.

    The Euler form of ``d_max ||D|| (e^{L tau} - 1) / L`` (Gurriet et al. 2020; Chen et al. 2021):
    sound for a true Lipschitz constant ``L`` (1/s) of the closed loop ``f + g pi_b``; compared with
    the first-order drift the filter uses in DECISIONS.md#robust-filter.

    Raises:
        ValueError: negative or non-finite ``lipschitz``, ``bound``, ``dt`` or ``matrix_norm``, or ``steps < 0``.
    """
    for name, v in (("lipschitz", lipschitz), ("bound", bound), ("dt", dt), ("matrix_norm", matrix_norm)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    growth = (1.0 + lipschitz * dt) ** np.arange(steps + 1)
    return dt * bound * matrix_norm * np.concatenate(([0.0], np.cumsum(growth[:-1])))
