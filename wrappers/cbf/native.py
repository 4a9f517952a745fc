"""The backup rollout and its sensitivity as generated C, compiled once and called through ``ctypes``.

:class:`~wrappers.cbf.backup.BackupConditions` needs, per filter call, a rollout of the closed loop
``x_{k+1} = F(x_k, pi_b(x_k))`` of its model's one-step map ``F`` (a
:class:`~wrappers.cbf.model.StepModel`: the plant's own step, or an integrator of ``f, g``) over
tens of steps together with its sensitivity ``d x_k / d x_0``; eager torch autograd is far slower
and ``torch.compile`` slow to build (the measurements: DECISIONS.md#backup-cbf-speed). Here the per-step maps
are traced once into SymPy (:func:`wrappers.cbf.symbolic.trace_sympy`, the translation the barrier
conditions use): the model's step ``F(x, u)`` with symbolic state and input, from which SymPy forms
the closed loop ``F(x, pi_b(x))`` and its Jacobian, the step's input Jacobian ``dF/du`` (the
discrete-time conditions), ``l`` and ``dl/dx``, ``h_S`` and ``dh_S/dx``, ``f`` and ``g`` (the
continuous-time conditions, when the model has them); they are printed as C with common
subexpressions eliminated and compiled with the system C compiler into a shared library in a private, verified
per-user cache (:mod:`wrappers.cbf.compiler`). The rollout itself is a fixed C loop (:mod:`wrappers.cbf.native_source`)
that propagates only the directional sensitivities the conditions need (``V_{k+1} = DF(x_k) V_k``),
and the certification rollouts (:meth:`RolloutKernel.lowest`, :meth:`RolloutKernel.verify`) evaluate
values only. Every entry loops over a batch of states inside C: one ``ctypes`` call per batch.

:func:`build_kernel` raises :class:`NativeUnavailableError` when there is no compiler or the
functions cannot be traced; the caller falls back to eager torch. Nothing here imports Gymnasium,
``safe_nav_envs`` or ``agents``.
"""

from __future__ import annotations

import ctypes
import hashlib
from collections.abc import Callable, Sequence

import numpy as np
import sympy as sp
import torch
from torch import Tensor

from wrappers.cbf.compiler import NativeUnavailableError, compile_source
from wrappers.cbf.model import StepModel
from wrappers.cbf.native_source import C_TEMPLATE, EULER_PLANT
from wrappers.cbf.symbolic import UnsupportedGraphError, c_printable, trace_flat

__all__ = ["NativeUnavailableError", "RolloutKernel", "build_kernel", "compile_source"]


def _trace(fn: Callable[..., Tensor], symbols: Sequence[Sequence[sp.Symbol]], size: int) -> list[sp.Expr]:
    """``fn`` on symbolic arguments (one list of symbols per argument) as a flat list of ``size`` SymPy expressions.

    Raises:
        UnsupportedGraphError: the tracer cannot take ``fn``, or it gives another number of values.
    """
    examples = [torch.zeros(len(syms), dtype=torch.float64) for syms in symbols]
    return trace_flat(fn, examples, [np.array(syms, dtype=object) for syms in symbols], size)


def _body(outputs: Sequence[tuple[str, Sequence[sp.Expr]]], xs: Sequence[sp.Symbol],
          us: Sequence[sp.Symbol] = ()) -> str:  # fmt: skip
    """C statements assigning every ``name[i] = expr_i`` (common subexpressions shared) of ``x[i]`` and ``u[q]``."""
    flat = [c_printable(sp.sympify(e)) for _, exprs in outputs for e in exprs]
    replacements, reduced = sp.cse(flat, symbols=sp.numbered_symbols("t_"))
    subs = {x: sp.Symbol(f"x[{i}]") for i, x in enumerate(xs)}
    subs.update({u: sp.Symbol(f"u[{q}]") for q, u in enumerate(us)})
    lines = [f"    const double {sym} = {sp.ccode(expr.xreplace(subs))};" for sym, expr in replacements]
    it = iter(reduced)
    for name, exprs in outputs:
        for i in range(len(exprs)):
            lines.append(f"    {name}[{i}] = {sp.ccode(sp.sympify(next(it)).xreplace(subs))};")
    if not lines:
        return "    (void)x;"
    unused = [f"    (void){v};" for v in ("x", "u") if not any(f"{v}[" in line for line in lines)]
    return "\n".join(unused + lines) if us else "\n".join(lines)


def _jacobian(exprs: Sequence[sp.Expr], xs: Sequence[sp.Symbol]) -> list[sp.Expr]:
    return [sp.diff(e, x) for e in exprs for x in xs]


_I, _D, _P = ctypes.c_int, ctypes.c_double, ctypes.c_void_p


