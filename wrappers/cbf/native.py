"""The backup rollout and its sensitivity as generated C, compiled once and called through ``ctypes``.

:class:`~wrappers.cbf.backup.BackupConditions` needs, per filter call, an Euler
rollout of the closed loop ``x_{k+1} = x_k + dt (f + g pi_b)(x_k)`` over tens
of steps together with its sensitivity ``S_k = d x_k / d x_0``. Eager torch
autograd costs ~3 ms for the unicycle, ``torch.compile`` (inductor, C++
wrapper) 0.2 ms for the unicycle and 0.7 ms for the quadrotor after a 1-4 min
compile, and a Python loop over SymPy-generated per-step code is bound by the
interpreter at ~10 us per quadrotor step (DECISIONS.md#backup-cbf-speed). Here
the per-step maps are traced once into SymPy (:func:`wrappers.cbf.symbolic.trace_sympy`,
the translation the barrier conditions use), differentiated there
(``F(x)`` and its Jacobian ``DF(x)``, ``l`` and ``dl/dx``, ``h_S`` and ``dh_S/dx``,
``f`` and ``g``), printed as C with common subexpressions eliminated, and
compiled with the system C compiler (``$CC``, else ``cc``; the one
``torch.compile`` uses) into a shared library cached by the hash of its source.
The rollout loop itself is a fixed C loop: the conditions propagate only the directional
sensitivities ``V_{k+1} = DF(x_k) V_k``, ``V_0 = [f(x_0) g(x_0)]`` (``a`` and ``b`` are ``dh/dx_0``
applied to ``f`` and ``g``; ``nx (1 + nu)`` numbers instead of the ``nx^2`` of the full
sensitivity, which :meth:`RolloutKernel.gradients` still propagates), and the certification
rollout (:meth:`RolloutKernel.lowest`, :meth:`RolloutKernel.verify`) evaluates values only. Every
entry loops over a batch of states inside C: one ``ctypes`` call per batch.

:func:`build_kernel` raises :class:`NativeUnavailableError` when there is no
compiler or the functions cannot be traced; the caller falls back to eager
torch. Nothing here imports Gymnasium, ``safe_nav_envs`` or ``agents``.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import sympy as sp
import torch
from torch import Tensor

from wrappers.cbf.symbolic import UnsupportedGraphError, trace_sympy

__all__ = ["NativeUnavailableError", "RolloutKernel", "build_kernel"]


class NativeUnavailableError(Exception):
    """The C kernel cannot be built here (no compiler, a function that cannot be traced, a failed compile)."""


_C_TEMPLATE = r"""
#include <math.h>
#include <stdlib.h>
#define NX {nx}
#define NU {nu}
#define NC {nc}
#define NT {nt}

static void step_map(const double* x, double* y, double* D) {{
{step}
}}
static void step_value(const double* x, double* y) {{
{step_value}
}}
static void safety(const double* x, double* l, double* dl) {{
{safety}
}}
static void terminal(const double* x, double* t, double* dt) {{
{terminal}
}}
/* Values only (no derivatives): the certification rollout of lowest() and verify(). */
static void safety_value(const double* x, double* l) {{
{safety_value}
}}
static void terminal_value(const double* x, double* t) {{
{terminal_value}
}}
static void drift_input(const double* x, double* f, double* g) {{
{fg}
}}
static void controller(const double* x, double* u) {{
{controller}
}}

