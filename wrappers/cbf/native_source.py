"""The C source of the compiled backup rollout (:mod:`wrappers.cbf.native` fills it in and compiles it).

A ``str.format`` template: ``{nx}``, ``{nu}``, ``{nc}``, ``{nt}`` and the bodies of the per-step maps
that :func:`wrappers.cbf.native.build_kernel` prints from SymPy: the closed-loop backup step
``F_b(x) = F(x, pi_b(x))`` with its Jacobian (``{step}``) and without (``{step_value}``), the model's
step under a given input (``{plant}``) and with its input Jacobian (``{plant_input}``), the
constraints, the backup set, ``f`` and ``g`` and the backup controller; literal braces are doubled.

One core, :c:func:`rows_one`, rolls the backup out from a state and returns the sampled rows'
values, their directional sensitivities along given columns (``V_{k+1} = DF(x_k) V_k``) and,
when asked, their drift under a disturbance (:mod:`wrappers.cbf.backup_drift`). Every condition
entry is that core with other start columns: the continuous conditions ``[f g]`` (``[f g D]``
robust), the discrete ones ``dF/du`` at the state the reference input leads to, the gradients
the identity.
"""

from __future__ import annotations

__all__ = ["C_TEMPLATE", "EULER_PLANT"]

#: The ``{plant}`` body of an explicit Euler model of ``f, g``: ``y = x + dt (f(x) + g(x) u)``.
EULER_PLANT = r"""    double f[NX], g[NX * NU];
    int i, q;
    drift_input(x, f, g);
    for (i = 0; i < NX; i++) {
        double s = f[i];
        for (q = 0; q < NU; q++) s += g[i * NU + q] * u[q];
        y[i] = x[i] + dt * s;
    }"""

