"""The C source of the generated planner kernel (:mod:`agents.native_planner` fills it in and compiles it).

A ``str.format`` template: ``{nx}``, ``{nu}`` and the bodies of the per-stage maps that
:func:`agents.native_planner.build_planner_kernel` prints from SymPy (literal braces are doubled):

- ``{step_value}``, ``{step_jacobian}``: the task's step ``y = F(x, u)``, and with its Jacobians
  ``A = dF/dx (NX, NX)``, ``Bu = dF/du (NX, NU)``;
- ``{running_value}``, ``{running_gradient}``: the stage cost ``r(x, u)``, and with ``dr/dx``, ``dr/du``;
- ``{penalised_value}``, ``{penalised_gradient}``: the penalised function ``l(x)`` and ``dl/dx``;
- ``{terminal_value}``, ``{terminal_gradient}``: the terminal cost ``phi(x)`` and ``dphi/dx``.
- ``{backup_input}``: the task's backup controller ``u = pi(x)`` (NaN for a task without one).

Nothing model-specific is written here by hand. The fixed part is Problem 4's cost
(:func:`agents.planning.penalised_cost`, the same indexing and summation order)::

    C(x_0, U) = sum_{k<H} r(x_k, u_k) + lambda * sum_{k=1..H} max(0, delta - l(x_k)) + phi(x_H)

of a plan in the reparametrised variables ``U = mid + half * squash(Z)`` (``squash`` is
``tanh``, ``sin`` or the identity), its reverse-mode (adjoint) gradient w.r.t. ``Z``, and the
batched L-BFGS of :mod:`agents.lbfgs` step for step: the two-loop direction with the
steepest-descent fallback, the trial steps ``z + s_j d``, the Armijo test, the lowest accepted
trial (the first of equal values) or, backtracking, the first accepted one in the steps' order
(the later trials are not evaluated), the curvature pair stored only when ``s'y > 1e-10``, and the
stopping tests. The trials' values come first and the gradient only at the chosen trial (the
next lowest accepted trial if that gradient is not finite): the same choice as the torch
reference, which evaluates every trial's gradient. A trial's value is left as soon as it can no
longer be chosen (the penalty's terms, all ``>= 0``, are added last, so a partial value above the
trial's Armijo threshold or above the lowest accepted value so far bounds the full one from below;
the step chosen last is tried first), and the backup certificate tries the backup that won the
last certificate first: both only skip work, the plans are bit for bit those of evaluating
everything (DECISIONS.md#gmpc-native-trials). Every entry loops over a batch of rows in C.
"""

from __future__ import annotations

__all__ = ["CERTIFICATE_TEMPLATE", "PLANNER_TEMPLATE"]

