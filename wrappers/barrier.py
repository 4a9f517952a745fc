"""Barrier functions and the higher-order CBF construction.

A barrier ``h(x) >= 0`` of relative degree ``rho`` on ``x_dot = f(x) + g(x) u``
is turned into one affine input condition (design.md section 4)::

    psi_0 = h
    psi_i = d/dt psi_{i-1} + kappa_i(psi_{i-1})              (1 <= i < rho)
    L_f psi_{rho-1} + L_g psi_{rho-1} u + kappa_rho(psi_{rho-1}) >= 0

All Lie derivatives come from torch autograd of the supplied ``f`` and ``g``, so
any differentiable control-affine system works. This module imports neither
``safe_nav_envs`` nor ``agents``.

Two evaluation paths give the same numbers:

- :func:`affine_condition` / :func:`affine_conditions`: eager torch autograd,
  batch first; the reference, and the fallback.
- :class:`BarrierConditions`: the same autograd computation traced once with
  ``make_fx`` and compiled to straight-line Python (see ``wrappers._codegen``),
  validated against the eager path at probe states when it is built. It costs
  about 5-10 us per state for the SafeNav tasks instead of 0.25 ms (unicycle)
  and 2-6 ms (quadrotor, four walls) of eager autograd, which is what lets the
  filter run at control rate; building it takes 0.02-0.1 s (plus a one-time
  ~1.5 s import of torch internals in a fresh process). If the functions cannot
  be traced (data-dependent Python control flow, an unsupported operator) or the
  check fails, it falls back to eager torch with a warning and says so in
  ``backend``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from wrappers._codegen import CompiledScalarFunction, UnsupportedGraphError, compile_scalar_function

#: What Python float arithmetic in the compiled code raises where torch returns inf or NaN.
_FLOAT_ERRORS = (ArithmeticError, ValueError)

__all__ = [
    "Barrier",
    "BarrierConditions",
    "ClassK",
    "Dynamics",
    "affine_condition",
    "affine_conditions",
    "psi_sequence",
]

#: An extended class-K function: a positive gain ``a`` (meaning ``a * psi``) or a
#: callable ``psi -> kappa(psi)`` acting elementwise on a tensor.
ClassK = float | Callable[[Tensor], Tensor]
#: ``f(x) -> (..., nx)`` or ``g(x) -> (..., nx, nu)`` for states ``(..., nx)``.
Dynamics = Callable[[Tensor], Tensor]


@dataclass(frozen=True)
class Barrier:
    """A control barrier function candidate with its relative degree.

    Attributes:
        h: Batch-first barrier ``(..., nx) -> (...)``; ``h(x) >= 0`` is safe.
            Must be differentiable ``rho`` times along the dynamics.
        relative_degree: ``rho >= 1``, the number of time derivatives of ``h``
            until the input appears.
        alphas: The class-K functions ``kappa_1 .. kappa_rho``: one gain or
            callable used at every order, or a tuple of exactly ``rho`` of them.
            Gains must be finite and positive.
        name: Label used in filter reports.
        frozen_input: If True, the derivatives are taken along
            ``f(x) + g(x) u`` with ``u`` held constant (the paper's eq. 10, which
            treats the thrust as constant, ``F_dot = 0``); the resulting
            ``psi_rho(x, u)`` is linearised in ``u`` at the reference input,
            which is exact when it is affine in ``u`` (as for the paper's walls).
    """

    h: Callable[[Tensor], Tensor]
    relative_degree: int
    alphas: ClassK | tuple[ClassK, ...] = 1.0
    name: str = "barrier"
    frozen_input: bool = False

    def __post_init__(self) -> None:
        rho = self.relative_degree
        if isinstance(rho, bool) or not isinstance(rho, int) or rho < 1:
            raise ValueError(f"Barrier {self.name!r}: relative_degree must be an int >= 1, got {rho!r}")
        alphas = self.alphas if isinstance(self.alphas, tuple) else (self.alphas,) * rho
        if len(alphas) != rho:
            raise ValueError(f"Barrier {self.name!r}: expected {rho} class-K gains (one per order), got {len(alphas)}")
        for a in alphas:
            if callable(a):
                continue
            if not isinstance(a, int | float) or not math.isfinite(a) or a <= 0:
                raise ValueError(f"Barrier {self.name!r}: class-K gain must be finite and > 0, got {a!r}")
        object.__setattr__(self, "alphas", tuple(alphas))

    def kappa(self, order: int, psi: Tensor) -> Tensor:
        """Apply the class-K function of ``order`` (1-based) to ``psi``."""
        a = self.alphas[order - 1]  # type: ignore[index]
        return a(psi) if callable(a) else a * psi


def _lie(psi: Tensor, x: Tensor, direction: Tensor) -> Tensor:
    """``d psi / dx . direction`` for batch-first ``psi (...)``, ``x, direction (..., nx)``."""
    (grad,) = torch.autograd.grad(psi.sum(), x, create_graph=True)
    return (grad * direction).sum(-1)


def psi_sequence(
    barrier: Barrier, f: Dynamics, x: Tensor, g: Dynamics | None = None, u: Tensor | None = None
) -> list[Tensor]:
    """The HOCBF functions ``psi_0 .. psi_{rho-1}`` at ``x``.

    Args:
        barrier: The barrier.
        f: Drift ``(..., nx) -> (..., nx)``.
        x: States ``(..., nx)``.
        g: Input matrix ``(..., nx) -> (..., nx, nu)``; needed only when
            ``barrier.frozen_input``.
        u: Inputs ``(..., nu)`` held constant; needed only when ``barrier.frozen_input``.

    Returns:
        ``rho`` tensors of shape ``(...)``, each with a graph back to ``x``
        (and ``u``). ``{x : psi_i(x) >= 0 for all i}`` is the HOCBF safe set.
    """
    if barrier.frozen_input and (g is None or u is None):
        raise ValueError(f"Barrier {barrier.name!r} has frozen_input=True: psi_sequence needs g and u")
    if not x.requires_grad:
        x = x.detach().requires_grad_(True)
    if barrier.frozen_input:
        assert g is not None and u is not None
        xdot = f(x) + (g(x) @ u.unsqueeze(-1)).squeeze(-1)
    else:
        xdot = f(x)
    psis = [barrier.h(x)]
    for i in range(1, barrier.relative_degree):
        psis.append(_lie(psis[-1], x, xdot) + barrier.kappa(i, psis[-1]))
    return psis


def affine_condition(
    barrier: Barrier, f: Dynamics, g: Dynamics, x: Tensor, u_ref: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """The barrier's input condition ``a(x) + b(x) . u >= 0``.

    Args:
        barrier: The barrier.
        f: Drift ``(..., nx) -> (..., nx)``.
        g: Input matrix ``(..., nx) -> (..., nx, nu)``.
        x: States ``(..., nx)``.
        u_ref: Linearisation point ``(..., nu)`` for ``frozen_input`` barriers
            (default zero); unused otherwise.

    Returns:
        ``a`` of shape ``(...)`` and ``b`` of shape ``(..., nu)``, detached.
    """
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        gx = g(x)
        if barrier.frozen_input:
            u = torch.zeros(gx.shape[:-2] + gx.shape[-1:], dtype=x.dtype) if u_ref is None else u_ref
            u = u.detach().to(x.dtype).requires_grad_(True)
            psis = psi_sequence(barrier, f, x, g, u)
            xdot = f(x) + (gx @ u.unsqueeze(-1)).squeeze(-1)
            last = _lie(psis[-1], x, xdot) + barrier.kappa(barrier.relative_degree, psis[-1])
            (b,) = torch.autograd.grad(last.sum(), u)
            a = last - (b * u).sum(-1)
            return a.detach(), b.detach()
        psis = psi_sequence(barrier, f, x)
        (grad,) = torch.autograd.grad(psis[-1].sum(), x, create_graph=False, retain_graph=True)
        lf = (grad * f(x)).sum(-1)
        lg = (grad.unsqueeze(-2) @ gx).squeeze(-2)
        a = lf + barrier.kappa(barrier.relative_degree, psis[-1])
        return a.detach(), lg.detach()


def affine_conditions(
    barriers: Sequence[Barrier], f: Dynamics, g: Dynamics, x: Tensor, u_ref: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Every barrier's value and input condition at once (eager torch).

    Args:
        barriers: ``m >= 1`` barriers.
        f: Drift ``(..., nx) -> (..., nx)``.
        g: Input matrix ``(..., nx) -> (..., nx, nu)``.
        x: States ``(..., nx)``.
        u_ref: Linearisation point ``(..., nu)`` for ``frozen_input`` barriers.

    Returns:
        ``h (..., m)`` (the barrier values ``psi_0``), ``a (..., m)`` and
        ``b (..., m, nu)`` with ``a + b u >= 0`` the conditions; detached.
    """
    x = x.detach()
    hs, as_, bs = [], [], []
    for barrier in barriers:
        with torch.no_grad():
            hs.append(barrier.h(x))
        a, b = affine_condition(barrier, f, g, x, u_ref)
        as_.append(a)
        bs.append(b)
    return torch.stack(hs, -1), torch.stack(as_, -1), torch.stack(bs, -2)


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