/* Barriers h (m,) and gradients dh (m, NX) of one state; m = (steps / every) * NC + NT. */
static void barriers(const double* x0, int steps, int every, double margin, double* h, double* dh) {{
    double x[NX], y[NX], D[NX * NX], S[NX * NX], T[NX * NX], l[NC], dl[NC * NX], t[NT], dtm[NT * NX];
    int i, j, r, c, k, row = 0;
    for (i = 0; i < NX; i++) {{ x[i] = x0[i]; for (j = 0; j < NX; j++) S[i * NX + j] = (i == j); }}
    for (k = 1; k <= steps; k++) {{
        step_map(x, y, D);
        for (i = 0; i < NX; i++) for (j = 0; j < NX; j++) {{
            double s = 0.0;
            for (r = 0; r < NX; r++) s += D[i * NX + r] * S[r * NX + j];
            T[i * NX + j] = s;
        }}
        for (i = 0; i < NX * NX; i++) S[i] = T[i];
        for (i = 0; i < NX; i++) x[i] = y[i];
        if (k % every == 0) {{
            safety(x, l, dl);
            for (c = 0; c < NC; c++, row++) {{
                h[row] = l[c] - margin;
                for (j = 0; j < NX; j++) {{
                    double s = 0.0;
                    for (r = 0; r < NX; r++) s += dl[c * NX + r] * S[r * NX + j];
                    dh[row * NX + j] = s;
                }}
            }}
        }}
    }}
    terminal(x, t, dtm);
    for (c = 0; c < NT; c++, row++) {{
        h[row] = t[c] - margin;
        for (j = 0; j < NX; j++) {{
            double s = 0.0;
            for (r = 0; r < NX; r++) s += dtm[c * NX + r] * S[r * NX + j];
            dh[row * NX + j] = s;
        }}
    }}
}}

/* The conditions a + b u >= 0 of one state, h (m,), a (m,), b (m, NU), by forward directional
   sensitivities: only V_k = (d x_k / d x_0) [f(x_0) g(x_0)] (NX x (1 + NU)) is propagated, not the
   whole NX x NX sensitivity, since a = dh . f(x_0) + alpha h and b = dh . g(x_0). */
#define ND (1 + NU)
/* Row c of the gradient rows G (., NX) applied to the directions V (NX, ND): out (ND,). */
static void apply_row(const double* G, int c, const double* V, double* out) {{
    int j, r;
    for (j = 0; j < ND; j++) {{
        out[j] = 0.0;
        for (r = 0; r < NX; r++) out[j] += G[c * NX + r] * V[r * ND + j];
    }}
}}
static void conditions_one(const double* x0, int steps, int every, double margin, double alpha,
                           double* h, double* a, double* b) {{
    double x[NX], y[NX], D[NX * NX], V[NX * ND], W[NX * ND], l[NC], dl[NC * NX], t[NT], dtm[NT * NX];
    double f[NX], g[NX * NU], s[ND];
    int i, j, r, c, k, q, row = 0;
    drift_input(x0, f, g);
    for (i = 0; i < NX; i++) {{
        x[i] = x0[i];
        V[i * ND] = f[i];
        for (q = 0; q < NU; q++) V[i * ND + 1 + q] = g[i * NU + q];
    }}
    for (k = 1; k <= steps; k++) {{
        step_map(x, y, D);
        for (i = 0; i < NX; i++) for (j = 0; j < ND; j++) {{
            double acc = 0.0;
            for (r = 0; r < NX; r++) acc += D[i * NX + r] * V[r * ND + j];
            W[i * ND + j] = acc;
        }}
        for (i = 0; i < NX * ND; i++) V[i] = W[i];
        for (i = 0; i < NX; i++) x[i] = y[i];
        if (k % every == 0) {{
            safety(x, l, dl);
            for (c = 0; c < NC; c++, row++) {{
                apply_row(dl, c, V, s);
                h[row] = l[c] - margin;
                a[row] = s[0] + alpha * h[row];
                for (q = 0; q < NU; q++) b[row * NU + q] = s[1 + q];
            }}
        }}
    }}
    terminal(x, t, dtm);
    for (c = 0; c < NT; c++, row++) {{
        apply_row(dtm, c, V, s);
        h[row] = t[c] - margin;
        a[row] = s[0] + alpha * h[row];
        for (q = 0; q < NU; q++) b[row * NU + q] = s[1 + q];
    }}
}}