#: The ``{prelude}`` of the filter-aware penalty (``penalty_on="backup"``): the task's backup certificate
#: ``max_b min(min_r l_r(x_0), ..., min_r l_r(x_steps), min_r h_S,r(x_steps)) - tightening_b`` over its backups
#: ``b`` (``x_{{k+1}} = F(x_k, pi_b(x_k))``, as ``TaskModel.backup_margin``), its value and its gradient by forward
#: propagation of ``d x_k / d x_0``, the gradient of the selected (lowest, then largest) term, as autograd's
#: through a min/max. ``{backups}`` holds, per backup ``i``, the generated ``closed_value_i``,
#: ``closed_jacobian_i``, ``rows_value_i`` / ``rows_gradient_i`` (the constraints) and ``set_value_i`` /
#: ``set_gradient_i`` (the backup set), then the table ``BACKUPS``. NaN propagates as in torch.
CERTIFICATE_TEMPLATE = r"""
#define NB {nb}
#define MAXROWS {maxrows}
typedef struct {{
    void (*closed_value)(const double*, double*);
    void (*closed_jacobian)(const double*, double*, double*);
    void (*rows_value)(const double*, double*);
    void (*rows_gradient)(const double*, double*, double*);
    void (*set_value)(const double*, double*);
    void (*set_gradient)(const double*, double*, double*);
    int nc, nt, steps;
    double tightening;
}} backup_t;
{backups}
/* torch.minimum of values: NaN wins. */
static int lower(double v, double low) {{ return isnan(v) ? !isnan(low) : (!isnan(low) && v < low); }}
/* Backup b's value v beats the best so far (backup bb's value best; bb < 0: none yet): the larger, NaN first, ties
   to the lower index: torch.max over the backups, whatever order they are evaluated in. */
static int beats(double v, int b, double best, int bb) {{
    if (bb < 0) return 1;
    if (isnan(best)) return isnan(v) && b < bb;
    if (isnan(v)) return 1;
    return v > best || (v == best && b < bb);
}}
/* Backup b whose running minimum (less its tightening) is low can no longer beat it (the minimum only falls). */
static int beaten(double low, int b, double best, int bb) {{
    return bb >= 0 && !isnan(low) && !isnan(best) && (low < best || (low == best && b > bb));
}}
/* The backup that won this thread's last certificate goes first: the next predicted state is near the last one,
   so it most often reaches delta at once (ending the search) or bounds the others early. Only the order. */
static _Thread_local int cert_hint = 0;

/* The certificate (stop != 0: only where the penalty max(0, delta - value) needs it). A backup whose running
   minimum falls to the best so far cannot win and is left; with stop, a best value reaching delta ends the search:
   the penalty is zero whatever the others give. */
static void cert_value_bounded(const double* x0, double delta, int stop, double* out) {{
    double x[NX], y[NX], v[MAXROWS], best = -INFINITY;
    int o, b, bb = -1, k, r, i, left;
    for (o = 0; o < NB; o++) {{
        const backup_t* s;
        double low;
        b = (cert_hint + o) % NB;
        s = &BACKUPS[b];
        for (i = 0; i < NX; i++) x[i] = x0[i];
        s->rows_value(x, v);
        low = v[0];
        for (r = 1; r < s->nc; r++) if (lower(v[r], low)) low = v[r];
        left = stop && beaten(low - s->tightening, b, best, bb);
        for (k = 0; k < s->steps && !left; k++) {{
            s->closed_value(x, y);
            for (i = 0; i < NX; i++) x[i] = y[i];
            s->rows_value(x, v);
            for (r = 0; r < s->nc; r++) if (lower(v[r], low)) low = v[r];
            left = stop && beaten(low - s->tightening, b, best, bb);
        }}
        if (left) continue;
        s->set_value(x, v);
        for (r = 0; r < s->nt; r++) if (lower(v[r], low)) low = v[r];
        low -= s->tightening;
        if (beats(low, b, best, bb)) {{
            best = low;
            bb = b;
        }}
        if (stop && best >= delta) break;
    }}
    cert_hint = bb;
    out[0] = best;
}}
static void cert_value(const double* x0, double* out) {{ cert_value_bounded(x0, 0.0, 0, out); }}

static void cert_gradient_bounded(const double* x0, double delta, int stop, double* out, double* grad) {{
    double x[NX], y[NX], D[NX * NX], P[NX * NX], Q[NX * NX], v[MAXROWS], dv[MAXROWS * NX], g[NX];
    double best = -INFINITY;
    int o, b, bb = -1, k, r, i, j, c, left;
    for (o = 0; o < NB; o++) {{
        const backup_t* s;
        double low;
        int sel = 0;
        b = (cert_hint + o) % NB;
        s = &BACKUPS[b];
        for (i = 0; i < NX; i++) x[i] = x0[i];
        for (i = 0; i < NX * NX; i++) P[i] = 0.0;
        for (i = 0; i < NX; i++) P[i * NX + i] = 1.0;
        s->rows_gradient(x, v, dv);
        low = v[0];
        for (r = 1; r < s->nc; r++) if (lower(v[r], low)) {{ low = v[r]; sel = r; }}
        for (j = 0; j < NX; j++) g[j] = dv[sel * NX + j];
        left = stop && beaten(low - s->tightening, b, best, bb);
        for (k = 0; k < s->steps && !left; k++) {{
            s->closed_jacobian(x, y, D);
            for (i = 0; i < NX; i++) x[i] = y[i];
            for (i = 0; i < NX; i++) for (j = 0; j < NX; j++) {{
                double acc = 0.0;
                for (c = 0; c < NX; c++) acc += D[i * NX + c] * P[c * NX + j];
                Q[i * NX + j] = acc;
            }}
            for (i = 0; i < NX * NX; i++) P[i] = Q[i];
            s->rows_gradient(x, v, dv);
            for (r = 0; r < s->nc; r++) if (lower(v[r], low)) {{
                low = v[r];
                for (j = 0; j < NX; j++) {{
                    double acc = 0.0;
                    for (c = 0; c < NX; c++) acc += dv[r * NX + c] * P[c * NX + j];
                    g[j] = acc;
                }}
            }}
            left = stop && beaten(low - s->tightening, b, best, bb);
        }}
        if (left) continue;
        s->set_gradient(x, v, dv);
        for (r = 0; r < s->nt; r++) if (lower(v[r], low)) {{
            low = v[r];
            for (j = 0; j < NX; j++) {{
                double acc = 0.0;
                for (c = 0; c < NX; c++) acc += dv[r * NX + c] * P[c * NX + j];
                g[j] = acc;
            }}
        }}
        low -= s->tightening;
        if (beats(low, b, best, bb)) {{
            best = low;
            bb = b;
            for (j = 0; j < NX; j++) grad[j] = g[j];
        }}
        if (stop && best >= delta) break;
    }}
    cert_hint = bb;
    out[0] = best;
}}
static void cert_gradient(const double* x0, double* out, double* grad) {{
    cert_gradient_bounded(x0, 0.0, 0, out, grad);
}}
#define PENALTY_VALUE(x, delta, l) cert_value_bounded(x, delta, 1, l)
#define PENALTY_GRADIENT(x, delta, l, lx) cert_gradient_bounded(x, delta, 1, l, lx)
"""

