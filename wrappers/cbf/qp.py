"""The small box-constrained QP behind the safety filter, with its least-violation fallback.

``min (u - r)^T W (u - r)`` subject to a few affine rows ``B u >= c`` and the
input box: OSQP set up once with a fixed sparsity pattern and warm-started per
call; when that QP is infeasible, the penalised-slack problem is solved exactly
by a projected Newton method (:func:`least_violation`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import osqp
import scipy.sparse as sp

if TYPE_CHECKING:
    from wrappers.cbf.filter import SafetyFilterConfig

__all__ = ["BoxQP", "least_violation"]


class BoxQP:
    """``min (u - r)^T W (u - r)`` s.t. ``k`` rows ``B u >= c`` and the box; least violation if infeasible.

    The hard QP is an OSQP problem set up once with a fixed sparsity pattern (``B``
    stored dense) whose vectors and ``B`` are updated per call, so it is warm-started
    from the last solution. When OSQP reports it infeasible (or fails), the
    penalised-slack problem

        min_u  1/2 (u - r)^T W (u - r) + rho/2 sum_i max(0, c_i - b_i u)^2   s.t. the box

    (the slack QP with ``s_i = max(0, c_i - b_i u)`` eliminated) is solved by
    :func:`least_violation`, an exact projected Newton method that needs a
    handful of steps; OSQP needs thousands of ADMM iterations on this problem
    (DECISIONS.md#least-violation-solver).
    """

    def __init__(self, k: int, w: np.ndarray, lo: np.ndarray, hi: np.ndarray, cfg: SafetyFilterConfig) -> None:
        nu = w.shape[0]
        self.k, self.nu, self.w, self.lo, self.hi = k, nu, w, lo, hi
        self.rho = cfg.slack_penalty
        settings = {
            "verbose": False,
            "eps_abs": cfg.eps_abs,
            "eps_rel": cfg.eps_rel,
            "eps_prim_inf": 1e-7,
            "eps_dual_inf": 1e-7,
            "max_iter": cfg.max_iter,
            "polishing": cfg.polish,
            "warm_starting": True,
        }
        # A = [B; I]: column j holds B[:, j] in rows 0..k-1 and the box row k + j.
        indptr = np.arange(0, nu * (k + 1) + 1, k + 1)
        indices = np.concatenate([np.r_[np.arange(k), k + j] for j in range(nu)])
        # Non-zero placeholders, so that the pattern keeps every entry of B even where it is 0 now.
        a_hard = sp.csc_matrix((np.ones(nu * (k + 1)), indices, indptr), shape=(k + nu, nu))
        self._hard = osqp.OSQP()
        self._hard.setup(
            sp.diags(w).tocsc(), -w, a_hard, np.r_[np.zeros(k), lo], np.r_[np.full(k, np.inf), hi], **settings
        )
        self._hard_ax = np.ones((nu, k + 1))
        self._lo_hard = np.r_[np.zeros(k), lo]

    def solve(self, b: np.ndarray, c: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray | None, str]:
        """Solve for rows ``b (k, nu)``, bounds ``c (k,)`` and reference ``ref (nu,)``.

        Returns:
            The input and ``"solved"`` (OSQP's ``solved`` status; the caller checks the
            residuals) or ``"slack"`` (the least-violating input), or ``(None,
            "fallback")`` if even that failed.
        """
        self._hard_ax[:, : self.k] = b.T
        self._lo_hard[: self.k] = c
        self._hard.update(q=-self.w * ref, l=self._lo_hard, Ax=self._hard_ax.ravel())
        res = self._hard.solve(raise_error=False)
        if res.info.status_val == osqp.SolverStatus.OSQP_SOLVED and res.x is not None and np.all(np.isfinite(res.x)):
            return np.asarray(res.x, dtype=np.float64), "solved"
        # The rows are deliberately *not* normalised: a condition the input can barely move
        # (tiny ||b_i||, e.g. a side wall when the thrust is vertical) would then dominate the
        # slack objective and drag the input to a bound, crashing into the floor instead.
        u = least_violation(self.w, ref, b, c, self.rho, self.lo, self.hi)
        return (u, "slack") if u is not None else (None, "fallback")


def least_violation(
    w: np.ndarray,
    ref: np.ndarray,
    b: np.ndarray,
    c: np.ndarray,
    rho: float,
    lo: np.ndarray,
    hi: np.ndarray,
    max_iter: int = 100,
) -> np.ndarray | None:
    """Minimise ``1/2 (u - ref)^T diag(w) (u - ref) + rho/2 ||max(0, c - b u)||^2`` over the box.

    A projected Newton method (Bertsekas 1982) on a strictly convex, piecewise
    quadratic objective: each step solves the Newton system on the free inputs
    (those not held at a bound by the gradient) for the currently violated rows,
    then backtracks along the projected path. It ends when the projected gradient
    vanishes, which for a piecewise quadratic happens after finitely many steps.

    Args:
        w: Diagonal weights ``(nu,)``, positive.
        ref: Reference ``(nu,)``.
        b: Rows ``(k, nu)``.
        c: Right-hand sides ``(k,)``: the conditions read ``b u >= c``.
        rho: Penalty on the squared violations.
        lo: Lower bounds ``(nu,)``.
        hi: Upper bounds ``(nu,)``.
        max_iter: Newton steps at most.

    Returns:
        The minimiser ``(nu,)`` in the box, or ``None`` if the numbers went non-finite.
    """

    def value(u: np.ndarray) -> float:
        r = np.maximum(c - b @ u, 0.0)
        d = u - ref
        return 0.5 * float(d @ (w * d)) + 0.5 * rho * float(r @ r)

    u = np.clip(ref, lo, hi)
    f = value(u)
    scale = 1.0 + float(np.max(np.abs(w * ref))) + rho * float(np.max(np.abs(c)))
    for _ in range(max_iter):
        r = c - b @ u
        act = r > 0
        grad = w * (u - ref) - rho * (b[act].T @ r[act])
        if np.max(np.abs(u - np.clip(u - grad, lo, hi))) <= 1e-12 * scale:
            break
        fixed = ((u <= lo) & (grad > 0)) | ((u >= hi) & (grad < 0))
        free = ~fixed
        h = np.diag(w) + rho * (b[act].T @ b[act])
        step = np.zeros_like(u)
        step[free] = -np.linalg.solve(h[np.ix_(free, free)], grad[free])
        step[fixed] = -grad[fixed]  # gradient-projected on the held inputs (they stay at their bound)
        t = 1.0
        while True:
            cand = np.clip(u + t * step, lo, hi)
            f_cand = value(cand)
            if f_cand <= f + 1e-4 * float(grad @ (cand - u)) or t < 1e-12:
                break
            t *= 0.5
        if not np.isfinite(f_cand):
            return None
        if np.max(np.abs(cand - u)) <= 1e-15 * (1.0 + np.max(np.abs(u))):
            u = cand
            break
        u, f = cand, f_cand
    return u if np.all(np.isfinite(u)) else None