/* The conditions a + b u >= 0 of B states: h (B, m), a (B, m), b (B, m, NU); dh: unused (kept for the ABI). */
void conditions(int B, const double* X, int steps, int every, double margin, double alpha, int m,
                double* H, double* A, double* Bm, double* dh) {{
    int n;
    (void)dh;
    for (n = 0; n < B; n++)
        conditions_one(X + n * NX, steps, every, margin, alpha, H + n * m, A + n * m, Bm + n * m * NU);
}}

/* Barrier values and gradients of B states (for inspection and tests): H (B, m), DH (B, m, NX). */
void gradients(int B, const double* X, int steps, int every, double margin, int m, double* H, double* DH) {{
    int n;
    for (n = 0; n < B; n++) barriers(X + n * NX, steps, every, margin, H + n * m, DH + n * m * NX);
}}

/* Lowest of every l(x_k) - margin, k = 0..steps, and of h_S(x_steps) - margin, on the rollout from x0. */
static double lowest_one(const double* x0, int steps, double margin) {{
    double x[NX], y[NX], l[NC], t[NT];
    double low = INFINITY;
    int i, k;
    for (i = 0; i < NX; i++) x[i] = x0[i];
    for (k = 0; k <= steps; k++) {{
        if (k > 0) {{ step_value(x, y); for (i = 0; i < NX; i++) x[i] = y[i]; }}
        safety_value(x, l);
        for (i = 0; i < NC; i++) low = (l[i] - margin < low || isnan(l[i])) ? l[i] - margin : low;
    }}
    terminal_value(x, t);
    for (i = 0; i < NT; i++) low = (t[i] - margin < low || isnan(t[i])) ? t[i] - margin : low;
    return low;
}}

/* One Euler step y = x + dt (f(x) + g(x) u). */
static void euler_one(const double* x, const double* u, double dt, double* y) {{
    double f[NX], g[NX * NU];
    int i, q;
    drift_input(x, f, g);
    for (i = 0; i < NX; i++) {{
        double s = f[i];
        for (q = 0; q < NU; q++) s += g[i * NU + q] * u[q];
        y[i] = x[i] + dt * s;
    }}
}}

/* lowest_one of B states: out (B,). */
void lowest(int B, const double* X, int steps, double margin, double* out) {{
    int n;
    for (n = 0; n < B; n++) out[n] = lowest_one(X + n * NX, steps, margin);
}}

/* One Euler step of B states under inputs U (B, NU): Y (B, NX). */
void euler(int B, const double* X, const double* U, double dt, double* Y) {{
    int n;
    for (n = 0; n < B; n++) euler_one(X + n * NX, U + n * NU, dt, Y + n * NX);
}}

/* The verification of B inputs: lowest_one of the state each input U (B, NU) leads to, out (B,). */
void verify(int B, const double* X, const double* U, double dt, int steps, double margin, double* out) {{
    double y[NX];
    int n;
    for (n = 0; n < B; n++) {{
        euler_one(X + n * NX, U + n * NU, dt, y);
        out[n] = lowest_one(y, steps, margin);
    }}
}}

/* --- The disturbed rollout (wrappers.cbf.backup, robust): called only with a disturbance, so the nominal
   entries above stay as they are. D (NX, nd) row-major is a run-time argument. --------------------------------- */

/* First-order worst-case drift of G . x_k per unit of d: dt * sum_i ||G Phi(k, i) D||_2, Phi(k, i) = DF(x_(k-1))
   ... DF(x_i) (Phi(k, k) = I). The disturbance of rollout step i-1 -> i enters x_i (i = 1..k); with init, one
   more enters x_0 itself (the plant step before the rollout: the verification's next state). DFs: DF(x_0) ...
   DF(x_(k-1)), NX x NX each. */