PLANNER_TEMPLATE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>
#define NX {nx}
#define NU {nu}
{prelude}

static void step_value(const double* x, const double* u, double* y) {{
{step_value}
}}
static void step_jacobian(const double* x, const double* u, double* y, double* A, double* Bu) {{
{step_jacobian}
}}
static void running_value(const double* x, const double* u, double* r) {{
{running_value}
}}
static void running_gradient(const double* x, const double* u, double* r, double* rx, double* ru) {{
{running_gradient}
}}
static void penalised_value(const double* x, double* l) {{
{penalised_value}
}}
static void penalised_gradient(const double* x, double* l, double* lx) {{
{penalised_gradient}
}}
static void terminal_value(const double* x, double* t) {{
{terminal_value}
}}
static void terminal_gradient(const double* x, double* t, double* tx) {{
{terminal_gradient}
}}
static void backup_input_value(const double* x, double* u) {{
{backup_input}
}}
/* The penalised function where the penalty needs it: exact below delta, else any value >= delta. */
#ifndef PENALTY_VALUE
#define PENALTY_VALUE(x, delta, l) penalised_value(x, l)
#define PENALTY_GRADIENT(x, delta, l, lx) penalised_gradient(x, l, lx)
#endif

/* The problem's constants: horizon, penalty, box and reparametrisation (0 tanh, 1 sin, 2 identity), and the
   reparametrisation's slope per input (NULL: 1 for every input). */
typedef struct {{
    int H, reparam;
    double weight, delta;
    const double* mid;
    const double* half;
    const double* slope;
}} problem_t;

/* u = mid + half squash(slope z) for one stage; du = d u / d z (the torch backward's own formula). */
static void to_input(const problem_t* p, const double* z, double* u, double* du) {{
    int q;
    for (q = 0; q < NU; q++) {{
        if (p->reparam == 0) {{
            double y = tanh(p->slope ? p->slope[q] * z[q] : z[q]);
            u[q] = p->mid[q] + p->half[q] * y;
            if (du) du[q] = p->slope ? p->half[q] * (1.0 - y * y) * p->slope[q] : p->half[q] * (1.0 - y * y);
        }} else if (p->reparam == 1) {{
            double a = p->slope ? p->slope[q] * z[q] : z[q];
            u[q] = p->mid[q] + p->half[q] * sin(a);
            if (du) du[q] = p->slope ? p->half[q] * cos(a) * p->slope[q] : p->half[q] * cos(a);
        }} else {{
            u[q] = z[q];
            if (du) du[q] = 1.0;
        }}
    }}
}}

/* Problem 4's cost of one plan z (H NU) from x0 (NX): values only. X: (H + 1) NX doubles of scratch.

   The penalty's terms are >= 0 and are added last, in the order of plan_gradient's sum, so the partial value
   running + weight * penalty_k + t (rounding is monotone) never exceeds the full one: once it is above bound the
   plan is left, *exact = 0 and the partial value (> bound) is returned; else *exact = 1 and the value is bit for
   bit the full one. bound = INFINITY evaluates every plan. */
