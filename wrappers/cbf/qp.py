"""The small box-constrained QP behind the safety filter, with its least-violation fallback.

``min (u - r)^T W (u - r)`` subject to a few affine rows ``B u >= c`` and the
input box: for one or two inputs exactly, by enumerating the candidate active
sets (:func:`project_2d`), otherwise by OSQP set up once with a fixed sparsity
pattern and warm-started per call; when that QP is infeasible, the
penalised-slack problem is solved exactly by a projected Newton method
(:func:`least_violation`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import osqp
import scipy.sparse as sp

if TYPE_CHECKING:
    from wrappers.cbf.filter import SafetyFilterConfig

__all__ = ["BoxQP", "least_violation", "project_2d"]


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
        # Enumeration is exact and, with the rows the box satisfies dropped, cheaper than
        # OSQP's setup-free update + solve + polish (~250 us with 37 rows, DECISIONS.md#backup-cbf-speed).
        self.exact = nu <= 2 and cfg.closed_form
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

    def solve(self, b: np.ndarray, c: np.ndarray, ref: np.ndarray, slack: bool = True) -> tuple[np.ndarray | None, str]:
        """Solve for rows ``b (k, nu)``, bounds ``c (k,)`` and reference ``ref (nu,)``.

        With ``slack=False`` an infeasible QP returns ``(None, "infeasible")`` without the
        least-violation solve (for a caller that applies its own fallback).

        Returns:
            The input and ``"solved"`` (OSQP's ``solved`` status, or the exact enumeration for
            ``nu <= 2``; the caller checks the residuals) or ``"slack"`` (the least-violating
            input), or ``(None, "fallback")`` if even that failed.
        """
        if self.exact:
            u_exact = project_2d(self.w, ref, b, c, self.lo, self.hi)
            if u_exact is not None:
                return u_exact, "solved"
            if not slack:
                return None, "infeasible"
            u = least_violation(self.w, ref, b, c, self.rho, self.lo, self.hi)
            return (u, "slack") if u is not None else (None, "fallback")
        self._hard_ax[:, : self.k] = b.T
        self._lo_hard[: self.k] = c
        self._hard.update(q=-self.w * ref, l=self._lo_hard, Ax=self._hard_ax.ravel())
        res = self._hard.solve(raise_error=False)
        if res.info.status_val == osqp.SolverStatus.OSQP_SOLVED and res.x is not None and np.all(np.isfinite(res.x)):
            return np.asarray(res.x, dtype=np.float64), "solved"
        if not slack:
            return None, "infeasible"
        # The rows are deliberately *not* normalised: a condition the input can barely move
        # (tiny ||b_i||, e.g. a side wall when the thrust is vertical) would then dominate the
        # slack objective and drag the input to a bound, crashing into the floor instead.
        u = least_violation(self.w, ref, b, c, self.rho, self.lo, self.hi)
        return (u, "slack") if u is not None else (None, "fallback")


def project_2d(
    w: np.ndarray, ref: np.ndarray, b: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray | None:
    """Exactly ``argmin (u - ref)^T diag(w) (u - ref)`` s.t. ``b u >= c`` and the box, for ``nu <= 2``.

    In the scaled coordinates ``v = sqrt(w) u`` this is the Euclidean projection of a point onto
    a convex polygon, which is the point itself, its projection onto one edge's line, or a
    vertex (two rows active): every candidate is built (rows that hold on the whole box
    are dropped first: they are never active) and the nearest feasible one returned.

    Args:
        w: Diagonal weights ``(nu,)``, positive.
        ref: Reference ``(nu,)``.
        b: Rows ``(k, nu)``.
        c: Right-hand sides ``(k,)``.
        lo: Lower bounds ``(nu,)``.
        hi: Upper bounds ``(nu,)``.

    Returns:
        The minimiser ``(nu,)``, or ``None`` if no input satisfies every row within
        ``1e-9 (1 + |c|)`` (infeasible) or the numbers are not finite.

    Raises:
        ValueError: ``nu > 2``.
    """
    nu = w.shape[0]
    if nu > 2:
        raise ValueError(f"project_2d handles at most 2 inputs, got {nu}")
    # Rows that hold for every input in the box can never be active.
    keep = np.minimum(b * lo, b * hi).sum(-1) < c
    eye = np.eye(nu)
    scale = 1.0 / np.sqrt(w)
    g = np.concatenate((b[keep], eye, -eye)) * scale  # rows g v >= e in v = sqrt(w) u: the kept ones, the box
    rhs = np.concatenate((c[keep], lo, -hi))
    r = ref / scale
    tol = 1e-9 * (1.0 + np.abs(rhs))
    norm2 = np.einsum("ij,ij->i", g, g)
    gap = rhs - g @ r
    ok = (norm2 > 1e-24) & (gap > 0)
    # The reference itself, or a feasible projection onto the halfplane of a row it violates, is
    # optimal (that halfplane contains the polygon); only if there is none is the optimum a vertex.
    proj = np.concatenate((r[None], r + (gap[ok] / norm2[ok])[:, None] * g[ok]))
    best = _nearest_feasible(proj, g, rhs, tol, r)
    if best is None and nu == 2:
        i, j = np.triu_indices(g.shape[0], 1)
        det = g[i, 0] * g[j, 1] - g[i, 1] * g[j, 0]
        nz = np.abs(det) > 1e-14 * np.sqrt(norm2[i] * norm2[j])
        i, j, det = i[nz], j[nz], det[nz]
        vertices = np.stack(
            ((rhs[i] * g[j, 1] - rhs[j] * g[i, 1]) / det, (g[i, 0] * rhs[j] - g[j, 0] * rhs[i]) / det), -1
        )
        best = _nearest_feasible(vertices, g, rhs, tol, r)
    return None if best is None else np.clip(best * scale, lo, hi)


def _nearest_feasible(
    v: np.ndarray, g: np.ndarray, rhs: np.ndarray, tol: np.ndarray, r: np.ndarray
) -> np.ndarray | None:
    """The candidate of ``v (n, nu)`` nearest ``r`` that satisfies ``g v >= rhs - tol``, or ``None``."""
    feasible = (v @ g.T >= rhs - tol).all(1)  # NaN compares False: never feasible
    if not feasible.any():
        return None
    v = v[feasible]
    d = v - r
    return v[np.argmin(np.einsum("ij,ij->i", d, d))]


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
