"""The exact one- and two-input QP of :func:`wrappers.cbf.qp.project_2d_batch` as compiled C.

The filter's QP with ``nu <= 2`` inputs is solved exactly by enumerating candidate active sets
(:func:`~wrappers.cbf.qp.project_2d_batch`). In numpy that is some sixty array operations per
call whatever the number of problems: most of the single filter's time in the closed loop
(DECISIONS.md#backup-cbf-speed). This module is the same algorithm, step for step, as a fixed C
loop over the problems (compiled once with the system C compiler, cached like the backup
kernels of :mod:`wrappers.cbf.native`), a small fraction of that per problem. ``project_2d_batch`` calls it when it
can be built and keeps the numpy code as the fallback without a compiler and as the test
oracle (``tests/wrappers/cbf/test_qp_native.py``: both agree to rounding on random problems).

The algorithm, per problem (see ``project_2d_batch``'s docstring for why each shortcut is
exact): in ``v = sqrt(w) u`` the rows ``g v >= e`` are the QP's rows and the box; rows the whole
box satisfies are dropped, a row the box cannot satisfy makes it infeasible; the candidates are
the reference, its projections onto the rows it violates and (``nu = 2``, only if none of those
is feasible) the vertices of a violated row with any kept row; the nearest feasible candidate
(within ``1e-9 (1 + |e|)``) wins, ties to the first, in the order violated rows first.
"""

from __future__ import annotations

import ctypes
import functools

import numpy as np

from wrappers.cbf.compiler import NativeUnavailableError, compile_source

__all__ = ["native_project_2d"]