static double plan_value(const problem_t* p, const double* x0, const double* z, double bound, double* X,
                         int* exact) {{
    double u[NU], r, l, t, running = 0.0, penalty = 0.0, value;
    int k, i;
    for (i = 0; i < NX; i++) X[i] = x0[i];
    for (k = 0; k < p->H; k++) {{
        to_input(p, z + k * NU, u, NULL);
        running_value(X + k * NX, u, &r);
        running += r;
        step_value(X + k * NX, u, X + (k + 1) * NX);
    }}
    terminal_value(X + p->H * NX, &t);
    *exact = 1;
    for (k = 0; k < p->H; k++) {{
        PENALTY_VALUE(X + (k + 1) * NX, p->delta, &l);
        if (p->delta - l > 0.0) penalty += p->delta - l;
        else if (!(p->delta - l <= 0.0)) penalty += p->delta - l;  /* NaN propagates as in torch.relu */
        value = running + p->weight * penalty + t;
        if (value > bound && k + 1 < p->H) {{
            *exact = 0;
            return value;
        }}
    }}
    return running + p->weight * penalty + t;
}}

/* The cost of one plan and its gradient g (H NU) w.r.t. z by the adjoint recursion. work: plan_work(H) doubles. */
#define PLAN_WORK(H) ((H) * (NX * NX + NX * NU + 3 * NX + 2 * NU) + NX)
static double plan_gradient(const problem_t* p, const double* x0, const double* z, double* g, double* work) {{
    const int H = p->H;
    double* X = work;                   /* (H + 1) NX */
    double* A = X + (H + 1) * NX;       /* H NX NX */
    double* B = A + H * NX * NX;        /* H NX NU */
    double* RX = B + H * NX * NU;       /* H NX */
    double* RU = RX + H * NX;           /* H NU */
    double* DU = RU + H * NU;           /* H NU */
    double* LX = DU + H * NU;           /* H NX: the penalty's gradient at x_1 .. x_H (zero where inactive) */
    double lam[NX], nlam[NX], u[NU], r, l, t, tx[NX], running = 0.0, penalty = 0.0;
    int k, i, j, q;
    for (i = 0; i < NX; i++) X[i] = x0[i];
    for (k = 0; k < H; k++) {{
        double* x = X + k * NX;
        to_input(p, z + k * NU, u, DU + k * NU);
        running_gradient(x, u, &r, RX + k * NX, RU + k * NU);
        running += r;
        step_jacobian(x, u, X + (k + 1) * NX, A + k * NX * NX, B + k * NX * NU);
        PENALTY_GRADIENT(X + (k + 1) * NX, p->delta, &l, LX + k * NX);
        if (p->delta - l > 0.0) {{
            penalty += p->delta - l;
            for (i = 0; i < NX; i++) LX[k * NX + i] *= -p->weight;
        }} else {{
            if (!(p->delta - l <= 0.0)) penalty += p->delta - l;
            for (i = 0; i < NX; i++) LX[k * NX + i] = 0.0;
        }}
    }}
    terminal_gradient(X + H * NX, &t, tx);
    for (i = 0; i < NX; i++) lam[i] = tx[i] + LX[(H - 1) * NX + i];
    for (k = H - 1; k >= 0; k--) {{
        const double* Ak = A + k * NX * NX;
        const double* Bk = B + k * NX * NU;
        for (q = 0; q < NU; q++) {{
            double acc = RU[k * NU + q];
            for (i = 0; i < NX; i++) acc += Bk[i * NU + q] * lam[i];
            g[k * NU + q] = acc * DU[k * NU + q];
        }}
        for (j = 0; j < NX; j++) {{
            double acc = RX[k * NX + j];
            for (i = 0; i < NX; i++) acc += Ak[i * NX + j] * lam[i];
            if (k > 0) acc += LX[(k - 1) * NX + j];
            nlam[j] = acc;
        }}
        for (j = 0; j < NX; j++) lam[j] = nlam[j];
    }}
    return running + p->weight * penalty + t;
}}