static double drift(const double* G, int k, const double* DFs, const double* Dm, int nd, double dt, int init) {{
    double w[NX], t[NX], s = 0.0;
    int i, j, r, q, last = init ? 0 : 1;
    for (j = 0; j < NX; j++) w[j] = G[j];
    for (i = k; i >= last; i--) {{
        double sq = 0.0;
        for (q = 0; q < nd; q++) {{
            double acc = 0.0;
            for (r = 0; r < NX; r++) acc += w[r] * Dm[r * nd + q];
            sq += acc * acc;
        }}
        s += sqrt(sq);
        if (i > last) {{
            const double* M = DFs + (i - 1) * NX * NX;
            for (j = 0; j < NX; j++) {{
                double acc = 0.0;
                for (r = 0; r < NX; r++) acc += w[r] * M[r * NX + j];
                t[j] = acc;
            }}
            for (j = 0; j < NX; j++) w[j] = t[j];
        }}
    }}
    return dt * s;
}}

/* conditions_one plus, per row, the projections P (m, nd) of dh/dx_0 on D (forward directions: V_0 = [f g D])
   and the drift W (m,) of the row's value per unit d (drift(), init = 0). h, a and b are the nominal ones. */
static void robust_conditions_one(const double* x0, int steps, int every, double margin, double alpha, int nd,
                                  const double* Dm, double dt, double* DFs, double* V, double* Wk,
                                  double* h, double* a, double* b, double* P, double* W) {{
    double x[NX], y[NX], l[NC], dl[NC * NX], t[NT], dtm[NT * NX], f[NX], g[NX * NU];
    int i, j, r, c, k, q, row = 0, nv = 1 + NU + nd;
    drift_input(x0, f, g);
    for (i = 0; i < NX; i++) {{
        x[i] = x0[i];
        V[i * nv] = f[i];
        for (q = 0; q < NU; q++) V[i * nv + 1 + q] = g[i * NU + q];
        for (q = 0; q < nd; q++) V[i * nv + 1 + NU + q] = Dm[i * nd + q];
    }}
    for (k = 1; k <= steps; k++) {{
        double* D = DFs + (k - 1) * NX * NX;
        step_map(x, y, D);
        for (i = 0; i < NX; i++) for (j = 0; j < nv; j++) {{
            double acc = 0.0;
            for (r = 0; r < NX; r++) acc += D[i * NX + r] * V[r * nv + j];
            Wk[i * nv + j] = acc;
        }}
        for (i = 0; i < NX * nv; i++) V[i] = Wk[i];
        for (i = 0; i < NX; i++) x[i] = y[i];
        if (k % every == 0) {{
            safety(x, l, dl);
            for (c = 0; c < NC; c++, row++) {{
                h[row] = l[c] - margin;
                for (j = 0; j < nv; j++) {{
                    double acc = 0.0;
                    for (r = 0; r < NX; r++) acc += dl[c * NX + r] * V[r * nv + j];
                    if (j == 0) a[row] = acc + alpha * h[row];
                    else if (j <= NU) b[row * NU + j - 1] = acc;
                    else P[row * nd + j - 1 - NU] = acc;
                }}
                W[row] = drift(dl + c * NX, k, DFs, Dm, nd, dt, 0);
            }}
        }}
    }}
    terminal(x, t, dtm);
    for (c = 0; c < NT; c++, row++) {{
        h[row] = t[c] - margin;
        for (j = 0; j < nv; j++) {{
            double acc = 0.0;
            for (r = 0; r < NX; r++) acc += dtm[c * NX + r] * V[r * nv + j];
            if (j == 0) a[row] = acc + alpha * h[row];
            else if (j <= NU) b[row * NU + j - 1] = acc;
            else P[row * nd + j - 1 - NU] = acc;
        }}
        W[row] = drift(dtm + c * NX, steps, DFs, Dm, nd, dt, 0);
    }}
}}

