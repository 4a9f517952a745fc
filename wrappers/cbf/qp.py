"""The small box-constrained QP behind the safety filter, with its least-violation fallback.

``min (u - r)^T W (u - r)`` subject to a few affine rows ``B u >= c`` and the
input box: for one or two inputs exactly, by enumerating the candidate active
sets (:func:`project_2d_batch`), otherwise by OSQP set up once with a fixed sparsity
pattern and warm-started per call; when that QP is infeasible, the
penalised-slack problem is solved exactly by a projected Newton method
(:func:`least_violation`).

:meth:`BoxQP.solve_rows` is the filter's whole solver path for ``N`` problems at once
(the clipped reference if it is feasible, the closed forms, then the QP): the single
filter calls it with ``N = 1``, the batched filter (:mod:`wrappers.cbf.batch`) with one
problem per env, so both take the same decisions. Everything but OSQP and the
least-violation fallback is vectorised over ``N`` in numpy; the exact enumeration runs as
compiled C where a compiler is available (:mod:`wrappers.cbf.qp_native`: numpy's per-call
overhead made it most of the single filter's time).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import osqp
import scipy.sparse as sp

from wrappers.cbf.qp_native import native_project_2d

if TYPE_CHECKING:
    from wrappers.cbf.filter import SafetyFilterConfig

__all__ = ["PATHS", "BoxQP", "least_violation", "project_2d", "project_2d_batch", "rowsum"]

#: The solver paths :meth:`BoxQP.solve_rows` reports, by code (index): the clipped reference was
#: feasible, a closed form, the QP (enumeration or OSQP), the least-violating input, an infeasible
#: QP left to the caller's fallback (the clipped reference), every solver failed (the clipped reference).
PATHS = ("inactive", "closed_form", "solved", "slack", "infeasible", "fallback")
_INACTIVE, _CLOSED_FORM, _SOLVED, _SLACK, _INFEASIBLE, _FALLBACK = range(len(PATHS))
#: Problems per group of the vertex enumeration (sorted by row count): bounds its temporary arrays
#: (at most 64 x 37 x 41 rows x candidates) and how much a group pays for its largest problem.
_GROUP = 64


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
        self.margin, self.infeasible_tol, self.closed_form = cfg.qp_margin, cfg.infeasible_tol, cfg.closed_form
        # Enumeration is exact and, with the rows the box satisfies dropped, cheaper than
        # OSQP's setup-free update + solve + polish (its cost: DECISIONS.md#backup-cbf-speed).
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

    def solve_rows(
        self, a: np.ndarray, b: np.ndarray, ref: np.ndarray, slack: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The filter's QP of ``N`` problems: rows ``a_i + b_i u >= qp_margin``, the box, reference ``ref``.

        Per problem, cheapest exact path first: the clipped reference if it satisfies every
        row (``"inactive"``); one row: the closed form (a scalar input's interval end, or the
        halfspace projection if it stays in the box); a scalar input with several rows: the
        interval; otherwise the QP (exact enumeration for ``nu <= 2``, else OSQP per problem),
        and if that is infeasible, the least-violating input (``slack=True``) or the clipped
        reference flagged ``"infeasible"`` for the caller's fallback (``slack=False``).

        Args:
            a: ``(N, k)`` finite.
            b: ``(N, k, nu)`` finite.
            ref: ``(N, nu)`` finite.
            slack: Solve the least-violation problem when the QP is infeasible.

        Returns:
            ``u (N, nu)`` inside the box and finite, the path codes ``(N,)`` (indices into
            :data:`PATHS`) and ``infeasible (N,)`` bool (some row violated beyond
            ``infeasible_tol`` by ``u``, or no input satisfies every row).
        """
        n, k, nu = b.shape
        lo, hi = self.lo, self.hi
        u0 = np.minimum(np.maximum(ref, lo), hi)  # np.clip costs more on these small arrays
        c = self.margin - a  # rows read b u >= c
        code, infeasible = np.zeros(n, np.int8), np.zeros(n, bool)
        todo = np.any(_times(b, u0) < c, axis=1)
        if not todo.any():  # the common case: every clipped reference is feasible
            return u0, code, infeasible
        u = u0.copy()
        if self.closed_form and k == 1:
            idx = np.flatnonzero(todo)
            u_cf, done, inf_cf = _one_row(self.w, b[idx, 0], c[idx, 0], ref[idx], lo, hi)
            sel = idx[done]
            u[sel], code[sel], infeasible[sel], todo[sel] = u_cf[done], _CLOSED_FORM, inf_cf[done], False
        elif self.closed_form and nu == 1:
            idx = np.flatnonzero(todo)
            u_int, ok = _interval(b[idx, :, 0], c[idx], ref[idx, 0], float(lo[0]), float(hi[0]))
            sel = idx[ok]
            u[sel, 0], code[sel], todo[sel] = u_int[ok], _CLOSED_FORM, False
        idx = np.flatnonzero(todo)
        if idx.size:
            got, path = self._qp_stage(b[idx], c[idx], ref[idx], slack)
            failed = (path >= _INFEASIBLE) | ~np.isfinite(got).all(1)
            path[failed & (path < _INFEASIBLE)] = _FALLBACK  # a non-finite "solution"
            got = np.where(failed[:, None], u0[idx], np.clip(got, lo, hi))  # OSQP honours the box only to its tol
            violated = _violated(a[idx], b[idx], got, self.margin, self.infeasible_tol)
            inf = failed | (path == _SLACK) | violated
            path[~failed & inf] = _SLACK
            u[idx], code[idx], infeasible[idx] = got, path, inf
        return u, code, infeasible

    def _qp_stage(self, b: np.ndarray, c: np.ndarray, ref: np.ndarray, slack: bool) -> tuple[np.ndarray, np.ndarray]:
        """The QP of ``b (n, k, nu)``, ``c (n, k)``, ``ref (n, nu)``: ``u (n, nu)`` (NaN where none) and path codes."""
        n = b.shape[0]
        got, path = np.full((n, self.nu), np.nan), np.full(n, _SOLVED, np.int8)
        if self.exact:
            u_ex, ok = project_2d_batch(self.w, ref, b, c, self.lo, self.hi)
            got[ok] = u_ex[ok]
            for j in np.flatnonzero(~ok):  # infeasible QPs: rare, and the fallback is per problem
                if not slack:
                    path[j] = _INFEASIBLE
                    continue
                u_lv = least_violation(self.w, ref[j], b[j], c[j], self.rho, self.lo, self.hi)
                path[j] = _FALLBACK if u_lv is None else _SLACK
                if u_lv is not None:
                    got[j] = u_lv
            return got, path
        for q in range(n):  # any number of inputs: OSQP, one problem at a time
            u_q, status = self.solve(b[q], c[q], ref[q], slack=slack)
            path[q] = PATHS.index(status)
            if u_q is not None:
                got[q] = u_q
        return got, path