/* Values of m plans per row: x0 (n, NX), U (n, m, H NU) in the problem's variables -> out (n, m). */
int values(int n, const double* x0, int m, const double* U, int H, int reparam, double weight, double delta,
            const double* mid, const double* half, double* out) {{
    problem_t p = {{H, reparam, weight, delta, mid, half, NULL}};
    double* X = malloc(sizeof(double) * (size_t)(H + 1) * NX);
    int b, j, exact;
    if (!X) return -1;
    for (b = 0; b < n; b++)
        for (j = 0; j < m; j++)
            out[b * m + j] = plan_value(&p, x0 + b * NX, U + ((size_t)b * m + j) * H * NU, INFINITY, X, &exact);
    free(X);
    return 0;
}}

/* Value and gradient of one plan per row: x0 (n, NX), z (n, H NU) -> f (n), g (n, H NU). 0, or -1 (no memory). */
int value_gradient(int n, const double* x0, const double* z, int H, int reparam, double weight, double delta,
                   const double* mid, const double* half, const double* slope, double* f, double* g) {{
    problem_t p = {{H, reparam, weight, delta, mid, half, slope}};
    double* work = malloc(sizeof(double) * PLAN_WORK(H));
    int b;
    if (!work) return -1;
    for (b = 0; b < n; b++) f[b] = plan_gradient(&p, x0 + b * NX, z + (size_t)b * H * NU, g + (size_t)b * H * NU, work);
    free(work);
    return 0;
}}

/* The task's backup controller rolled out from each x0 (n, NX) for H task steps -> U (n, H NU), each input
   clipped into [low, high] as torch.minimum(torch.maximum(u, low), high) (NaN stays NaN): agents.planning.backup_plan.
   A kernel without a backup controller gives NaN. */
void backup_plan(int n, const double* x0, int H, const double* low, const double* high, double* U) {{
    double x[NX], y[NX], u[NU];
    int b, k, i, q;
    for (b = 0; b < n; b++) {{
        for (i = 0; i < NX; i++) x[i] = x0[(size_t)b * NX + i];
        for (k = 0; k < H; k++) {{
            double* out = U + ((size_t)b * H + k) * NU;
            backup_input_value(x, u);
            for (q = 0; q < NU; q++) {{
                double v = u[q];
                if (!isnan(v)) {{
                    if (v < low[q]) v = low[q];
                    if (v > high[q]) v = high[q];
                }}
                out[q] = v;
            }}
            step_value(x, out, y);
            for (i = 0; i < NX; i++) x[i] = y[i];
        }}
    }}
}}

/* Every generated map at one point (the build's check against torch). */
void stage(const double* x, const double* u, double* y, double* A, double* Bu, double* yv, double* r, double* rx,
           double* ru, double* rv, double* l, double* lx, double* lv, double* t, double* tx, double* tv) {{
    step_jacobian(x, u, y, A, Bu);
    step_value(x, u, yv);
    running_gradient(x, u, r, rx, ru);
    running_value(x, u, rv);
    penalised_gradient(x, l, lx);
    penalised_value(x, lv);
    terminal_gradient(x, t, tx);
    terminal_value(x, tv);
}}

static int finite_all(const double* v, int n) {{
    int i;
    for (i = 0; i < n; i++) if (!isfinite(v[i])) return 0;
    return 1;
}}
static double dot(const double* a, const double* b, int n) {{
    double s = 0.0;
    int i;
    for (i = 0; i < n; i++) s += a[i] * b[i];
    return s;
}}
static double max_abs(const double* a, int n) {{
    double s = 0.0;
    int i;
    for (i = 0; i < n; i++) if (fabs(a[i]) > s) s = fabs(a[i]);
    return s;  /* only of finite vectors here */
}}

/* The batched L-BFGS of agents/lbfgs.py on each row (rows independent; a done row stops).

   x0 (n, NX), z0 (n, H NU) the starts; budget iterations at most; memory m; steps (ns) the trial step sizes;
   take_first: 0 the lowest accepted trial, 1 the first accepted one in the order of steps (backtracking: the trials
   after it are not evaluated); slope (NU) the reparametrisation's slope per input, or NULL (1).
   Out: z (n, H NU), f (n), iterations (n) (accepted iterations), loops (n) (the iteration in which the row
   became done, 0 if at the start: the torch loop runs max(loops) iterations), failed (n) (the start's value or
   gradient was not finite). Returns 0, or -1 (no memory). */