/* robust_conditions_one of B states: H, A (B, m), Bm (B, m, NU), P (B, m, nd), W (B, m). */
void robust_conditions(int B, const double* X, int steps, int every, double margin, double alpha, int m, int nd,
                       const double* Dm, double dt, double* H, double* A, double* Bm, double* P, double* W) {{
    int n, nv = 1 + NU + nd;
    double* DFs = (double*)malloc(sizeof(double) * (size_t)(steps > 0 ? steps : 1) * NX * NX);
    double* V = (double*)malloc(sizeof(double) * NX * nv * 2);
    if (!DFs || !V) {{ free(DFs); free(V); for (n = 0; n < B * m; n++) H[n] = A[n] = NAN; return; }}
    for (n = 0; n < B; n++)
        robust_conditions_one(X + n * NX, steps, every, margin, alpha, nd, Dm, dt, DFs, V, V + NX * nv,
                              H + n * m, A + n * m, Bm + n * m * NU, P + n * m * nd, W + n * m);
    free(DFs);
    free(V);
}}

/* lowest_one with every value lowered by dmax times its drift (init: the start itself is off, see drift()). */
static double robust_lowest_one(const double* x0, int steps, double margin, int nd, const double* Dm, double dt,
                                double dmax, int init, double* DFs) {{
    double x[NX], y[NX], l[NC], dl[NC * NX], t[NT], dtm[NT * NX], v;
    double low = INFINITY;
    int i, k;
    for (i = 0; i < NX; i++) x[i] = x0[i];
    for (k = 0; k <= steps; k++) {{
        if (k > 0) {{ step_map(x, y, DFs + (k - 1) * NX * NX); for (i = 0; i < NX; i++) x[i] = y[i]; }}
        safety(x, l, dl);
        for (i = 0; i < NC; i++) {{
            v = l[i] - margin - dmax * drift(dl + i * NX, k, DFs, Dm, nd, dt, init);
            low = (v < low || isnan(v)) ? v : low;
        }}
    }}
    terminal(x, t, dtm);
    for (i = 0; i < NT; i++) {{
        v = t[i] - margin - dmax * drift(dtm + i * NX, steps, DFs, Dm, nd, dt, init);
        low = (v < low || isnan(v)) ? v : low;
    }}
    return low;
}}

/* robust_lowest_one of B states (init = 0): out (B,). */
void robust_lowest(int B, const double* X, int steps, double margin, int nd, const double* Dm, double dt, double dmax,
                   double* out) {{
    int n;
    double* DFs = (double*)malloc(sizeof(double) * (size_t)(steps > 0 ? steps : 1) * NX * NX);
    if (!DFs) {{ for (n = 0; n < B; n++) out[n] = NAN; return; }}
    for (n = 0; n < B; n++) out[n] = robust_lowest_one(X + n * NX, steps, margin, nd, Dm, dt, dmax, 0, DFs);
    free(DFs);
}}

/* The robust verification: robust_lowest_one (init = 1) of the nominal next state of each input: out (B,). */
void robust_verify(int B, const double* X, const double* U, double dt, int steps, double margin, int nd,
                   const double* Dm, double dmax, double* out) {{
    double y[NX];
    int n;
    double* DFs = (double*)malloc(sizeof(double) * (size_t)(steps > 0 ? steps : 1) * NX * NX);
    if (!DFs) {{ for (n = 0; n < B; n++) out[n] = NAN; return; }}
    for (n = 0; n < B; n++) {{
        euler_one(X + n * NX, U + n * NU, dt, y);
        out[n] = robust_lowest_one(y, steps, margin, nd, Dm, dt, dmax, 1, DFs);
    }}
    free(DFs);
}}

