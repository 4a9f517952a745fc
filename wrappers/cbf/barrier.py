"""Barrier functions and the higher-order CBF construction.

A barrier ``h(x) >= 0`` of relative degree ``rho`` on ``x_dot = f(x) + g(x) u``
is turned into one affine input condition (the higher-order CBF of Xiao and
Belta, with extended class-K functions ``kappa_i``)::

    psi_0 = h
    psi_i = d/dt psi_{i-1} + kappa_i(psi_{i-1})              (1 <= i < rho)
    L_f psi_{rho-1} + L_g psi_{rho-1} u + kappa_rho(psi_{rho-1}) >= 0

All Lie derivatives come from torch autograd of the supplied ``f`` and ``g``, so
any differentiable control-affine system works. This module imports neither
``safe_nav_envs`` nor ``agents``.

:func:`affine_condition` / :func:`affine_conditions` evaluate it with eager
torch autograd, batch first: the reference, and the fallback of the compiled
:class:`wrappers.cbf.conditions.BarrierConditions`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from wrappers.cbf.checks import check_on_batches

__all__ = [
    "Barrier",
    "ClassK",
    "Dynamics",
    "affine_condition",
    "affine_conditions",
    "check_relative_degree",
    "control_affine_rate",
    "disturbance_projections",
    "input_gains",
    "psi_sequence",
]

#: A Lie derivative ``L_g psi (..., nu)`` counts as zero where every entry is within this fraction
#: of the size of the sum it comes from (``|grad psi| |g|``), plus :data:`_ZERO_ABS`: rounding, not input.
_ZERO_REL = 1e-9
_ZERO_ABS = 1e-12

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


def check_dynamics(f: Dynamics, g: Dynamics, nx: int, nu: int) -> None:
    """Evaluate ``f`` and ``g`` at zero states of batches 1 and 2 and check their shapes and finiteness.

    Raises:
        ValueError: naming ``f`` or ``g``: it fails, returns the wrong shape or a non-finite value.
    """
    check_on_batches("f", f, nx, (nx,), lambda batch: (batch, nx))
    check_on_batches("g", g, nx, (nx,), lambda batch: (batch, nx, nu))


def control_affine_rate(fx: Tensor, gx: Tensor, u: Tensor) -> Tensor:
    """``x_dot = f(x) + g(x) u`` from evaluated ``fx (..., nx)``, ``gx (..., nx, nu)`` and ``u (..., nu)``."""
    return fx + (gx @ u.unsqueeze(-1)).squeeze(-1)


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
        xdot = control_affine_rate(f(x), g(x), u)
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
            xdot = control_affine_rate(f(x), gx, u)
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


def input_gains(barrier: Barrier, f: Dynamics, g: Dynamics, x: Tensor, orders: int) -> tuple[Tensor, Tensor]:
    """``L_g psi_i(x)`` of the first ``orders`` HOCBF functions, and whether each is zero up to rounding.

    ``psi_i`` as :func:`psi_sequence` (along ``f``, with the barrier's class-K functions), past
    ``psi_{rho-1}`` continued by the plain Lie derivative ``psi_{i+1} = L_f psi_i`` (which has the
    same ``L_g`` as any ``psi_{i+1}`` once the lower ones vanish). ``frozen_input`` is ignored.

    Args:
        barrier: The barrier.
        f: Drift ``(..., nx) -> (..., nx)``.
        g: Input matrix ``(..., nx) -> (..., nx, nu)``.
        x: States ``(P, nx)``.
        orders: How many ``psi_i`` (``i = 0 .. orders - 1``), ``>= 1``.

    Returns:
        ``L_g psi_i`` ``(orders, P, nu)`` and ``zero (orders, P)`` bool: every entry within
        ``1e-9 (|grad psi_i| |g|) + 1e-12`` of 0 (NaN where an entry is not finite), detached.
    """
    x = x.detach().requires_grad_(True)
    gains, zeros = [], []
    with torch.enable_grad():
        fx, gx = f(x), g(x)
        psi = barrier.h(x)
        for i in range(orders):
            if psi.requires_grad:
                (grad,) = torch.autograd.grad(psi.sum(), x, create_graph=i + 1 < orders, allow_unused=True)
            else:
                grad = None
            grad = torch.zeros_like(x) if grad is None else grad
            terms = grad.unsqueeze(-1) * gx  # (P, nx, nu); elementwise (a batched matmul this small pays for threads)
            lg, size = terms.sum(-2), terms.abs().sum(-2)
            gains.append(lg.detach())
            zeros.append((lg.abs() <= _ZERO_REL * size + _ZERO_ABS).all(-1).detach())
            if i + 1 < orders:
                lf = (grad * fx).sum(-1)
                psi = lf + barrier.kappa(i + 1, psi) if i + 1 < barrier.relative_degree else lf
    return torch.stack(gains), torch.stack(zeros)


def _order_name(i: int) -> str:
    return "h" if i == 0 else f"psi_{i}"


def check_relative_degree(
    barrier: Barrier, f: Dynamics, g: Dynamics, x: Tensor, u_ref: Tensor | None = None, max_order: int = 6
) -> None:
    """Refuse a barrier whose declared relative degree ``rho`` its conditions contradict at the probe states ``x``.

    ``L_g psi_i`` must vanish for ``i < rho - 1`` (the HOCBF construction drops it: an input that
    already moves ``psi_i`` is not constrained by the condition) and ``L_g psi_{rho-1}`` (the
    condition's ``b``) must not vanish at every probe state (the input would never appear in the
    condition, which the QP then cannot satisfy). A lower-order term is a contradiction where it is
    non-zero at *any* probe state; the condition's term only where it is zero at *all* of them, so a
    barrier whose ``b`` vanishes on a set of measure zero (the unicycle's eq. 9 barrier on the line
    where the car heads at the obstacle) is accepted from generic probe states. Probe states where a
    term is not finite are no evidence either way; with none left the check passes.

    ``frozen_input`` barriers (the paper's eq. 10) take every order along ``f + g u`` with ``u``
    held constant and linearise the last one in ``u``: the lower orders may depend on the input by
    construction (eq. 10's thrust is in ``psi_2``), so only the condition's ``b = d psi_rho / du``
    at ``(x, u_ref)`` is checked, that it is not zero at every probe.

    Args:
        barrier: The barrier.
        f: Drift ``(..., nx) -> (..., nx)``.
        g: Input matrix ``(..., nx) -> (..., nx, nu)``.
        x: Probe states ``(P, nx)``, from the domain where ``f``, ``g`` and ``h`` are valid.
        u_ref: Inputs ``(P, nu)``, the linearisation points of a ``frozen_input`` barrier (default zero).
        max_order: How far past ``rho`` to look for the order where the input appears, for the message.

    Raises:
        ValueError: naming the barrier, the term found non-zero (or zero everywhere) and the
            relative degree the probe states show.
    """
    rho, name = barrier.relative_degree, barrier.name
    if barrier.frozen_input:
        _, b = affine_condition(barrier, f, g, x, u_ref)
        ok = torch.isfinite(b).all(-1)
        if ok.any() and bool((b[ok] == 0).all()):
            raise ValueError(
                f"Barrier {name!r} (frozen_input): declared relative degree {rho}, but its condition does not "
                f"depend on the input at any of the {int(ok.sum())} probe states (b = d psi_{rho} / du = 0): the "
                "input appears at a higher order; raise relative_degree"
            )
        return
    gains, zero = input_gains(barrier, f, g, x, rho)
    finite = torch.isfinite(gains).all(-1)  # (rho, P)
    for i in range(rho - 1):
        bad = finite[i] & ~zero[i]
        if bool(bad.any()):
            at = x[int(torch.nonzero(bad)[0, 0])].tolist()
            raise ValueError(
                f"Barrier {name!r}: declared relative degree {rho}, but L_g {_order_name(i)} != 0 at "
                f"{int(bad.sum())} of {int(finite[i].sum())} probe states (e.g. x = {at}): relative degree {i + 1}"
            )
    top = finite[rho - 1]
    if bool(top.any()) and bool(zero[rho - 1][top].all()):
        found = _found_degree(barrier, f, g, x, rho, max_order)
        raise ValueError(
            f"Barrier {name!r}: declared relative degree {rho}, but L_g {_order_name(rho - 1)} = 0 at every one "
            f"of the {int(top.sum())} probe states (the input never appears in its condition): {found}"
        )


def _found_degree(barrier: Barrier, f: Dynamics, g: Dynamics, x: Tensor, rho: int, max_order: int) -> str:
    """``"relative degree r"`` for the first order past ``rho`` whose ``L_g`` is non-zero at some probe state."""
    gains, zero = input_gains(barrier, f, g, x, rho + max_order)
    finite = torch.isfinite(gains).all(-1)
    for i in range(rho, rho + max_order):
        if bool((finite[i] & ~zero[i]).any()):
            return f"relative degree {i + 1}"
    return f"the input does not appear up to order {rho + max_order} (relative degree > {rho + max_order})"


def disturbance_projections(
    barriers: Sequence[Barrier], f: Dynamics, g: Dynamics, x: Tensor, matrix: Tensor, u_ref: Tensor | None = None
) -> Tensor:
    """Eager torch: ``grad psi_{rho-1}(x)^T D`` of every barrier: what a disturbance ``D d`` adds to its condition.

    The highest order ``psi_{rho-1}`` (for ``frozen_input`` barriers: along ``f + g u_ref``) is the
    function whose rate the condition bounds; :mod:`wrappers.cbf.robust` turns the projections into
    the tightening (the reference of the compiled :class:`~wrappers.cbf.conditions.BarrierConditions`).

    Args:
        barriers: ``m >= 1`` barriers.
        f: Drift ``(..., nx) -> (..., nx)``.
        g: Input matrix ``(..., nx) -> (..., nx, nu)``.
        x: States ``(..., nx)``.
        matrix: ``D (nx, nd)``.
        u_ref: Inputs ``(..., nu)`` held constant by ``frozen_input`` barriers (default zero).

    Returns:
        ``(..., m, nd)``, detached.
    """
    x = x.detach().requires_grad_(True)
    out = []
    with torch.enable_grad():
        for barrier in barriers:
            if barrier.frozen_input:
                gx = g(x)
                u = torch.zeros(gx.shape[:-2] + gx.shape[-1:], dtype=x.dtype) if u_ref is None else u_ref
                psis = psi_sequence(barrier, f, x, g, u.detach().to(x.dtype))
            else:
                psis = psi_sequence(barrier, f, x)
            (grad,) = torch.autograd.grad(psis[-1].sum(), x)
            out.append(grad @ matrix.to(x.dtype))
    return torch.stack(out, -2).detach()