int solve(int n, const double* x0, const double* z0, int H, int reparam, double weight, double delta,
          const double* mid, const double* half, const double* slope, int budget, int m, int ns, const double* steps,
          int take_first, double c1, double tol_grad, double tol_change, double* zout, double* fout,
          long long* iterations, long long* loops, long long* failed) {{
    problem_t p = {{H, reparam, weight, delta, mid, half, slope}};
    const int N = H * NU;
    size_t scratch = (size_t)PLAN_WORK(H) + (size_t)N * (2 * m + 6 + ns) + 3 * (size_t)m + 3 * (size_t)ns;
    double* mem = malloc(sizeof(double) * scratch);
    int b;
    if (!mem) return -1;
    for (b = 0; b < n; b++) {{
        double* work = mem;
        double* S = work + PLAN_WORK(H);  /* m N, newest last */
        double* Y = S + (size_t)m * N;
        double* g = Y + (size_t)m * N;
        double* q = g + N;
        double* d = q + N;
        double* gn = d + N;
        double* zn = gn + N;
        double* sv = zn + N;              /* N: s, then y */
        double* trials = sv + N;          /* ns N */
        double* rho = trials + (size_t)ns * N;
        double* alpha = rho + m;
        double* ft = alpha + m;           /* ns */
        double* ok = ft + ns;             /* ns: 1 Armijo and usable */
        double* z = zout + (size_t)b * N;
        const double* x = x0 + b * NX;
        double* pending = ok + ns;        /* ns: 1 left early, possibly accepted; ft holds a lower bound */
        double f, gamma = 1.0;
        int done, it, i, j, s, first = 0;
        memcpy(z, z0 + (size_t)b * N, sizeof(double) * N);
        memset(S, 0, sizeof(double) * 2 * (size_t)m * N);
        for (i = 0; i < m; i++) rho[i] = 0.0;
        f = plan_gradient(&p, x, z, g, work);
        failed[b] = !isfinite(f) || !finite_all(g, N);
        done = failed[b] || max_abs(g, N) <= tol_grad;
        iterations[b] = 0;
        loops[b] = 0;
        for (it = 0; it < budget && !done; it++) {{
            double gnorm, gamma_sd, gd, fnew = 0.0, sy, yy, scale, low;
            int best = -1, accepted, o;
            loops[b] = it + 1;
            /* the two-loop recursion, every slot (unused ones are zero), newest last */
            memcpy(q, g, sizeof(double) * N);
            for (i = m - 1; i >= 0; i--) {{
                double a = rho[i] * dot(S + (size_t)i * N, q, N);
                for (j = 0; j < N; j++) q[j] = q[j] - a * Y[(size_t)i * N + j];
                alpha[i] = a;
            }}
            gnorm = sqrt(dot(g, g, N));
            gamma_sd = 1.0 / (gnorm > 1.0 ? gnorm : 1.0);
            scale = rho[m - 1] > 0.0 ? gamma : gamma_sd;
            for (j = 0; j < N; j++) q[j] = scale * q[j];
            for (i = 0; i < m; i++) {{
                double bb = rho[i] * dot(Y + (size_t)i * N, q, N);
                for (j = 0; j < N; j++) q[j] = q[j] + S[(size_t)i * N + j] * (alpha[i] - bb);
            }}
            for (j = 0; j < N; j++) d[j] = -q[j];
            gd = dot(g, d, N);
            if (!(gd < 0.0)) {{
                for (j = 0; j < N; j++) d[j] = -gamma_sd * g[j];
                gd = -gamma_sd * gnorm * gnorm;
            }}
            if (take_first) {{
                /* Backtracking: the trials in their order, each left at its Armijo threshold; the first accepted one
                   whose gradient is finite is taken, the ones after it are never evaluated. The first trial, most
                   often the one taken, gets its value and gradient in one pass. */
                for (s = 0; s < ns && best < 0; s++) {{
                    double threshold = f + c1 * steps[s] * gd;
                    int exact;
                    double* zt = trials + (size_t)s * N;
                    for (j = 0; j < N; j++) zt[j] = z[j] + steps[s] * d[j];
                    if (s == 0) {{
                        ft[s] = plan_gradient(&p, x, zt, gn, work);
                        if (isfinite(ft[s]) && ft[s] <= threshold && finite_all(gn, N)) {{
                            memcpy(zn, zt, sizeof(double) * N);
                            best = s;
                        }}
                        continue;
                    }}
                    ft[s] = plan_value(&p, x, zt, threshold, work, &exact);
                    if (!(exact && isfinite(ft[s]) && ft[s] <= threshold)) continue;
                    memcpy(zn, zt, sizeof(double) * N);
                    (void)plan_gradient(&p, x, zn, gn, work);
                    if (finite_all(gn, N)) best = s;
                }}
            }} else {{
                /* The trials' values, then the gradient of the lowest accepted one. The step chosen last goes
                   first: a trial is left as soon as its partial value is above its Armijo threshold (not accepted)
                   or above the lowest accepted value so far (not chosen; kept pending, with that partial value as
                   its lower bound, in case the chosen one's gradient is not finite). The choice is the one of
                   evaluating every trial in full. */
                low = INFINITY;
                for (o = 0; o < ns; o++) {{
                    double* zt;
                    double threshold;
                    int exact;
                    s = o == 0 ? first : (o <= first ? o - 1 : o);
                    zt = trials + (size_t)s * N;
                    threshold = f + c1 * steps[s] * gd;
                    for (j = 0; j < N; j++) zt[j] = z[j] + steps[s] * d[j];
                    ft[s] = plan_value(&p, x, zt, threshold < low ? threshold : low, work, &exact);
                    ok[s] = exact && isfinite(ft[s]) && ft[s] <= threshold;
                    pending[s] = !exact && ft[s] <= threshold;
                    if (ok[s] != 0.0 && ft[s] < low) low = ft[s];
                }}
                for (;;) {{
                    int pick = -1;
                    best = -1;
                    for (s = 0; s < ns; s++) if (ok[s] != 0.0 && (best < 0 || ft[s] < ft[best])) best = s;
                    for (s = 0; s < ns && pick < 0; s++)
                        if (pending[s] != 0.0 && (best < 0 || ft[s] <= ft[best])) pick = s;
                    if (pick >= 0) {{  /* a pending trial could come first now: its full value, then choose again */
                        int exact;
                        ft[pick] = plan_value(&p, x, trials + (size_t)pick * N, INFINITY, work, &exact);
                        ok[pick] = isfinite(ft[pick]) && ft[pick] <= f + c1 * steps[pick] * gd;
                        pending[pick] = 0.0;
                        continue;
                    }}
                    if (best < 0) break;
                    memcpy(zn, trials + (size_t)best * N, sizeof(double) * N);
                    (void)plan_gradient(&p, x, zn, gn, work);
                    if (finite_all(gn, N)) break;
                    ok[best] = 0.0;
                }}
            }}
            accepted = best >= 0;
            if (!accepted) {{
                done = 1;
                break;
            }}
            first = best;
            fnew = ft[best];
            for (j = 0; j < N; j++) sv[j] = zn[j] - z[j];
            for (j = 0; j < N; j++) q[j] = gn[j] - g[j];  /* y */
            sy = dot(sv, q, N);
            yy = dot(q, q, N);
            if (sy > 1e-10) {{
                memmove(S, S + N, sizeof(double) * (size_t)(m - 1) * N);
                memmove(Y, Y + N, sizeof(double) * (size_t)(m - 1) * N);
                memmove(rho, rho + 1, sizeof(double) * (size_t)(m - 1));
                memcpy(S + (size_t)(m - 1) * N, sv, sizeof(double) * N);
                memcpy(Y + (size_t)(m - 1) * N, q, sizeof(double) * N);
                rho[m - 1] = 1.0 / (sy > 1e-30 ? sy : 1e-30);
                gamma = sy / (yy > 1e-30 ? yy : 1e-30);
            }}
            done = fabs(f - fnew) <= tol_change * (1.0 + fabs(f)) || max_abs(gn, N) <= tol_grad;
            memcpy(z, zn, sizeof(double) * N);
            memcpy(g, gn, sizeof(double) * N);
            f = fnew;
            iterations[b] += 1;
        }}
        fout[b] = f;
    }}
    free(mem);
    return 0;
}}
"""