/* The backup controller pi_b of B states: U (B, NU). */
void backup(int B, const double* X, double* U) {{
    int n;
    for (n = 0; n < B; n++) controller(X + n * NX, U + n * NU);
}}
"""


def _trace(fn: Callable[[Tensor], Tensor], xs: Sequence[sp.Symbol], size: int) -> list[sp.Expr]:
    """``fn`` on one symbolic state as a flat list of ``size`` SymPy expressions."""
    nx = len(xs)
    (out,) = trace_sympy(fn, [torch.zeros(nx, dtype=torch.float64)], [np.array(xs, dtype=object)])
    flat = [sp.sympify(v) for v in np.asarray(out, dtype=object).reshape(-1).tolist()]
    if len(flat) != size:
        raise NativeUnavailableError(f"a traced function gave {len(flat)} values, expected {size}")
    return flat


def _body(outputs: Sequence[tuple[str, Sequence[sp.Expr]]], xs: Sequence[sp.Symbol]) -> str:
    """C statements assigning every ``name[i] = expr_i`` (common subexpressions shared)."""
    flat = [e for _, exprs in outputs for e in exprs]
    replacements, reduced = sp.cse(flat, symbols=sp.numbered_symbols("t_"))
    subs = {x: sp.Symbol(f"x[{i}]") for i, x in enumerate(xs)}
    lines = [f"    const double {sym} = {sp.ccode(expr.xreplace(subs))};" for sym, expr in replacements]
    it = iter(reduced)
    for name, exprs in outputs:
        for i in range(len(exprs)):
            lines.append(f"    {name}[{i}] = {sp.ccode(sp.sympify(next(it)).xreplace(subs))};")
    return "\n".join(lines) if lines else "    (void)x;"


def _jacobian(exprs: Sequence[sp.Expr], xs: Sequence[sp.Symbol]) -> list[sp.Expr]:
    return [sp.diff(e, x) for e in exprs for x in xs]


def _compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise NativeUnavailableError("no C compiler found (set $CC, or install cc/gcc)")
    return cc


def _compile(source: str) -> ctypes.CDLL:
    """Compile ``source`` into a shared library, cached by its hash; load it."""
    digest = hashlib.sha256(source.encode()).hexdigest()[:20]
    root = Path(os.environ.get("SAFE_NAV_CACHE", Path(tempfile.gettempdir()) / "safe_nav_kernels"))
    root.mkdir(parents=True, exist_ok=True)
    lib = root / f"backup_{digest}.so"
    if not lib.exists():
        src = root / f"backup_{digest}.c"
        src.write_text(source)
        tmp = root / f"backup_{digest}.{os.getpid()}.so"  # compile aside, then rename: safe under parallel builds
        cmd = [_compiler(), "-O2", "-shared", "-fPIC", "-o", str(tmp), str(src), "-lm"]
        try:
            subprocess.run(cmd, check=True, capture_output=True, timeout=120)
        except (OSError, subprocess.SubprocessError) as exc:
            detail = getattr(exc, "stderr", b"") or b""
            raise NativeUnavailableError(f"C compile failed: {exc} {detail.decode(errors='replace')[:500]}") from exc
        os.replace(tmp, lib)
    return ctypes.CDLL(str(lib))


_I, _D, _P = ctypes.c_int, ctypes.c_double, ctypes.c_void_p


class RolloutKernel:
    """The compiled backup rollout of one system and backup set (see the module docstring).

    All methods take and return float64 C-contiguous numpy arrays over a batch ``B``.
    """

    def __init__(self, lib: ctypes.CDLL, nx: int, nu: int, nc: int, nt: int) -> None:
        self.nx, self.nu, self.nc, self.nt = nx, nu, nc, nt
        self._cond, self._grad, self._low = lib.conditions, lib.gradients, lib.lowest
        self._euler, self._backup, self._verify = lib.euler, lib.backup, lib.verify
        self._cond.argtypes = [_I, _P, _I, _I, _D, _D, _I, _P, _P, _P, _P]
        self._grad.argtypes = [_I, _P, _I, _I, _D, _I, _P, _P]
        self._low.argtypes = [_I, _P, _I, _D, _P]
        self._euler.argtypes = [_I, _P, _P, _D, _P]
        self._backup.argtypes = [_I, _P, _P]
        self._verify.argtypes = [_I, _P, _P, _D, _I, _D, _P]
        self._rcond, self._rlow, self._rverify = lib.robust_conditions, lib.robust_lowest, lib.robust_verify
        self._rcond.argtypes = [_I, _P, _I, _I, _D, _D, _I, _I, _P, _D, _P, _P, _P, _P, _P]
        self._rlow.argtypes = [_I, _P, _I, _D, _I, _P, _D, _D, _P]
        self._rverify.argtypes = [_I, _P, _P, _D, _I, _D, _I, _P, _D, _P]
        fns = (self._cond, self._grad, self._low, self._euler, self._backup, self._verify)
        for fn in (*fns, self._rcond, self._rlow, self._rverify):
            fn.restype = None

    def conditions(
        self, x: np.ndarray, steps: int, every: int, margin: float, alpha: float, m: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``x (B, nx)`` -> ``h (B, m)``, ``a (B, m)``, ``b (B, m, nu)``."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        n = x.shape[0]
        h, a, b, work = np.empty((n, m)), np.empty((n, m)), np.empty((n, m, self.nu)), np.empty((m, self.nx))
        self._cond(
            n,
            x.ctypes.data,
            steps,
            every,
            margin,
            alpha,
            m,
            h.ctypes.data,
            a.ctypes.data,
            b.ctypes.data,
            work.ctypes.data,
        )
        return h, a, b

    def gradients(self, x: np.ndarray, steps: int, every: int, margin: float, m: int) -> tuple[np.ndarray, np.ndarray]:
        """``x (B, nx)`` -> ``h (B, m)``, ``dh/dx (B, m, nx)``."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        n = x.shape[0]
        h, dh = np.empty((n, m)), np.empty((n, m, self.nx))
        self._grad(n, x.ctypes.data, steps, every, margin, m, h.ctypes.data, dh.ctypes.data)
        return h, dh

    def lowest(self, x: np.ndarray, steps: int, margin: float) -> np.ndarray:
        """``x (B, nx)`` -> the lowest ``l(x_k) - margin`` (k = 0..steps) and ``h_S(x_steps) - margin``, ``(B,)``."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        out = np.empty(x.shape[0])
        self._low(x.shape[0], x.ctypes.data, steps, margin, out.ctypes.data)
        return out

    def euler(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """``x (B, nx)``, ``u (B, nu)`` -> ``x + dt (f(x) + g(x) u)`` ``(B, nx)``."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        y = np.empty_like(x)
        self._euler(x.shape[0], x.ctypes.data, u.ctypes.data, dt, y.ctypes.data)
        return y

    def verify(self, x: np.ndarray, u: np.ndarray, dt: float, steps: int, margin: float) -> np.ndarray:
        """``x (B, nx)``, ``u (B, nu)`` -> :meth:`lowest` of :meth:`euler`'s states ``(B,)``, in one call."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        out = np.empty(x.shape[0])
        self._verify(x.shape[0], x.ctypes.data, u.ctypes.data, dt, steps, margin, out.ctypes.data)
        return out

    # --- the disturbed rollout (only with a disturbance; D (nx, nd) is passed per call) ------------------------
    def robust_conditions(
        self,
        x: np.ndarray,
        steps: int,
        every: int,
        margin: float,
        alpha: float,
        m: int,
        matrix: np.ndarray,
        dt: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``x (B, nx)`` -> :meth:`conditions`' ``h, a, b``, per row ``grad h^T D (B, m, nd)`` and the drift ``(B, m)``.

        The drift is the first-order worst-case change of the row's value per unit of ``||d||``
        along the disturbed backup rollout, ``dt sum_i ||grad l(x_k)^T Phi(k, i) D||``
        (:mod:`wrappers.cbf.backup`).
        """
        x = np.ascontiguousarray(x, dtype=np.float64)
        mat = np.ascontiguousarray(matrix, dtype=np.float64)
        n, nd = x.shape[0], mat.shape[1]
        h, a, b = np.empty((n, m)), np.empty((n, m)), np.empty((n, m, self.nu))
        p, w = np.empty((n, m, nd)), np.empty((n, m))
        self._rcond(
            n, x.ctypes.data, steps, every, margin, alpha, m, nd, mat.ctypes.data, dt,
            h.ctypes.data, a.ctypes.data, b.ctypes.data, p.ctypes.data, w.ctypes.data,
        )  # fmt: skip
        return h, a, b, p, w

    def robust_lowest(
        self, x: np.ndarray, steps: int, margin: float, matrix: np.ndarray, dt: float, bound: float
    ) -> np.ndarray:
        """:meth:`lowest` with every value lowered by ``bound`` times its first-order drift ``(B,)``."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        mat = np.ascontiguousarray(matrix, dtype=np.float64)
        out = np.empty(x.shape[0])
        self._rlow(x.shape[0], x.ctypes.data, steps, margin, mat.shape[1], mat.ctypes.data, dt, bound, out.ctypes.data)
        return out

    def robust_verify(
        self, x: np.ndarray, u: np.ndarray, dt: float, steps: int, margin: float, matrix: np.ndarray, bound: float
    ) -> np.ndarray:
        """:meth:`verify` with the next state off by up to ``dt bound`` along ``D`` (drift from ``x_0`` on) ``(B,)``."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        mat = np.ascontiguousarray(matrix, dtype=np.float64)
        out = np.empty(x.shape[0])
        self._rverify(
            x.shape[0], x.ctypes.data, u.ctypes.data, dt, steps, margin, mat.shape[1], mat.ctypes.data, bound,
            out.ctypes.data,
        )  # fmt: skip
        return out

    def backup(self, x: np.ndarray) -> np.ndarray:
        """``x (B, nx)`` -> ``pi_b(x) (B, nu)``."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.empty((x.shape[0], self.nu))
        self._backup(x.shape[0], x.ctypes.data, u.ctypes.data)
        return u


def build_kernel(
    f: Callable[[Tensor], Tensor],
    g: Callable[[Tensor], Tensor],
    controller: Callable[[Tensor], Tensor],
    safety: Callable[[Tensor], Tensor],
    terminal: Callable[[Tensor], Tensor],
    nx: int,
    nu: int,
    nc: int,
    nt: int,
    dt: float,
) -> RolloutKernel:
    """Trace, differentiate, print and compile the rollout of ``controller`` on ``x_dot = f + g u``.

    Raises:
        NativeUnavailableError: no compiler, a function SymPy cannot take, or a failed compile.
    """
    xs = list(sp.symbols(f"x0:{nx}", real=True))
    try:
        fx = _trace(f, xs, nx)
        gx = _trace(g, xs, nx * nu)
        ux = _trace(controller, xs, nu)
        lx = _trace(safety, xs, nc)
        tx = _trace(terminal, xs, nt)
    except UnsupportedGraphError as exc:
        raise NativeUnavailableError(str(exc)) from exc
    step = [xs[i] + dt * (fx[i] + sp.Add(*(gx[i * nu + q] * ux[q] for q in range(nu)))) for i in range(nx)]
    try:
        source = _C_TEMPLATE.format(
            nx=nx,
            nu=nu,
            nc=nc,
            nt=nt,
            step=_body([("y", step), ("D", _jacobian(step, xs))], xs),
            step_value=_body([("y", step)], xs),
            safety_value=_body([("l", lx)], xs),
            terminal_value=_body([("t", tx)], xs),
            safety=_body([("l", lx), ("dl", _jacobian(lx, xs))], xs),
            terminal=_body([("t", tx), ("dt", _jacobian(tx, xs))], xs),
            fg=_body([("f", fx), ("g", gx)], xs),
            controller=_body([("u", ux)], xs),
        )
    except Exception as exc:  # SymPy's printers and differentiation fail in many ways on odd expressions
        raise NativeUnavailableError(f"C generation failed: {type(exc).__name__}: {exc}") from exc
    return RolloutKernel(_compile(source), nx, nu, nc, nt)