def rowsum(x: np.ndarray) -> np.ndarray:
    """The sum over the last axis, left to right: the same numbers whatever the leading shape (no BLAS, no FMA)."""
    out = x[..., 0]
    for j in range(1, x.shape[-1]):
        out = out + x[..., j]
    return out


def _times(b: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``b (N, k, nu)`` times ``u (N, nu)`` -> ``(N, k)``."""
    return rowsum(b * u[:, None, :])


def _violated(a: np.ndarray, b: np.ndarray, u: np.ndarray, margin: float, tol: float) -> np.ndarray:
    """Whether some row ``a + b u >= margin`` is violated beyond ``tol (1 + |a|)``: ``(N,)`` bool."""
    return np.any(a + _times(b, u) - margin < -tol * (1.0 + np.abs(a)), axis=1)


def _one_row(
    w: np.ndarray, b: np.ndarray, c: np.ndarray, ref: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed forms of ``min ||u - ref||_W^2`` s.t. one row ``b u >= c`` and the box, for ``n`` problems.

    ``b (n, nu)``, ``c (n,)``, ``ref (n, nu)`` -> ``u (n, nu)``, ``done (n,)`` (the closed form
    applies; else the QP is needed), ``infeasible (n,)``.
    """
    n, nu = b.shape
    with np.errstate(all="ignore"):
        if nu == 1:
            # A scalar input: the feasible set is an interval, and the weight does not matter.
            bb, r, lo0, hi0 = b[:, 0], ref[:, 0], lo[0], hi[0]
            no_authority = np.abs(bb) <= 1e-12  # nothing helps: the clipped reference
            bound, pos = c / bb, bb > 0
            new_lo = np.where(pos, np.maximum(lo0, bound), lo0)
            new_hi = np.where(pos, hi0, np.minimum(hi0, bound))
            empty = new_lo > new_hi  # infeasible: the end of the box that violates least
            u = np.where(empty, np.where(pos, hi0, lo0), np.minimum(np.maximum(r, new_lo), new_hi))
            u = np.where(no_authority, np.clip(r, lo0, hi0), u)
            return u[:, None], np.ones(n, bool), no_authority | empty
        wb = b / w
        denom = rowsum(b * wb)
        lam = (c - rowsum(b * ref)) / denom
        u = ref + np.maximum(lam, 0.0)[:, None] * wb
        done = (denom > 1e-12) & np.all(u >= lo, axis=1) & np.all(u <= hi, axis=1)
    return u, done, np.zeros(n, bool)


def _interval(
    b: np.ndarray, c: np.ndarray, ref: np.ndarray, lo: float, hi: float
) -> tuple[np.ndarray, np.ndarray]:
    """A scalar input under rows ``b (n, k) u >= c (n, k)``: ``ref (n,)`` clipped into their interval and the box.

    Returns ``u (n,)`` and ``ok (n,)``: ``False`` where the interval is empty (the QP path then reports it).
    """
    pos, neg = b > 1e-12, b < -1e-12
    stuck = np.any((c > 0) & ~(pos | neg), axis=1)  # a row the input cannot move is violated
    with np.errstate(all="ignore"):
        q = c / b
    low = np.maximum(lo, np.where(pos, q, -np.inf).max(axis=1))
    high = np.minimum(hi, np.where(neg, q, np.inf).min(axis=1))
    return np.minimum(np.maximum(ref, low), high), ~stuck & (low <= high)


def project_2d(
    w: np.ndarray, ref: np.ndarray, b: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray | None:
    """Exactly ``argmin (u - ref)^T diag(w) (u - ref)`` s.t. ``b u >= c`` and the box, for ``nu <= 2``.

    One problem of :func:`project_2d_batch`: ``ref (nu,)``, ``b (k, nu)``, ``c (k,)``.

    Returns:
        The minimiser ``(nu,)``, or ``None`` if no input satisfies every row within
        ``1e-9 (1 + |c|)`` (infeasible).

    Raises:
        ValueError: ``nu > 2``.
    """
    u, ok = project_2d_batch(w, ref[None], b[None], c[None], lo, hi)
    return u[0] if ok[0] else None


def project_2d_batch(
    w: np.ndarray, ref: np.ndarray, b: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exactly ``argmin (u - ref)^T diag(w) (u - ref)`` s.t. ``b u >= c`` and the box, for ``N`` problems, ``nu <= 2``.

    In the scaled coordinates ``v = sqrt(w) u`` each is the Euclidean projection of the point
    ``r = sqrt(w) ref`` onto a convex polygon, which is ``r`` itself, its projection onto the line
    of a row that ``r`` violates, or a vertex (two rows active): the candidates are built and the
    nearest feasible one returned. Three exact shortcuts keep it cheap: rows that hold on the
    whole box are dropped (never active); a row that no input in the box satisfies (with the
    tolerance) makes the problem infeasible at once; and only vertices with at least one row
    that ``r`` violates are built (at an optimal vertex with both multipliers positive,
    ``v* = r + l_i g_i + l_j g_j`` with ``g_i r >= e_i`` and ``g_j r >= e_j`` would need
    ``|g_i . g_j| >= |g_i| |g_j|``: parallel rows, which have no vertex; with a multiplier zero
    the optimum is a projection candidate). The rows of all problems are packed (violated
    first) to the largest counts, padded with rows that always hold.

    Args:
        w: Diagonal weights ``(nu,)``, positive.
        ref: References ``(N, nu)``.
        b: Rows ``(N, k, nu)``.
        c: Right-hand sides ``(N, k)``.
        lo: Lower bounds ``(nu,)``.
        hi: Upper bounds ``(nu,)``.

    Returns:
        The minimisers ``(N, nu)`` and ``ok (N,)``: ``False`` where no input satisfies every row
        within ``1e-9 (1 + |c|)`` (infeasible; the row of the minimisers is then the clipped
        reference). Rows must be finite (a row with a NaN is never active; the filter sends
        finite rows only).

    The same algorithm runs as compiled C where a C compiler is available
    (:mod:`wrappers.cbf.qp_native`, some thirty times faster for one problem), else in numpy
    (:func:`_project_2d_numpy`); both give the same numbers (the test compares them).

    Raises:
        ValueError: ``nu > 2``.
    """
    if b.shape[2] > 2:
        raise ValueError(f"project_2d handles at most 2 inputs, got {b.shape[2]}")
    native = native_project_2d(w, ref, b, c, lo, hi)
    return _project_2d_numpy(w, ref, b, c, lo, hi) if native is None else native


def _project_2d_numpy(
    w: np.ndarray, ref: np.ndarray, b: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_2d_batch` in numpy (no compiler; the C code's test oracle), ``nu <= 2``."""
    n, _, nu = b.shape
    scale = 1.0 / np.sqrt(w)
    eye = np.broadcast_to(np.eye(nu) * scale, (n, nu, nu))
    g_all = np.concatenate((b * scale, eye, -eye), 1)  # rows g v >= e in v = sqrt(w) u: b's rows, then the box
    rhs_all = np.concatenate((c, np.broadcast_to(lo, (n, nu)), np.broadcast_to(-hi, (n, nu))), 1)
    r = ref / scale
    # Rows that hold for every input in the box can never be active; one that holds for none,
    # not even within the feasibility tolerance of the rows and of the box, leaves nothing.
    low_end, high_end = np.minimum(b * lo, b * hi), np.maximum(b * lo, b * hi)
    box_tol = 1e-9 * np.abs(b) * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    dead = np.any(rowsum(high_end + box_tol) < c - 1e-9 * (1.0 + np.abs(c)), axis=1)
    keep_all = np.concatenate((rowsum(low_end) < c, np.ones((n, 2 * nu), bool)), 1)
    gap_all = rhs_all - _times(g_all, r)
    norm2_all = rowsum(g_all * g_all)
    viol_all = keep_all & (norm2_all > 1e-24) & (gap_all > 0)
    # Pack: the violated rows first, then the other kept ones, then the dropped ones (cut or padded).
    rank = np.where(viol_all, 0, np.where(keep_all, 1, 2))
    n_rows, n_viol = int(keep_all.sum(1).max(initial=0)), int(viol_all.sum(1).max(initial=0))
    if n == 1:  # the single filter's case: plain indexing, nothing padded
        order = np.argsort(rank[0], kind="stable")[:n_rows]
        g, rhs, norm2, gap = g_all[:, order], rhs_all[:, order], norm2_all[:, order], gap_all[:, order]
        viol = viol_all[:, order[:n_viol]]
    else:
        order = np.argsort(rank, axis=1, kind="stable")[:, :n_rows]
        valid = np.take_along_axis(keep_all, order, 1)
        g = np.where(valid[..., None], np.take_along_axis(g_all, order[..., None], 1), 0.0)
        rhs = np.where(valid, np.take_along_axis(rhs_all, order, 1), -np.inf)  # a padded row: 0 v >= -inf
        norm2, gap = np.take_along_axis(norm2_all, order, 1), np.take_along_axis(gap_all, order, 1)
        viol = np.take_along_axis(viol_all, order[:, :n_viol], 1)
    lim = rhs - 1e-9 * (1.0 + np.abs(rhs))
    # The reference itself, or a feasible projection onto the halfplane of a row it violates, is
    # optimal (that halfplane contains the polygon); only if there is none is the optimum a vertex.
    with np.errstate(all="ignore"):
        step = np.where(viol, gap[:, :n_viol] / norm2[:, :n_viol], np.nan)  # NaN: not a candidate
    proj = np.concatenate((r[:, None], r[:, None] + step[..., None] * g[:, :n_viol]), 1)
    best, found = _nearest_feasible(proj, g, lim, r)
    found &= ~dead
    todo = np.flatnonzero(~(found | dead))
    if nu == 2 and todo.size and n_viol and n_rows > 1:
        # Problems sorted by their row counts and taken in small groups, each cut to its own counts
        # (the packed order puts every problem's rows first), so that few pay for the largest.
        rows_of, viol_of = keep_all.sum(1)[todo], viol_all.sum(1)[todo]
        todo = todo[np.lexsort((rows_of, viol_of))]
        rows_of, viol_of = keep_all.sum(1)[todo], viol_all.sum(1)[todo]
        for start in range(0, todo.size, _GROUP):
            sel, cut = todo[start : start + _GROUP], int(rows_of[start : start + _GROUP].max())
            first = int(viol_of[start : start + _GROUP].max())
            gs, rs, ns = g[sel, :cut], rhs[sel, :cut], norm2[sel, :cut]
            # Every (violated row i, row j) pair by broadcasting: (n, first, cut); i == j and parallel
            # pairs have no vertex, pairs counted twice are harmless.
            gi0, gi1, ri = gs[:, :first, None, 0], gs[:, :first, None, 1], rs[:, :first, None]
            gj0, gj1, rj = gs[:, None, :, 0], gs[:, None, :, 1], rs[:, None, :]
            with np.errstate(all="ignore"):
                det = gi0 * gj1 - gi1 * gj0
                nz = np.abs(det) > 1e-14 * np.sqrt(ns[:, :first, None] * ns[:, None, :])
                vertices = np.stack(((ri * gj1 - rj * gi1) / det, (gi0 * rj - gj0 * ri) / det), -1)
            vertices[~nz] = np.nan
            best[sel], found[sel] = _nearest_feasible(vertices.reshape(len(sel), -1, 2), gs, lim[sel, :cut], r[sel])
    u = np.minimum(np.maximum(np.where(found[:, None], best * scale, ref), lo), hi)
    return u, found


def _nearest_feasible(
    v: np.ndarray, g: np.ndarray, lim: np.ndarray, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per problem, the candidate of ``v (n, C, nu)`` nearest ``r (n, nu)`` with ``g v >= lim`` (``g (n, R, nu)``).

    Returns the candidates ``(n, nu)`` and ``found (n,)``; ties go to the first candidate.
    """
    feasible = np.all(v @ g.transpose(0, 2, 1) >= lim[:, None, :], axis=2)  # NaN compares False: never feasible
    d = v - r[:, None]
    dist = np.where(feasible, rowsum(d * d), np.inf)
    pick = np.argmin(dist, axis=1)
    return v[np.arange(v.shape[0]), pick], feasible.any(axis=1)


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