def _arr(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


class RolloutKernel:
    """The compiled backup rollout of one model and backup set (see the module docstring).

    All methods take and return float64 C-contiguous numpy arrays over a batch ``B``.

    Attributes:
        continuous: The model has ``f, g`` (the continuous-time conditions are available).
        digest: The sha256 of the generated C source (equal digests: the same kernel).
    """

    def __init__(
        self, lib: ctypes.CDLL, nx: int, nu: int, nc: int, nt: int, continuous: bool, digest: str = ""
    ) -> None:
        self.nx, self.nu, self.nc, self.nt, self.continuous, self.digest = nx, nu, nc, nt, continuous, digest
        self._cond, self._grad, self._low = lib.conditions, lib.gradients, lib.lowest
        self._plant, self._backup, self._verify = lib.plant, lib.backup, lib.verify
        self._dcond, self._plan = lib.discrete_conditions, lib.plan
        self._plan.argtypes = [_P, _P, _I, _D, _D, _P, _P]
        self._plan.restype = None
        self._cond.argtypes = [_I, _P, _I, _I, _D, _D, _I, _P, _P, _P, _P]
        self._grad.argtypes = [_I, _P, _I, _I, _D, _I, _P, _P]
        self._low.argtypes = [_I, _P, _I, _D, _P]
        self._plant.argtypes = [_I, _P, _P, _D, _P]
        self._backup.argtypes = [_I, _P, _P]
        self._verify.argtypes = [_I, _P, _P, _D, _I, _D, _P]
        self._dcond.argtypes = [_I, _P, _P, _I, _I, _D, _D, _I, _I, _P, _D, _D, _P, _P, _P]
        self._rcond, self._rlow, self._rverify = lib.robust_conditions, lib.robust_lowest, lib.robust_verify
        self._rcond.argtypes = [_I, _P, _I, _I, _D, _D, _I, _I, _P, _D, _P, _P, _P, _P, _P]
        self._rlow.argtypes = [_I, _P, _I, _D, _I, _P, _D, _D, _P]
        self._rverify.argtypes = [_I, _P, _P, _D, _I, _D, _I, _P, _D, _P]
        fns = (self._cond, self._grad, self._low, self._plant, self._backup, self._verify, self._dcond)
        for fn in (*fns, self._rcond, self._rlow, self._rverify):
            fn.restype = None

    def conditions(
        self, x: np.ndarray, steps: int, every: int, margin: float, alpha: float, m: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The continuous conditions: ``x (B, nx)`` -> ``h (B, m)``, ``a (B, m)``, ``b (B, m, nu)``."""
        x = _arr(x)
        n = x.shape[0]
        h, a, b = np.empty((n, m)), np.empty((n, m)), np.empty((n, m, self.nu))
        self._cond(n, x.ctypes.data, steps, every, margin, alpha, m, h.ctypes.data, a.ctypes.data, b.ctypes.data, None)
        return h, a, b

    def discrete_conditions(
        self,
        x: np.ndarray,
        u_ref: np.ndarray,
        steps: int,
        every: int,
        margin: float,
        gamma: float,
        m: int,
        matrix: np.ndarray | None = None,
        dt: float = 0.0,
        bound: float = 0.0,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The discrete conditions linearised at ``u_ref (B, nu)``: ``x (B, nx)`` -> ``h, a (B, m)``, ``b (B, m, nu)``.

        With ``matrix`` ``D (nx, nd)`` and ``bound > 0``: every value lowered by ``bound`` times its drift.
        """
        x, u = _arr(x), _arr(u_ref)
        mat = _arr(np.zeros((self.nx, 1)) if matrix is None else matrix)
        n = x.shape[0]
        h, a, b = np.empty((n, m)), np.empty((n, m)), np.empty((n, m, self.nu))
        self._dcond(
            n, x.ctypes.data, u.ctypes.data, steps, every, margin, gamma, m, mat.shape[1], mat.ctypes.data, dt,
            bound if matrix is not None else 0.0, h.ctypes.data, a.ctypes.data, b.ctypes.data,
        )  # fmt: skip
        return h, a, b

    def gradients(self, x: np.ndarray, steps: int, every: int, margin: float, m: int) -> tuple[np.ndarray, np.ndarray]:
        """``x (B, nx)`` -> ``h (B, m)``, ``dh/dx (B, m, nx)``."""
        x = _arr(x)
        n = x.shape[0]
        h, dh = np.empty((n, m)), np.empty((n, m, self.nx))
        self._grad(n, x.ctypes.data, steps, every, margin, m, h.ctypes.data, dh.ctypes.data)
        return h, dh

    def lowest(self, x: np.ndarray, steps: int, margin: float) -> np.ndarray:
        """``x (B, nx)`` -> the lowest ``l(x_k) - margin`` (k = 0..steps) and ``h_S(x_steps) - margin``, ``(B,)``."""
        x = _arr(x)
        out = np.empty(x.shape[0])
        self._low(x.shape[0], x.ctypes.data, steps, margin, out.ctypes.data)
        return out

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """The model's step: ``x (B, nx)``, ``u (B, nu)`` -> ``F(x, u)`` ``(B, nx)``."""
        x, u = _arr(x), _arr(u)
        y = np.empty_like(x)
        self._plant(x.shape[0], x.ctypes.data, u.ctypes.data, dt, y.ctypes.data)
        return y

    def plan(self, x: np.ndarray, u: np.ndarray, dt: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """A plan ``u (H, nu)`` from ``x (nx,)``: the predicted states ``(H, nx)``, their ``l - margin`` ``(H,)``."""
        x, u = _arr(x), _arr(u)
        y = np.empty((u.shape[0], self.nx))
        low = np.empty(u.shape[0])
        self._plan(x.ctypes.data, u.ctypes.data, u.shape[0], dt, margin, y.ctypes.data, low.ctypes.data)
        return y, low

    def verify(self, x: np.ndarray, u: np.ndarray, dt: float, steps: int, margin: float) -> np.ndarray:
        """``x (B, nx)``, ``u (B, nu)`` -> :meth:`lowest` of :meth:`step`'s states ``(B,)``, in one call."""
        x, u = _arr(x), _arr(u)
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
        (:mod:`wrappers.cbf.backup_drift`).
        """
        x, mat = _arr(x), _arr(matrix)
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
        x, mat = _arr(x), _arr(matrix)
        out = np.empty(x.shape[0])
        self._rlow(x.shape[0], x.ctypes.data, steps, margin, mat.shape[1], mat.ctypes.data, dt, bound, out.ctypes.data)
        return out

    def robust_verify(
        self, x: np.ndarray, u: np.ndarray, dt: float, steps: int, margin: float, matrix: np.ndarray, bound: float
    ) -> np.ndarray:
        """:meth:`verify` with the next state off by up to ``dt bound`` along ``D`` (drift from ``x_0`` on) ``(B,)``."""
        x, u, mat = _arr(x), _arr(u), _arr(matrix)
        out = np.empty(x.shape[0])
        self._rverify(
            x.shape[0], x.ctypes.data, u.ctypes.data, dt, steps, margin, mat.shape[1], mat.ctypes.data, bound,
            out.ctypes.data,
        )  # fmt: skip
        return out

    def backup(self, x: np.ndarray) -> np.ndarray:
        """``x (B, nx)`` -> ``pi_b(x) (B, nu)``."""
        x = _arr(x)
        u = np.empty((x.shape[0], self.nu))
        self._backup(x.shape[0], x.ctypes.data, u.ctypes.data)
        return u


def build_kernel(
    model: StepModel,
    controller: Callable[[Tensor], Tensor],
    safety: Callable[[Tensor], Tensor],
    terminal: Callable[[Tensor], Tensor],
    nx: int,
    nu: int,
    nc: int,
    nt: int,
) -> RolloutKernel:
    """Trace, differentiate, print and compile the rollout of ``controller`` on ``model``'s one-step map.

    Raises:
        NativeUnavailableError: no compiler, a function SymPy cannot take, or a failed compile.
    """
    xs = list(sp.symbols(f"x0:{nx}", real=True))
    us = list(sp.symbols(f"u0:{nu}", real=True))
    try:
        ux = _trace(controller, [xs], nu)
        lx = _trace(safety, [xs], nc)
        tx = _trace(terminal, [xs], nt)
        if model.f is not None and model.g is not None:
            fx, gx = _trace(model.f, [xs], nx), _trace(model.g, [xs], nx * nu)
        else:
            fx, gx = [sp.Integer(0)] * nx, [sp.Integer(0)] * (nx * nu)
        if model.is_euler and model.f is not None:  # the formula the SafeNav plants step with, as it always was
            yxu = [xs[i] + model.dt * (fx[i] + sp.Add(*(gx[i * nu + q] * us[q] for q in range(nu)))) for i in range(nx)]
        else:
            yxu = _trace(model.step, [xs, us], nx)
    except UnsupportedGraphError as exc:
        raise NativeUnavailableError(str(exc)) from exc
    closed = dict(zip(us, ux, strict=True))
    step = [e.xreplace(closed) for e in yxu]
    try:
        plant = EULER_PLANT if model.is_euler and model.f is not None else _body([("y", yxu)], xs, us)
        if plant is not EULER_PLANT:
            plant = "    (void)dt;\n" + plant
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
            plant=plant,
            plant_input=_body([("y", yxu), ("Bu", _jacobian(yxu, us))], xs, us),
            controller=_body([("u", ux)], xs),
        )
    except Exception as exc:  # SymPy's printers and differentiation fail in many ways on odd expressions
        raise NativeUnavailableError(f"C generation failed: {type(exc).__name__}: {exc}") from exc
    digest = hashlib.sha256(source.encode()).hexdigest()
    return RolloutKernel(compile_source(source), nx, nu, nc, nt, model.continuous, digest)
