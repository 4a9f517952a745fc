"""The C source of the compiled backup rollout (:mod:`wrappers.cbf.native` fills it in and compiles it).

A ``str.format`` template: ``{nx}``, ``{nu}``, ``{nc}``, ``{nt}`` and the bodies of the per-step maps
(``{step}``, ``{safety}``, ...) that :func:`wrappers.cbf.native.build_kernel` prints from SymPy; literal
braces are doubled. The nominal entries (``conditions``, ``gradients``, ``lowest``, ``euler``,
``verify``, ``backup``) and the disturbed ones (``robust_conditions``, ``robust_lowest``,
``robust_verify``: :mod:`wrappers.cbf.backup_drift`) share the per-step maps but not their loops, so
the nominal filter runs exactly the code it ran before the robust entries existed.
"""

from __future__ import annotations

__all__ = ["C_TEMPLATE"]

C_TEMPLATE = r"""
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
