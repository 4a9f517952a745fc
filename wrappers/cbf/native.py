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
from collections.abc import Callable, Sequence

import numpy as np
import sympy as sp
import torch
from torch import Tensor

from wrappers.cbf.compiler import NativeUnavailableError, compile_source
from wrappers.cbf.native_source import C_TEMPLATE
from wrappers.cbf.symbolic import UnsupportedGraphError, trace_sympy

__all__ = ["NativeUnavailableError", "RolloutKernel", "build_kernel", "compile_source"]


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
        source = C_TEMPLATE.format(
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
    return RolloutKernel(compile_source(source), nx, nu, nc, nt)