_SOURCE = r"""
#include <math.h>
#define MAXR 512

/* One problem: returns 1 and writes v (scaled coordinates) if a feasible candidate exists. */
static int nearest(int nu, int nrows, const double* g, const double* lim, const double* r,
                   const double* cand, int ncand, double* best) {
    double bestd = INFINITY;
    int found = 0;
    for (int q = 0; q < ncand; q++) {
        const double* v = cand + q * nu;
        if (isnan(v[0]) || (nu == 2 && isnan(v[1]))) continue;
        int ok = 1;
        for (int i = 0; i < nrows && ok; i++) {
            double s = g[i * nu] * v[0];
            if (nu == 2) s += g[i * nu + 1] * v[1];
            if (!(s >= lim[i])) ok = 0;
        }
        if (!ok) continue;
        double d0 = v[0] - r[0], d = d0 * d0;
        if (nu == 2) { double d1 = v[1] - r[1]; d += d1 * d1; }
        if (d < bestd) { bestd = d; best[0] = v[0]; if (nu == 2) best[1] = v[1]; found = 1; }
    }
    return found;
}

int project(int n, int k, int nu, const double* w, const double* ref, const double* b, const double* c,
            const double* lo, const double* hi, double* u, unsigned char* ok) {
    if (k + 2 * nu > MAXR) return -1;
    double scale[2], g[MAXR * 2], e[MAXR], gap[MAXR], norm2[MAXR], lim[MAXR];
    double cand[(MAXR + 1) * 2], vert[2];
    for (int j = 0; j < nu; j++) scale[j] = 1.0 / sqrt(w[j]);
    for (int p = 0; p < n; p++) {
        const double* bp = b + (long)p * k * nu;
        const double* cp = c + (long)p * k;
        const double* rp = ref + (long)p * nu;
        double r[2];
        for (int j = 0; j < nu; j++) r[j] = rp[j] / scale[j];
        int dead = 0, nv, nk;
        /* Rows in the packed order: violated first, then the other kept ones (stable). */
        int order[MAXR], nord = 0, rest[MAXR], nrest = 0;
        double gall[MAXR * 2], eall[MAXR], gapall[MAXR], nall[MAXR];
        for (int i = 0; i < k + 2 * nu; i++) {
            int keep;
            if (i < k) {
                double low = 0.0, high = 0.0;
                for (int j = 0; j < nu; j++) {
                    double bl = bp[i * nu + j] * lo[j], bh = bp[i * nu + j] * hi[j];
                    double tol = 1e-9 * fabs(bp[i * nu + j]) * (1.0 + fmax(fabs(lo[j]), fabs(hi[j])));
                    low += fmin(bl, bh);
                    high += fmax(bl, bh) + tol;
                    gall[i * nu + j] = bp[i * nu + j] * scale[j];
                }
                if (high < cp[i] - 1e-9 * (1.0 + fabs(cp[i]))) dead = 1;
                keep = low < cp[i];
                eall[i] = cp[i];
            } else {
                int q = i - k, j = q % nu, upper = q >= nu;
                for (int jj = 0; jj < nu; jj++) gall[i * nu + jj] = 0.0;
                gall[i * nu + j] = upper ? -scale[j] : scale[j];
                eall[i] = upper ? -hi[j] : lo[j];
                keep = 1;
            }
            double gr = gall[i * nu] * r[0], nn = gall[i * nu] * gall[i * nu];
            if (nu == 2) { gr += gall[i * nu + 1] * r[1]; nn += gall[i * nu + 1] * gall[i * nu + 1]; }
            gapall[i] = eall[i] - gr;
            nall[i] = nn;
            if (keep && nn > 1e-24 && gapall[i] > 0) order[nord++] = i;
            else if (keep) rest[nrest++] = i;
        }
        nv = nord;
        for (int q = 0; q < nrest; q++) order[nord++] = rest[q];
        nk = nord;
        for (int q = 0; q < nk; q++) {
            int i = order[q];
            for (int j = 0; j < nu; j++) g[q * nu + j] = gall[i * nu + j];
            e[q] = eall[i];
            gap[q] = gapall[i];
            norm2[q] = nall[i];
            lim[q] = e[q] - 1e-9 * (1.0 + fabs(e[q]));
        }
        double best[2] = {0.0, 0.0};
        int found = 0;
        if (!dead) {
            for (int j = 0; j < nu; j++) cand[j] = r[j];
            for (int q = 0; q < nv; q++) {
                double step = gap[q] / norm2[q];
                for (int j = 0; j < nu; j++) cand[(q + 1) * nu + j] = r[j] + step * g[q * nu + j];
            }
            found = nearest(nu, nk, g, lim, r, cand, nv + 1, best);
            if (!found && nu == 2 && nv > 0 && nk > 1) {
                double bestd = INFINITY;
                for (int i = 0; i < nv; i++) {
                    for (int jq = 0; jq < nk; jq++) {
                        double gi0 = g[2 * i], gi1 = g[2 * i + 1], gj0 = g[2 * jq], gj1 = g[2 * jq + 1];
                        double det = gi0 * gj1 - gi1 * gj0;
                        if (!(fabs(det) > 1e-14 * sqrt(norm2[i] * norm2[jq]))) continue;
                        vert[0] = (e[i] * gj1 - e[jq] * gi1) / det;
                        vert[1] = (gi0 * e[jq] - gj0 * e[i]) / det;
                        double vb[2];
                        if (nearest(2, nk, g, lim, r, vert, 1, vb)) {
                            double d0 = vb[0] - r[0], d1 = vb[1] - r[1], d = d0 * d0 + d1 * d1;
                            if (d < bestd) { bestd = d; best[0] = vb[0]; best[1] = vb[1]; found = 1; }
                        }
                    }
                }
            }
        }
        for (int j = 0; j < nu; j++) {
            double v = found ? best[j] * scale[j] : rp[j];
            u[p * nu + j] = fmin(fmax(v, lo[j]), hi[j]);
        }
        ok[p] = (unsigned char)found;
    }
    return 0;
}
"""

#: The largest number of rows (QP rows plus the box's) the C code holds on its stack.
_MAX_ROWS = 512


@functools.cache
def _library() -> ctypes.CDLL | None:
    try:
        lib = compile_source(_SOURCE, "qp")
    except NativeUnavailableError:
        return None
    p = ctypes.c_void_p
    lib.project.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, p, p, p, p, p, p, p, p]
    lib.project.restype = ctypes.c_int
    return lib


def native_project_2d(
    w: np.ndarray, ref: np.ndarray, b: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`~wrappers.cbf.qp.project_2d_batch` in C: ``(u (N, nu), ok (N,))``, or ``None`` if unavailable.

    ``None`` when there is no C compiler (or the compile failed) or the problem has more rows than
    the C code holds (``k + 2 nu > 512``); the caller then runs the numpy code. Shapes as
    ``project_2d_batch``: ``w (nu,)``, ``ref (N, nu)``, ``b (N, k, nu)``, ``c (N, k)``, ``lo``, ``hi (nu,)``.
    """
    n, k, nu = b.shape
    lib = _library()
    if lib is None or k + 2 * nu > _MAX_ROWS or nu > 2:
        return None
    arrays = [np.ascontiguousarray(a, dtype=np.float64) for a in (w, ref, b, c, lo, hi)]
    u = np.empty((n, nu))
    ok = np.empty(n, dtype=np.uint8)
    lib.project(n, k, nu, *(a.ctypes.data for a in arrays), u.ctypes.data, ok.ctypes.data)
    return u, ok.astype(bool)
