"""A batched L-BFGS for many independent small problems at once.

Every row of the batch is its own problem with its own curvature memory,
initial inverse-Hessian scale and step size; rows never mix (every reduction
is along the variable axis), so a batched solve equals the per-row solves, and
a row that has converged is frozen while the others go on.

One iteration costs exactly one call of the value-and-gradient function: the
line search evaluates ``S`` trial step sizes of the L-BFGS direction *in one
batched call* (shape ``(B, S, n)``), then takes, per row, the trial with the
lowest value among those that satisfy the Armijo condition (``first=False``), or
the first of them in the order of the steps (``first=True``: backtracking, whose
sequential form, the native kernel's, stops at that trial). For dispatch-bound
small problems a call on ``S`` rows costs about as much as a call on one, so
this replaces the sequential backtracking / strong-Wolfe search of
``torch.optim.LBFGS`` (several calls per iteration) by one call, and it is a
deterministic function of fixed-shape tensors, which lets ``torch.compile``
turn a whole iteration into one kernel graph. Curvature pairs are stored only
when ``s'y > 0`` (``torch.optim.LBFGS`` uses the same skip), so the
inverse-Hessian approximation stays positive definite.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["LBFGSState", "ValueAndGrad", "lbfgs_init", "lbfgs_iteration"]

#: ``fg(z (..., n), ctx (..., c)) -> (value (...), grad (..., n))``; rows independent.
ValueAndGrad = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]


class LBFGSState(NamedTuple):
    """The state of ``B`` independent L-BFGS problems with ``n`` variables and memory ``m``.

    Attributes:
        z: Iterates ``(B, n)``.
        f: Values at ``z``, ``(B,)``.
        g: Gradients at ``z``, ``(B, n)``.
        S: Step memory ``(B, m, n)``, newest last; unused slots are zero.
        Y: Gradient-change memory ``(B, m, n)``.
        rho: ``1 / (s'y)`` per slot ``(B, m)``; zero marks an unused slot.
        gamma: Initial inverse-Hessian scale ``s'y / y'y`` of the newest pair ``(B,)``.
        done: Converged, stalled or failed rows ``(B,)`` bool; they are not updated any more.
        iterations: Iterations that changed each row ``(B,)`` int64.
        failed: Rows whose start had a non-finite value or gradient ``(B,)`` bool.
    """

    z: Tensor
    f: Tensor
    g: Tensor
    S: Tensor
    Y: Tensor
    rho: Tensor
    gamma: Tensor
    done: Tensor
    iterations: Tensor
    failed: Tensor


def lbfgs_init(z: Tensor, f: Tensor, g: Tensor, history: int, tol_grad: float) -> LBFGSState:
    """Start state from ``z (B, n)`` and its value ``(B,)`` and gradient ``(B, n)``.

    Rows whose value is not finite, or whose gradient is already below
    ``tol_grad`` (max norm), start as done.
    """
    B, n = z.shape
    zeros = z.new_zeros(B, history, n)
    failed = ~torch.isfinite(f) | ~torch.isfinite(g).all(-1)
    done = failed | (g.abs().amax(-1) <= tol_grad)
    iterations = torch.zeros_like(done, dtype=torch.int64)
    return LBFGSState(z, f, g, zeros, zeros.clone(), z.new_zeros(B, history), z.new_ones(B), done, iterations, failed)


def _direction(state: LBFGSState) -> tuple[Tensor, Tensor]:
    """Two-loop recursion ``d = -H g`` per row, falling back to scaled steepest descent.

    Returns:
        ``(d (B, n), g'd (B,))``.
    """
    g, S, Y, rho = state.g, state.S, state.Y, state.rho
    m = S.shape[1]
    q = g
    alphas = []
    for i in range(m - 1, -1, -1):
        a = rho[:, i] * (S[:, i] * q).sum(-1)
        q = q - a.unsqueeze(-1) * Y[:, i]
        alphas.append(a)
    has_memory = rho[:, -1] > 0
    gnorm = torch.linalg.vector_norm(g, dim=-1)
    # Without memory: a step of unit length at step size 1 (as torch.optim.LBFGS's first step).
    gamma_sd = 1.0 / gnorm.clamp_min(1.0)
    r = torch.where(has_memory, state.gamma, gamma_sd).unsqueeze(-1) * q
    for i in range(m):
        b = rho[:, i] * (Y[:, i] * r).sum(-1)
        r = r + S[:, i] * (alphas[m - 1 - i] - b).unsqueeze(-1)
    d = -r
    gd = (g * d).sum(-1)
    # Not a descent direction (rounding, a non-smooth kink): steepest descent.
    bad = ~(gd < 0)
    d = torch.where(bad.unsqueeze(-1), -gamma_sd.unsqueeze(-1) * g, d)
    gd = torch.where(bad, -gamma_sd * gnorm * gnorm, gd)
    return d, gd


def lbfgs_iteration(
    fg: ValueAndGrad,
    state: LBFGSState,
    ctx: Tensor,
    steps: Tensor,
    c1: float,
    tol_grad: float,
    tol_change: float,
    first: bool = False,
) -> LBFGSState:
    """One batched L-BFGS iteration with a one-call parallel Armijo line search.

    Args:
        fg: Value and gradient of every row, see :data:`ValueAndGrad`.
        state: The current state of ``B`` problems.
        ctx: Per-row problem data ``(B, c)`` passed to ``fg`` (broadcast over trials).
        steps: Trial step sizes ``(S,)`` along the L-BFGS direction.
        c1: Armijo constant (sufficient decrease).
        tol_grad: A row is done when its gradient max norm drops to this.
        tol_change: A row is done when its value changes by at most
            ``tol_change * (1 + |f|)`` in one iteration.
        first: Take the first accepted trial in the order of ``steps`` (backtracking)
            instead of the lowest accepted one.

    Returns:
        The next state; done rows are returned unchanged.
    """
    z, f, g = state.z, state.f, state.g
    d, gd = _direction(state)
    trials = z.unsqueeze(1) + steps.view(1, -1, 1) * d.unsqueeze(1)  # (B, S, n)
    ft, gt = fg(trials, ctx.unsqueeze(1))
    finite = torch.isfinite(ft) & torch.isfinite(gt).all(-1)
    armijo = finite & (ft <= f.unsqueeze(-1) + c1 * steps * gd.unsqueeze(-1))
    score = torch.where(armijo, ft, torch.full_like(ft, float("inf")))
    best = armijo.to(torch.int8).argmax(-1) if first else score.argmin(-1)  # (B,); argmax: the first True
    accepted = armijo.any(-1) & ~state.done
    idx = best.view(-1, 1, 1).expand(-1, 1, z.shape[-1])
    z_new = trials.gather(1, idx).squeeze(1)
    g_new = gt.gather(1, idx).squeeze(1)
    f_new = ft.gather(1, best.view(-1, 1)).squeeze(1)

    s = z_new - z
    y = g_new - g
    sy = (s * y).sum(-1)
    yy = (y * y).sum(-1)
    store = accepted & (sy > 1e-10)
    keep = store.view(-1, 1, 1)
    S = torch.where(keep, torch.cat((state.S[:, 1:], s.unsqueeze(1)), 1), state.S)
    Y = torch.where(keep, torch.cat((state.Y[:, 1:], y.unsqueeze(1)), 1), state.Y)
    rho_new = torch.cat((state.rho[:, 1:], (1.0 / sy.clamp_min(1e-30)).unsqueeze(1)), 1)
    rho = torch.where(store.unsqueeze(-1), rho_new, state.rho)
    gamma = torch.where(store, sy / yy.clamp_min(1e-30), state.gamma)

    acc = accepted.unsqueeze(-1)
    z_out = torch.where(acc, z_new, z)
    g_out = torch.where(acc, g_new, g)
    f_out = torch.where(accepted, f_new, f)
    small_change = (f - f_new).abs() <= tol_change * (1.0 + f.abs())
    small_grad = g_new.abs().amax(-1) <= tol_grad
    done = state.done | ~accepted | small_change | small_grad
    iterations = state.iterations + accepted.long()
    return LBFGSState(z_out, f_out, g_out, S, Y, rho, gamma, done, iterations, state.failed)