C_TEMPLATE = r"""
#include <math.h>
#include <stdlib.h>
#define NX {nx}
#define NU {nu}
#define NC {nc}
#define NT {nt}

/* The closed-loop backup step y = F(x, pi_b(x)) and its Jacobian D (NX, NX). */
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
/* The continuous-time f (NX) and g (NX, NU) of the model (zeros for a model given only as a step). */
static void drift_input(const double* x, double* f, double* g) {{
{fg}
}}
/* The model's step under an input: y = F(x, u). */
static void plant_step(const double* x, const double* u, double dt, double* y) {{
{plant}
}}
/* The model's step and its input Jacobian Bu (NX, NU) = dF/du (x, u). */
static void plant_input(const double* x, const double* u, double* y, double* Bu) {{
{plant_input}
}}
static void controller(const double* x, double* u) {{
{controller}
}}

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

/* Rows row .. row + count - 1 of rows_one at rollout step k: the values v (count) less the tightening in h, their
   gradients dv (count, NX) along the nv columns of V (NX, nv) in S, and, when W is not NULL, each one's drift. */
static void put_rows(const double* v, const double* dv, int count, int k, const double* V, int nv, double tightening,
                     const double* DFs, int nd, const double* Dm, double dt, int init, int row,
                     double* h, double* S, double* W) {{
    int c, j, r;
    for (c = 0; c < count; c++, row++) {{
        h[row] = v[c] - tightening;
        for (j = 0; j < nv; j++) {{
            double acc = 0.0;
            for (r = 0; r < NX; r++) acc += dv[c * NX + r] * V[r * nv + j];
            S[row * nv + j] = acc;
        }}
        if (W) W[row] = drift(dv + c * NX, k, DFs, Dm, nd, dt, init);
    }}
}}

/* The core: the sampled rows of the backup rollout from x0 (k = every, 2 every, ... <= steps: every constraint;
   then the backup set at k = steps), m of them. h (m): the values less tightening; S (m, nv): dh/dx0 V0, the rows'
   sensitivities along the nv columns of V0 (NX, nv), by forward propagation V_(k+1) = DF(x_k) V_k; W (m), when
   not NULL: each row's drift per unit d (drift(), init as there), which keeps every DF in DFs (steps NX NX).
   V, Vn: NX nv scratch each. */
static void rows_one(const double* x0, const double* V0, int nv, int steps, int every, double tightening,
                     double* DFs, int nd, const double* Dm, double dt, int init,
                     double* V, double* Vn, double* h, double* S, double* W) {{
    double x[NX], y[NX], Dk[NX * NX], l[NC], dl[NC * NX], t[NT], dtm[NT * NX];
    int i, j, r, k, row = 0;
    for (i = 0; i < NX; i++) {{
        x[i] = x0[i];
        for (j = 0; j < nv; j++) V[i * nv + j] = V0[i * nv + j];
    }}
    for (k = 1; k <= steps; k++) {{
        double* D = DFs ? DFs + (k - 1) * NX * NX : Dk;
        step_map(x, y, D);
        for (i = 0; i < NX; i++) for (j = 0; j < nv; j++) {{
            double acc = 0.0;
            for (r = 0; r < NX; r++) acc += D[i * NX + r] * V[r * nv + j];
            Vn[i * nv + j] = acc;
        }}
        for (i = 0; i < NX * nv; i++) V[i] = Vn[i];
        for (i = 0; i < NX; i++) x[i] = y[i];
        if (k % every == 0) {{
            safety(x, l, dl);
            put_rows(l, dl, NC, k, V, nv, tightening, DFs, nd, Dm, dt, init, row, h, S, W);
            row += NC;
        }}
    }}
    terminal(x, t, dtm);
    put_rows(t, dtm, NT, steps, V, nv, tightening, DFs, nd, Dm, dt, init, row, h, S, W);
}}

/* Scratch of rows_one for nv columns and m rows: V, Vn (NX nv each), S (m nv), V0 (NX nv), DFs (steps NX NX). */
typedef struct {{ double *V, *Vn, *S, *V0, *DFs; }} Scratch;
static int scratch_new(Scratch* s, int nv, int m, int steps, int keep) {{
    size_t n = (size_t)(nv > 0 ? nv : 1);
    s->V = (double*)malloc(sizeof(double) * (3 * NX * n + (size_t)(m > 0 ? m : 1) * n));
    s->DFs = keep ? (double*)malloc(sizeof(double) * (size_t)(steps > 0 ? steps : 1) * NX * NX) : NULL;
    if (!s->V || (keep && !s->DFs)) {{ free(s->V); free(s->DFs); return 0; }}
    s->Vn = s->V + NX * n;
    s->V0 = s->Vn + NX * n;
    s->S = s->V0 + NX * n;
    return 1;
}}
static void scratch_free(Scratch* s) {{ free(s->V); free(s->DFs); }}

#define ND (1 + NU)
/* The continuous conditions a + b u >= 0 of B states (h_dot >= -alpha h along f + g u): h (B, m), a (B, m),
   b (B, m, NU); a = dh/dx0 . f(x0) + alpha h, b = dh/dx0 . g(x0). work: unused (kept for the ABI). */
void conditions(int B, const double* X, int steps, int every, double tightening, double alpha, int m,
                double* H, double* A, double* Bm, double* work) {{
    double f[NX], g[NX * NU];
    Scratch s;
    int n, i, q, row;
    (void)work;
    if (!scratch_new(&s, ND, m, steps, 0)) {{ for (n = 0; n < B * m; n++) H[n] = A[n] = NAN; return; }}
    for (n = 0; n < B; n++) {{
        const double* x0 = X + n * NX;
        double *h = H + n * m, *a = A + n * m, *b = Bm + n * m * NU;
        drift_input(x0, f, g);
        for (i = 0; i < NX; i++) {{
            s.V0[i * ND] = f[i];
            for (q = 0; q < NU; q++) s.V0[i * ND + 1 + q] = g[i * NU + q];
        }}
        rows_one(x0, s.V0, ND, steps, every, tightening, NULL, 0, NULL, 0.0, 0, s.V, s.Vn, h, s.S, NULL);
        for (row = 0; row < m; row++) {{
            a[row] = s.S[row * ND] + alpha * h[row];
            for (q = 0; q < NU; q++) b[row * NU + q] = s.S[row * ND + 1 + q];
        }}
    }}
    scratch_free(&s);
}}

/* The continuous conditions' nominal h, a, b of B states plus, per row, the projections P (m, nd) of dh/dx0 on
   D (extra start columns: V0 = [f g D]) and the drift W (m) of the row's value per unit d (init = 0). */
void robust_conditions(int B, const double* X, int steps, int every, double tightening, double alpha, int m, int nd,
                       const double* Dm, double dt, double* H, double* A, double* Bm, double* P, double* W) {{
    double f[NX], g[NX * NU];
    Scratch s;
    int n, i, q, row, nv = 1 + NU + nd;
    if (!scratch_new(&s, nv, m, steps, 1)) {{ for (n = 0; n < B * m; n++) H[n] = A[n] = NAN; return; }}
    for (n = 0; n < B; n++) {{
        const double* x0 = X + n * NX;
        double *h = H + n * m, *a = A + n * m, *b = Bm + n * m * NU, *p = P + n * m * nd;
        drift_input(x0, f, g);
        for (i = 0; i < NX; i++) {{
            s.V0[i * nv] = f[i];
            for (q = 0; q < NU; q++) s.V0[i * nv + 1 + q] = g[i * NU + q];
            for (q = 0; q < nd; q++) s.V0[i * nv + 1 + NU + q] = Dm[i * nd + q];
        }}
        rows_one(x0, s.V0, nv, steps, every, tightening, s.DFs, nd, Dm, dt, 0, s.V, s.Vn, h, s.S, W + n * m);
        for (row = 0; row < m; row++) {{
            a[row] = s.S[row * nv] + alpha * h[row];
            for (q = 0; q < NU; q++) b[row * NU + q] = s.S[row * nv + 1 + q];
            for (q = 0; q < nd; q++) p[row * nd + q] = s.S[row * nv + 1 + NU + q];
        }}
    }}
    scratch_free(&s);
}}

/* The discrete conditions h(F(x0, u)) >= (1 - gamma) h(x0) of B states, linearised in u at the reference U (B, NU):
   with x1 = F(x0, u_ref) and Bu = dF/du there, a = h(x1) - dh/dx1 Bu u_ref - (1 - gamma) h(x0), b = dh/dx1 Bu.
   With dmax > 0 every value is lowered by dmax times its drift along D (Dm (NX, nd)): h(x0)'s from its own
   rollout, h(x1)'s from the plant step x0 -> x1 on (init). H (B, m): h(x0) (lowered), A (B, m), Bm (B, m, NU). */
void discrete_conditions(int B, const double* X, const double* U, int steps, int every, double tightening,
                         double gamma, int m, int nd, const double* Dm, double dt, double dmax,
                         double* H, double* A, double* Bm) {{
    double x1[NX], Bu[NX * NU];
    Scratch s;
    double* w0 = NULL;
    int n, q, row, robust = dmax > 0.0 && nd > 0;
    if (!scratch_new(&s, NU, 2 * m, steps, robust)) {{ for (n = 0; n < B * m; n++) H[n] = A[n] = NAN; return; }}
    if (robust && !(w0 = (double*)malloc(sizeof(double) * 2 * (size_t)(m > 0 ? m : 1)))) {{
        scratch_free(&s);
        for (n = 0; n < B * m; n++) H[n] = A[n] = NAN;
        return;
    }}
    for (n = 0; n < B; n++) {{
        const double *x0 = X + n * NX, *u = U + n * NU;
        double *h0 = H + n * m, *a = A + n * m, *b = Bm + n * m * NU, *h1 = s.S + m * NU;
        double *W = robust ? w0 : NULL, *W1 = robust ? w0 + m : NULL;
        rows_one(x0, s.V0, 0, steps, every, tightening, s.DFs, nd, Dm, dt, 0, s.V, s.Vn, h0, s.S, W);
        plant_input(x0, u, x1, Bu);
        rows_one(x1, Bu, NU, steps, every, tightening, s.DFs, nd, Dm, dt, 1, s.V, s.Vn, h1, s.S, W1);
        for (row = 0; row < m; row++) {{
            double lin = 0.0;
            if (robust) {{ h0[row] -= dmax * W[row]; h1[row] -= dmax * W1[row]; }}
            for (q = 0; q < NU; q++) {{
                b[row * NU + q] = s.S[row * NU + q];
                lin += s.S[row * NU + q] * u[q];
            }}
            a[row] = h1[row] - lin - (1.0 - gamma) * h0[row];
        }}
    }}
    free(w0);
    scratch_free(&s);
}}

/* Barrier values and gradients of B states (for inspection and tests): H (B, m), DH (B, m, NX). */
void gradients(int B, const double* X, int steps, int every, double tightening, int m, double* H, double* DH) {{
    Scratch s;
    int n, i, j;
    if (!scratch_new(&s, NX, m, steps, 0)) {{ for (n = 0; n < B * m; n++) H[n] = NAN; return; }}
    for (i = 0; i < NX; i++) for (j = 0; j < NX; j++) s.V0[i * NX + j] = (i == j);
    for (n = 0; n < B; n++)
        rows_one(X + n * NX, s.V0, NX, steps, every, tightening, NULL, 0, NULL, 0.0, 0, s.V, s.Vn, H + n * m,
                 DH + n * m * NX, NULL);
    scratch_free(&s);
}}

/* Lowest of every l(x_k) - tightening, k = 0..steps, and of h_S(x_steps) - tightening, on the rollout from x0. */
static double lowest_one(const double* x0, int steps, double tightening) {{
    double x[NX], y[NX], l[NC], t[NT];
    double low = INFINITY;
    int i, k;
    for (i = 0; i < NX; i++) x[i] = x0[i];
    for (k = 0; k <= steps; k++) {{
        if (k > 0) {{ step_value(x, y); for (i = 0; i < NX; i++) x[i] = y[i]; }}
        safety_value(x, l);
        for (i = 0; i < NC; i++) low = (l[i] - tightening < low || isnan(l[i])) ? l[i] - tightening : low;
    }}
    terminal_value(x, t);
    for (i = 0; i < NT; i++) low = (t[i] - tightening < low || isnan(t[i])) ? t[i] - tightening : low;
    return low;
}}

/* lowest_one of B states: out (B,). */
void lowest(int B, const double* X, int steps, double tightening, double* out) {{
    int n;
    for (n = 0; n < B; n++) out[n] = lowest_one(X + n * NX, steps, tightening);
}}

/* The model's step of B states under inputs U (B, NU): Y (B, NX). */
void plant(int B, const double* X, const double* U, double dt, double* Y) {{
    int n;
    for (n = 0; n < B; n++) plant_step(X + n * NX, U + n * NU, dt, Y + n * NX);
}}

/* The verification of B inputs: lowest_one of the state each input U (B, NU) leads to, out (B,). */
void verify(int B, const double* X, const double* U, double dt, int steps, double tightening, double* out) {{
    double y[NX];
    int n;
    for (n = 0; n < B; n++) {{
        plant_step(X + n * NX, U + n * NU, dt, y);
        out[n] = lowest_one(y, steps, tightening);
    }}
}}

/* A planner's inputs U (H, NU) from x0 on the model: every predicted state x_1..x_H (Y, H x NX) and each one's
   lowest safety value l(x_k) - tightening (L, H); the gatekeeper's check of a plan (its states certified by lowest). */
void plan(const double* x0, const double* U, int H, double dt, double tightening, double* Y, double* L) {{
    double x[NX], l[NC];
    int i, k;
    for (i = 0; i < NX; i++) x[i] = x0[i];
    for (k = 0; k < H; k++) {{
        double lo = INFINITY;
        plant_step(x, U + k * NU, dt, Y + k * NX);
        safety_value(Y + k * NX, l);
        for (i = 0; i < NC; i++) {{
            double v = l[i] - tightening;
            if (!(v >= lo)) lo = v; /* NaN propagates as the lowest */
        }}
        L[k] = lo;
        for (i = 0; i < NX; i++) x[i] = Y[k * NX + i];
    }}
}}

/* lowest_one with every value lowered by dmax times its drift (init: the start itself is off, see drift()). */
static double robust_lowest_one(const double* x0, int steps, double tightening, int nd, const double* Dm, double dt,
                                double dmax, int init, double* DFs) {{
    double x[NX], y[NX], l[NC], dl[NC * NX], t[NT], dtm[NT * NX], v;
    double low = INFINITY;
    int i, k;
    for (i = 0; i < NX; i++) x[i] = x0[i];
    for (k = 0; k <= steps; k++) {{
        if (k > 0) {{ step_map(x, y, DFs + (k - 1) * NX * NX); for (i = 0; i < NX; i++) x[i] = y[i]; }}
        safety(x, l, dl);
        for (i = 0; i < NC; i++) {{
            v = l[i] - tightening - dmax * drift(dl + i * NX, k, DFs, Dm, nd, dt, init);
            low = (v < low || isnan(v)) ? v : low;
        }}
    }}
    terminal(x, t, dtm);
    for (i = 0; i < NT; i++) {{
        v = t[i] - tightening - dmax * drift(dtm + i * NX, steps, DFs, Dm, nd, dt, init);
        low = (v < low || isnan(v)) ? v : low;
    }}
    return low;
}}

/* robust_lowest_one of B states (init = 0): out (B,). */
void robust_lowest(int B, const double* X, int steps, double tightening, int nd, const double* Dm, double dt,
                   double dmax, double* out) {{
    int n;
    double* DFs = (double*)malloc(sizeof(double) * (size_t)(steps > 0 ? steps : 1) * NX * NX);
    if (!DFs) {{ for (n = 0; n < B; n++) out[n] = NAN; return; }}
    for (n = 0; n < B; n++) out[n] = robust_lowest_one(X + n * NX, steps, tightening, nd, Dm, dt, dmax, 0, DFs);
    free(DFs);
}}

/* The robust verification: robust_lowest_one (init = 1) of the model's next state under each input: out (B,). */
void robust_verify(int B, const double* X, const double* U, double dt, int steps, double tightening, int nd,
                   const double* Dm, double dmax, double* out) {{
    double y[NX];
    int n;
    double* DFs = (double*)malloc(sizeof(double) * (size_t)(steps > 0 ? steps : 1) * NX * NX);
    if (!DFs) {{ for (n = 0; n < B; n++) out[n] = NAN; return; }}
    for (n = 0; n < B; n++) {{
        plant_step(X + n * NX, U + n * NU, dt, y);
        out[n] = robust_lowest_one(y, steps, tightening, nd, Dm, dt, dmax, 1, DFs);
    }}
    free(DFs);
}}

/* The backup controller pi_b of B states: U (B, NU). */
void backup(int B, const double* X, double* U) {{
    int n;
    for (n = 0; n < B; n++) controller(X + n * NX, U + n * NU);
}}
"""
