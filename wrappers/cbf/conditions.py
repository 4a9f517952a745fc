"""Fast evaluation of the barrier conditions ``(h, a, b)`` for a fixed set of barriers on one system.

:class:`BarrierConditions` translates ``f``, ``g``, each barrier's ``h`` and
class-K callables into SymPy once (:func:`wrappers.cbf.symbolic.trace_sympy`),
builds the higher-order CBF conditions of :mod:`wrappers.cbf.barrier` with
SymPy's differentiation, and compiles them with ``cse`` + ``lambdify`` to
straight-line Python (``math``) for single states and ``numpy`` for batches:
as fast as a hand-written torch-to-Python compiler this package used to carry,
and far less code (DECISIONS.md#codegen-judged). The result is validated
against eager autograd at probe states when it is built. If the functions
cannot be translated (data-dependent Python control flow, an unsupported
operator, autograd inside them) or the check fails, it falls back to eager
torch with a warning and says so in ``backend``.
Every barrier's declared relative degree is checked at the same probe states, whatever the
backend (:func:`wrappers.cbf.barrier.check_relative_degree`): a wrong one is refused.
Eager autograd of the construction costs more per call than the whole filter's
budget; the compiled code is two to three orders of magnitude cheaper
(DECISIONS.md#barrier-conditions-speed).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
import sympy as sp
import torch
from torch import Tensor

from wrappers.cbf.barrier import Barrier, Dynamics, affine_conditions, check_relative_degree, disturbance_projections
from wrappers.cbf.robust import Disturbance
from wrappers.cbf.symbolic import UnsupportedGraphError, trace_sympy

__all__ = ["Backend", "BarrierConditions"]

#: What Python float arithmetic in the compiled code raises where torch returns inf or NaN
#: (a negative base to a fractional power gives a complex number, which numpy refuses with TypeError).
_FLOAT_ERRORS = (ArithmeticError, ValueError, TypeError)

Backend = Literal["auto", "compiled", "torch"]

_Expr = Any  # a SymPy expression or a Python number


def _trace_one(fn: Callable[[Tensor], Tensor], shape: tuple[int, ...], symbols: Any) -> np.ndarray:
    (out,) = trace_sympy(fn, [torch.zeros(shape, dtype=torch.float64)], [symbols])
    return out


def _kappa(barrier: Barrier, order: int) -> Callable[[_Expr], _Expr]:
    """The class-K function of ``order`` (1-based) on a SymPy expression."""
    gain = barrier.alphas[order - 1]  # type: ignore[index]
    if not callable(gain):
        return lambda psi: float(gain) * psi
    # A callable runs on the expression itself: its trace is the composition.
    return lambda psi: _trace_one(gain, (), psi).reshape(()).item()


def _lie(psi: _Expr, xs: Sequence[sp.Symbol], field: Sequence[_Expr]) -> _Expr:
    """``d psi / dx . field``."""
    return sp.Add(*(sp.diff(psi, x) * v for x, v in zip(xs, field, strict=True)))


def _derive(
    barriers: Sequence[Barrier],
    f: Dynamics,
    g: Dynamics,
    xs: Sequence[sp.Symbol],
    us: Sequence[sp.Symbol],
    matrix: np.ndarray | None = None,
) -> list[_Expr]:
    """``h``, ``a`` and row-major ``b`` of every barrier: the construction of :mod:`wrappers.cbf.barrier` in SymPy.

    With a disturbance matrix ``D (nx, nd)``, row-major ``grad psi_{rho-1}^T D (m, nd)`` follows
    (:func:`wrappers.cbf.barrier.disturbance_projections`, symbolically).
    """
    nx, nu = len(xs), len(us)
    x_arr = np.array(xs, dtype=object)
    F = _trace_one(f, (nx,), x_arr).reshape(nx).tolist()
    G = _trace_one(g, (nx,), x_arr).reshape(nx, nu)
    cols = [G[:, k].tolist() for k in range(nu)]
    hs, as_, bs, ps = [], [], [], []  # type: list[_Expr], list[_Expr], list[_Expr], list[_Expr]
    for barrier in barriers:
        h = _trace_one(barrier.h, (nx,), x_arr).reshape(()).item()
        frozen = barrier.frozen_input
        # Frozen input: derivatives along f + g u with u a constant symbol (the paper's F_dot = 0).
        xdot = [F[j] + sp.Add(*(cols[k][j] * us[k] for k in range(nu))) for j in range(nx)] if frozen else F
        psi = h
        for i in range(1, barrier.relative_degree):
            psi = _lie(psi, xs, xdot) + _kappa(barrier, i)(psi)
        kappa = _kappa(barrier, barrier.relative_degree)
        if frozen:
            last = _lie(psi, xs, xdot) + kappa(psi)
            b = [sp.diff(last, u) for u in us]
            a = last - sp.Add(*(bk * u for bk, u in zip(b, us, strict=True)))  # exact where last is affine in u
        else:
            a = _lie(psi, xs, F) + kappa(psi)
            b = [_lie(psi, xs, col) for col in cols]
        hs.append(h)
        as_.append(a)
        bs.extend(b)
        if matrix is not None:
            ps.extend(_lie(psi, xs, [float(v) for v in matrix[:, k]]) for k in range(matrix.shape[1]))
    return hs + as_ + bs + ps


class _Compiled:
    """The SymPy conditions compiled twice: ``math`` for one state, ``numpy`` for batches."""

    def __init__(self, exprs: list[_Expr], xs: Sequence[sp.Symbol], us: Sequence[sp.Symbol]) -> None:
        replacements, reduced = sp.cse([sp.sympify(e) for e in exprs])
        self.num_ops = int(sum(sp.count_ops(e) for _, e in replacements) + sum(sp.count_ops(e) for e in reduced))
        args = (list(xs), list(us))
        # The one CSE above serves both: lambdify takes a callable for its cse argument.
        self.flat = sp.lambdify(args, exprs, modules="math", cse=lambda _: (replacements, reduced))
        self._vec = sp.lambdify(args, exprs, modules="numpy", cse=lambda _: (replacements, reduced))

    def batch(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """All outputs ``(B, len(exprs))`` at a batch ``x (B, nx)``, ``u (B, nu)``."""
        n = x.shape[0]
        with np.errstate(all="ignore"):
            cols = self._vec(list(x.T), list(u.T))
        # A constant output comes back as one number: broadcast it over the batch.
        return np.stack([np.broadcast_to(np.asarray(c, dtype=np.float64), (n,)) for c in cols], axis=-1)


class BarrierConditions:
    """Fast evaluation of ``(h, a, b)`` for a fixed set of barriers on one system.

    Built once per (system, barriers); evaluates single states (numpy in, numpy
    out, for the control loop) and batches.

    Args:
        barriers: ``m >= 1`` barriers.
        f: Drift ``(..., nx) -> (..., nx)``.
        g: Input matrix ``(..., nx) -> (..., nx, nu)``.
        nx: State dimension.
        nu: Input dimension.
        backend: ``"compiled"`` (SymPy-generated straight-line code, falls back to torch with a
            warning if it cannot be built or validated), ``"torch"`` (eager
            autograd every call) or ``"auto"`` (= ``"compiled"``).
        probe_states: States ``(P, nx)`` at which the compiled code is checked
            against eager torch and each barrier's relative degree against its Lie
            derivatives; default 16 standard-normal states (seed 0). Pass states from
            your domain if ``f``, ``g`` or ``h`` is only valid there (a state where they
            are not finite is skipped by both checks).
        disturbance: Tighten every condition against this additive disturbance
            (:mod:`wrappers.cbf.robust`: ``a - d_max ||grad psi_{rho-1}^T D|| - ||.||^2 / epsilon``, the
            projections derived with the conditions, symbolically or by autograd); ``None``
            (default) is the nominal conditions, the very same code as without the argument.

    Attributes:
        backend: The path in use, ``"compiled"`` or ``"torch"``.
        fallback_reason: Why the compiled path is not in use (``None`` if it is).
        num_ops: Operations of the compiled code after CSE, as ``sympy.count_ops`` counts
            them (``None`` for torch).
        names: The barriers' names, one per condition.

    Raises:
        ValueError: no barriers, a non-``Barrier`` entry, an unknown ``backend``, a ``disturbance``
            of another state dimension, ``probe_states`` not ``(P, nx)``, or a barrier whose
            declared relative degree is contradicted at the probe states (the message names it,
            what was found and the relative degree found:
            :func:`~wrappers.cbf.barrier.check_relative_degree`).
    """

    def __init__(
        self,
        barriers: Sequence[Barrier],
        f: Dynamics,
        g: Dynamics,
        nx: int,
        nu: int,
        backend: Backend = "auto",
        probe_states: np.ndarray | None = None,
        disturbance: Disturbance | None = None,
    ) -> None:
        if not barriers:
            raise ValueError("at least one barrier is required")
        for b in barriers:
            if not isinstance(b, Barrier):
                raise ValueError(f"barriers must be wrappers.Barrier instances, got {type(b).__name__}")
        if backend not in ("auto", "compiled", "torch"):
            raise ValueError(f"backend must be 'auto', 'compiled' or 'torch', got {backend!r}")
        self.barriers = tuple(barriers)
        self.f, self.g = f, g
        self.nx, self.nu, self.m = int(nx), int(nu), len(barriers)
        if disturbance is not None and (not isinstance(disturbance, Disturbance) or disturbance.nx != self.nx):
            raise ValueError(f"disturbance must be a Disturbance with a ({self.nx}, nd) matrix, got {disturbance!r}")
        self.disturbance = disturbance
        self.names = tuple(b.name for b in self.barriers)
        self._backend_arg, self._probe_arg = backend, probe_states
        self.fallback_reason: str | None = None
        self._compiled: _Compiled | None = None
        self.num_ops: int | None = None
        probe_x, probe_u = self._probes(probe_states)
        tx, tu = torch.as_tensor(probe_x), torch.as_tensor(probe_u)
        for barrier in self.barriers:
            check_relative_degree(barrier, f, g, tx, tu)
        if backend != "torch":
            try:
                self._compiled = self._build()
                self._validate(probe_x, probe_u)
                self.num_ops = self._compiled.num_ops
            except UnsupportedGraphError as exc:
                self._compiled = None
                self.fallback_reason = str(exc)
                warnings.warn(
                    f"BarrierConditions: using eager torch autograd (slow) because {exc}", RuntimeWarning, stacklevel=2
                )
        else:
            self.fallback_reason = "backend='torch' requested"
        self.backend = "compiled" if self._compiled is not None else "torch"

    def with_disturbance(self, disturbance: Disturbance | None) -> BarrierConditions:
        """The same conditions tightened against ``disturbance`` (``None``: nominal); rebuilt (new expressions)."""
        return BarrierConditions(
            self.barriers,
            self.f,
            self.g,
            self.nx,
            self.nu,
            backend=self._backend_arg,
            probe_states=self._probe_arg,
            disturbance=disturbance,
        )

    def _torch_fn(self, x: Tensor, u: Tensor) -> tuple[Tensor, ...]:
        out = affine_conditions(self.barriers, self.f, self.g, x, u)
        if self.disturbance is None:
            return out
        mat = torch.tensor(self.disturbance.matrix)  # a copy: the matrix is read-only
        return (*out, disturbance_projections(self.barriers, self.f, self.g, x, mat, u))

    def _build(self) -> _Compiled:
        xs = list(sp.symbols(f"x0:{self.nx}", real=True))
        us = list(sp.symbols(f"u0:{self.nu}", real=True))
        try:
            mat = None if self.disturbance is None else self.disturbance.matrix
            exprs = _derive(self.barriers, self.f, self.g, xs, us, mat)
            return _Compiled(exprs, xs, us)
        except UnsupportedGraphError:
            raise
        except Exception as exc:  # SymPy fails in many ways on odd expressions; each means "use eager torch"
            raise UnsupportedGraphError(f"symbolic compilation failed: {type(exc).__name__}: {exc}") from exc

    def _probes(self, probe_states: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The probe states ``(P, nx)`` and inputs ``(P, nu)`` of both build-time checks (seed 0)."""
        rng = np.random.default_rng(0)
        xs = rng.standard_normal((16, self.nx)) if probe_states is None else np.asarray(probe_states, np.float64)
        if xs.ndim != 2 or xs.shape[1] != self.nx:
            raise ValueError(f"probe_states must have shape (P, {self.nx}), got {xs.shape}")
        return xs, rng.standard_normal((xs.shape[0], self.nu))

    def _validate(self, xs: np.ndarray, us: np.ndarray) -> None:
        assert self._compiled is not None
        ref = [t.numpy() for t in self._torch_fn(torch.as_tensor(xs), torch.as_tensor(us))]
        for i in range(xs.shape[0]):
            try:
                got = self._split(np.asarray(self._compiled.flat(xs[i].tolist(), us[i].tolist()), np.float64))
            except _FLOAT_ERRORS as exc:
                if not all(np.isfinite(r[i]).all() for r in ref):
                    continue  # torch is not finite here either; at run time such a state goes to torch
                where = f"probe state {xs[i].tolist()}"
                raise UnsupportedGraphError(f"compiled conditions raise at {where}: {exc}") from exc
            for r, c in zip(ref, got, strict=True):  # h, a, b (and the disturbance projections)
                r_i = r[i]
                fin = np.isfinite(r_i)
                scale = 1.0 + np.abs(r_i[fin])
                if not np.all(np.isfinite(c[fin])) or np.any(np.abs(c[fin] - r_i[fin]) > 1e-8 * scale):
                    raise UnsupportedGraphError(
                        f"compiled conditions disagree with autograd at probe state {xs[i].tolist()}"
                    )

    def __call__(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate at one state.

        Args:
            x: State ``(nx,)``.
            u_ref: Linearisation point ``(nu,)`` for ``frozen_input`` barriers.

        Returns:
            ``h (m,)``, ``a (m,)``, ``b (m, nu)`` as float64 numpy arrays. If the
            compiled code yields a non-finite number, eager torch is asked
            instead (``0 * inf`` is folded differently by the two), and so it is if
            the compiled code raises (Python's float math raises where torch
            returns inf or NaN).
        """
        if self._compiled is not None:
            try:
                out = np.asarray(self._compiled.flat(x.tolist(), u_ref.tolist()), dtype=np.float64)
            except _FLOAT_ERRORS:
                out = None
            if out is not None and np.isfinite(out).all():
                return self._tightened(self._split(out))
        parts = self._torch_fn(torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(u_ref, dtype=torch.float64))
        return self._tightened(tuple(t.numpy() for t in parts))

    def batch(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate at a batch: ``x (B, nx)``, ``u_ref (B, nu)`` -> ``h (B, m)``, ``a (B, m)``, ``b (B, m, nu)``.

        As :meth:`__call__` per state: the states where the compiled code yields a non-finite
        number are evaluated again by eager torch (only those, in one batched call).
        """
        x, u_ref = np.asarray(x, np.float64), np.asarray(u_ref, np.float64)
        if self._compiled is None:
            return self._tightened(self._torch_batch(x, u_ref))
        out = self._compiled.batch(x, u_ref)
        bad = ~np.isfinite(out).all(1)
        parts = self._split(out)
        if bad.any():
            parts = tuple(p.copy() for p in parts)
            for p, r in zip(parts, self._torch_batch(x[bad], u_ref[bad]), strict=True):
                p[bad] = r
        return self._tightened(parts)

    def _torch_batch(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(t.numpy() for t in self._torch_fn(torch.as_tensor(x), torch.as_tensor(u_ref)))

    def _tightened(self, parts: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(h, a, b)``, ``a`` tightened by the disturbance projections when there is a disturbance."""
        if self.disturbance is None:
            h, a, b = parts
            return h, a, b
        h, a, b, proj = parts
        return h, self.disturbance.tighten(a, proj), b

    def projections(self, x: np.ndarray, u_ref: np.ndarray) -> np.ndarray:
        """``grad psi_{rho-1}^T D`` ``(m, nd)`` at one state (for inspection and tests; needs a disturbance).

        Raises:
            ValueError: the conditions have no disturbance.
        """
        if self.disturbance is None:
            raise ValueError("these conditions have no disturbance: build them with disturbance=...")
        if self._compiled is not None:
            out = np.asarray(self._compiled.flat(list(map(float, x)), list(map(float, u_ref))), np.float64)
            return self._split(out)[3]
        return self._torch_fn(
            torch.as_tensor(np.asarray(x, np.float64)), torch.as_tensor(np.asarray(u_ref, np.float64))
        )[3].numpy()

    def _split(self, flat: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(..., 2m + m nu [+ m nd])`` -> ``h``, ``a (..., m)``, ``b (..., m, nu)`` [, ``p (..., m, nd)``]."""
        m, nb = self.m, 2 * self.m + self.m * self.nu
        lead = flat.shape[:-1]
        h, a, b = flat[..., :m], flat[..., m : 2 * m], flat[..., 2 * m : nb].reshape(*lead, m, self.nu)
        if self.disturbance is None:
            return h, a, b
        return h, a, b, flat[..., nb:].reshape(*lead, m, self.disturbance.nd)
