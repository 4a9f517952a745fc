"""Fast evaluation of the barrier conditions ``(h, a, b)`` for a fixed set of barriers on one system.

:class:`BarrierConditions` traces the eager autograd construction of
:mod:`wrappers.cbf.barrier` once with ``make_fx`` and compiles it to
straight-line Python (:mod:`wrappers.cbf.codegen`), validated against the eager
path at probe states when it is built. If the functions cannot be traced
(data-dependent Python control flow, an unsupported operator) or the check
fails, it falls back to eager torch with a warning and says so in ``backend``.
The compiled path exists because eager autograd of the construction costs
more per call than the whole filter's per-call budget; the compiled code is
two to three orders of magnitude cheaper (DECISIONS.md#barrier-conditions-speed).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from wrappers.cbf.barrier import Barrier, Dynamics, affine_condition, affine_conditions
from wrappers.cbf.codegen import CompiledScalarFunction, UnsupportedGraphError, compile_scalar_function

__all__ = ["Backend", "BarrierConditions"]

#: What Python float arithmetic in the compiled code raises where torch returns inf or NaN.
_FLOAT_ERRORS = (ArithmeticError, ValueError)

Backend = Literal["auto", "compiled", "torch"]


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
        backend: ``"compiled"`` (straight-line code, falls back to torch with a
            warning if it cannot be built or validated), ``"torch"`` (eager
            autograd every call) or ``"auto"`` (= ``"compiled"``).
        probe_states: States ``(P, nx)`` at which the compiled code is checked
            against eager torch; default 16 standard-normal states (seed 0).
            Pass states from your domain if ``f``, ``g`` or ``h`` is only valid
            there.

    Attributes:
        backend: The path in use, ``"compiled"`` or ``"torch"``.
        fallback_reason: Why the compiled path is not in use (``None`` if it is).
        num_ops: Scalar operations of the compiled code (``None`` for torch).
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
        self.fallback_reason: str | None = None
        self._compiled: CompiledScalarFunction | None = None
        self.num_ops: int | None = None
        if backend != "torch":
            try:
                self._compiled = self._build()
                self._validate(probe_states)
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

    def _torch_fn(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return affine_conditions(self.barriers, self.f, self.g, x, u)

    def _build(self) -> CompiledScalarFunction:
        x = torch.zeros(self.nx, dtype=torch.float64)
        u = torch.zeros(self.nu, dtype=torch.float64)

        # A plain function: make_fx counts a bound method's ``self`` as an argument.
        def target(x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            return self._compile_target(x, u)

        compiled = compile_scalar_function(target, (x, u))
        if compiled.out_shapes != [(self.m,), (self.m,), (self.m, self.nu)]:
            raise UnsupportedGraphError(f"unexpected output shapes {compiled.out_shapes}")
        return compiled

    def _compile_target(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        # Traced once: the same autograd code as the eager path, so the two cannot drift apart.
        hs, as_, bs = [], [], []
        for barrier in self.barriers:
            hs.append(barrier.h(x).reshape(()))
            a, b = affine_condition(barrier, self.f, self.g, x, u)
            as_.append(a.reshape(()))
            bs.append(b.reshape(self.nu))
        return torch.stack(hs), torch.stack(as_), torch.stack(bs)

    def _validate(self, probe_states: np.ndarray | None) -> None:
        assert self._compiled is not None
        rng = np.random.default_rng(0)
        xs = rng.standard_normal((16, self.nx)) if probe_states is None else np.asarray(probe_states, np.float64)
        if xs.ndim != 2 or xs.shape[1] != self.nx:
            raise ValueError(f"probe_states must have shape (P, {self.nx}), got {xs.shape}")
        us = rng.standard_normal((xs.shape[0], self.nu))
        ref = [t.numpy() for t in self._torch_fn(torch.as_tensor(xs), torch.as_tensor(us))]
        for i in range(xs.shape[0]):
            try:
                got = self._compiled(xs[i], us[i])
            except _FLOAT_ERRORS as exc:
                where = f"probe state {xs[i].tolist()}"
                raise UnsupportedGraphError(f"compiled conditions raise at {where}: {exc}") from exc
            for r, c in zip(ref, got, strict=True):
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
                m = self.m
                return out[:m], out[m : 2 * m], out[2 * m :].reshape(m, self.nu)
        ht, at, bt = self._torch_fn(
            torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(u_ref, dtype=torch.float64)
        )
        return ht.numpy(), at.numpy(), bt.numpy()

    def batch(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate at a batch: ``x (B, nx)``, ``u_ref (B, nu)`` -> ``h (B, m)``, ``a (B, m)``, ``b (B, m, nu)``."""
        if self._compiled is not None:
            h, a, b = self._compiled.batch(x, u_ref)
            if np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(h).all():
                return h, a, b
        ht, at, bt = self._torch_fn(
            torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(u_ref, dtype=torch.float64)
        )
        return ht.numpy(), at.numpy(), bt.numpy()
