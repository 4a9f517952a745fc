"""Backup-set control barrier functions: implicit barriers from a rollout of a backup controller.

Construction (Gurriet et al., "Scalable safety-critical control of robotic
systems", Proc. IEEE 2020; Chen, Jankovic, Santillo, Ames, "Backup control
barrier functions: formulation and comparative study", CDC 2021). Given a
control-affine system ``x_dot = f(x) + g(x) u``, a smooth backup controller
``pi_b(x)`` inside the input box, a backup set ``S = {h_S(x) >= 0}`` that
``pi_b`` keeps forward invariant and the safety constraints ``l(x) >= 0``, let
``phi_b(tau, x)`` be the flow of the closed loop ``f + g pi_b``. The set::

    C_I = {x : l(phi_b(tau, x)) >= 0 for tau in [0, T],  h_S(phi_b(T, x)) >= 0}

is controlled invariant: from any ``x`` in it, ``pi_b`` stays safe for ``T``
and then stays in ``S``, which is safe. Each ``h_tau(x) = l(phi_b(tau, x))``
and ``h_T(x) = h_S(phi_b(T, x))`` is an *implicit* barrier; its gradient is the
sensitivity ``d phi_b / dx`` of the backup trajectory, and the filter imposes
``dh/dx (f(x) + g(x) u) >= -alpha h`` for each, an affine condition ``a + b u >= 0``.

Here the flow is the explicit Euler rollout ``x_{k+1} = x_k + (f(x_k) + g(x_k)
pi_b(x_k)) dt`` (the plants of this package are Euler-discretised with the same
step), the constraints are sampled at the rollout steps ``k = sample_every,
2 sample_every, ... <= steps`` (every component of ``l`` separately), the
terminal barrier is ``h_S(x_steps)``, every barrier is tightened by ``margin``
(``h - margin``), and the gradients of all of them come from one reverse pass of
torch autograd in float64 (the state replicated once per barrier and the
diagonal summed, so one backward gives every row; faster than
``torch.func.jacrev`` + ``vmap`` per single state on the tested cases).

What holds and what weakens it:

- The terminal condition holds under ``u = pi_b(x)`` whenever ``h_S`` is a CBF
  of gain ``alpha`` for the closed loop (its time derivative along the backup
  flow is that of ``h_S`` at ``phi_b(T, x)``). An intermediate condition holds
  under ``pi_b`` where ``d/dtau l(phi_b(tau, x)) >= -alpha l``: it fails only
  where the backup trajectory approaches a constraint fast relative to its
  distance, so ``alpha`` must not be too small. The QP is therefore feasible
  near the boundary of ``C_I`` for a well-chosen ``alpha``, not unconditionally.
  Measured on the unicycle (constant full turn, 16 steps, 3 head-on and 40 task
  starts, 32 of them in ``C_I``, 60 steps of a straight nominal): ``alpha = 5``
  left 3 episodes with an infeasible step (none collided), ``alpha = 10`` and
  ``20`` none; the minimum clearance was 0.037-0.055 m in every setting.
- ``l`` is enforced only at the sampled steps: between them the trajectory may
  dip below zero by up to ``O(|x_dot| dt sample_every)``; ``margin`` absorbs it.
- The Euler rollout is not the continuous flow and the plant is stepped with a
  held input: the sensitivity is exact for the Euler rollout, and the
  continuous-time invariance argument holds only up to ``O(dt)``; ``margin``
  absorbs that too (tighten, then measure).
- Between two plant steps the conditions are imposed at the current state
  only; a sampled-data margin (``qp_margin`` of the filter, or ``margin`` here)
  covers the drift during one step.

Cost: eager torch, no compiled path. One ``__call__`` on the unicycle (16 steps,
5 barriers, one torch thread) takes a median ~3 ms with ``gradient="replicate"``
and ~6.5 ms with ``"jacrev"``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from wrappers.cbf.barrier import Dynamics, control_affine_rate

__all__ = ["BackupConditions", "BackupSet", "Gradient"]

#: How the implicit barriers' gradients are computed: ``"replicate"`` (one backward over
#: ``m`` copies of the state, summed diagonal) or ``"jacrev"`` (``torch.func.jacrev`` + ``vmap``).
Gradient = Literal["replicate", "jacrev"]


def _finite_positive(name: str, value: object, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ValueError(f"{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def _positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class BackupSet:
    """A backup controller, its invariant backup set, the safety constraints and the rollout settings.

    Attributes:
        controller: Backup controller ``pi_b``, batch-first torch ``(..., nx) -> (..., nu)``;
            smooth (its derivative enters the sensitivity) and inside the input box
            (it is not clipped in the rollout: a clip would make the gradient vanish).
        safety: Safety constraints ``l``, ``(..., nx) -> (..., nc)`` or ``(...)`` (one
            constraint); ``l(x) >= 0`` is safe, in the constraints' own units (m for a distance).
        terminal: Backup set ``h_S``, ``(..., nx) -> (...)``; ``h_S(x) >= 0`` must be forward
            invariant under ``pi_b`` and inside ``{l >= 0}``.
        dt: Euler step of the rollout in s, ``> 0`` (use the plant's step).
        steps: Rollout length; the horizon is ``T = steps * dt`` s. ``>= 1``.
        sample_every: Every ``sample_every``-th rollout step ``k`` (``k = sample_every,
            2 sample_every, ... <= steps``) gives one implicit barrier per constraint;
            ``1 <= sample_every <= steps``.
        alpha: Linear class-K gain in 1/s of every condition ``h_dot >= -alpha h``, ``> 0``.
        margin: Tightening ``h - margin`` of every implicit barrier, in the units of ``l``
            and ``h_S``, ``>= 0``. It absorbs the Euler rollout, the finite sample grid
            and the held input between plant steps.
    """

    controller: Callable[[Tensor], Tensor]
    safety: Callable[[Tensor], Tensor]
    terminal: Callable[[Tensor], Tensor]
    dt: float
    steps: int
    sample_every: int = 1
    alpha: float = 5.0
    margin: float = 0.0

    def __post_init__(self) -> None:
        for name in ("controller", "safety", "terminal"):
            if not callable(getattr(self, name)):
                raise ValueError(f"{name} must be a callable on torch states (..., nx), got {getattr(self, name)!r}")
        object.__setattr__(self, "dt", _finite_positive("dt", self.dt))
        object.__setattr__(self, "steps", _positive_int("steps", self.steps))
        object.__setattr__(self, "sample_every", _positive_int("sample_every", self.sample_every))
        if self.sample_every > self.steps:
            raise ValueError(f"sample_every must be <= steps ({self.steps}), got {self.sample_every}")
        object.__setattr__(self, "alpha", _finite_positive("alpha", self.alpha))
        object.__setattr__(self, "margin", _finite_positive("margin", self.margin, allow_zero=True))

    @property
    def horizon(self) -> float:
        """``T = steps * dt`` in s."""
        return self.steps * self.dt

    @property
    def sample_steps(self) -> tuple[int, ...]:
        """The rollout steps ``k_j`` whose constraints become barriers."""
        return tuple(range(self.sample_every, self.steps + 1, self.sample_every))


def _bounds(name: str, value: Sequence[float] | np.ndarray | None, nu: int) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (nu,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite with shape ({nu},), got {arr.tolist()}")
    return arr


class BackupConditions:
    """The backup-set CBF conditions ``(h, a, b)``: the call contract of :class:`~wrappers.cbf.BarrierConditions`.

    Args:
        f: Drift ``(..., nx) -> (..., nx)``, torch, differentiable.
        g: Input matrix ``(..., nx) -> (..., nx, nu)``, torch, differentiable.
        backup_set: The :class:`BackupSet`.
        nx: State dimension, ``>= 1``.
        nu: Input dimension, ``>= 1``.
        u_low: Lower input bounds ``(nu,)`` that :meth:`backup_action` clips to (optional).
        u_high: Upper input bounds ``(nu,)`` (optional; both or neither).
        gradient: ``"replicate"`` (default, faster per single state) or ``"jacrev"``.

    Attributes:
        m: Number of conditions: ``len(sample_steps) * nc + 1`` (the terminal one last).
        names: One label per condition (``"l{c}@k{k}"`` and ``"terminal@k{steps}"``).
        backend: Always ``"torch"`` (eager autograd; there is no compiled path).
        fallback_reason: Why the last call returned a marked-infeasible answer instead of
            the conditions (a non-finite state, rollout or gradient), else ``None``.

    Raises:
        ValueError: a non-:class:`BackupSet`, bad dimensions or bounds, an unknown
            ``gradient``, or ``f``, ``g``, ``controller``, ``safety`` or ``terminal``
            returning the wrong shape at the zero state (the message names which).
    """

    backend = "torch"

    def __init__(
        self,
        f: Dynamics,
        g: Dynamics,
        backup_set: BackupSet,
        nx: int,
        nu: int,
        u_low: Sequence[float] | np.ndarray | None = None,
        u_high: Sequence[float] | np.ndarray | None = None,
        gradient: Gradient = "replicate",
    ) -> None:
        if not isinstance(backup_set, BackupSet):
            raise ValueError(f"backup_set must be a BackupSet, got {type(backup_set).__name__}")
        if not callable(f) or not callable(g):
            raise ValueError("f and g must be callables (..., nx) -> (..., nx) and (..., nx) -> (..., nx, nu)")
        self.nx, self.nu = _positive_int("nx", nx), _positive_int("nu", nu)
        if gradient not in ("replicate", "jacrev"):
            raise ValueError(f"gradient must be 'replicate' or 'jacrev', got {gradient!r}")
        if (u_low is None) != (u_high is None):
            raise ValueError("u_low and u_high must be given together")
        self.u_low, self.u_high = _bounds("u_low", u_low, self.nu), _bounds("u_high", u_high, self.nu)
        if self.u_low is not None and self.u_high is not None and np.any(self.u_low > self.u_high):
            raise ValueError(f"u_low must be <= u_high, got {self.u_low.tolist()}, {self.u_high.tolist()}")
        self.f, self.g, self.backup_set, self.gradient = f, g, backup_set, gradient
        self.nc = self._check_shapes()
        ks = backup_set.sample_steps
        self.m = len(ks) * self.nc + 1
        self.names = (*(f"l{c}@k{k}" for k in ks for c in range(self.nc)), f"terminal@k{backup_set.steps}")
        self.fallback_reason: str | None = None

    # --- set-up ------------------------------------------------------------------------------------------------------
    def _check_shapes(self) -> int:
        """Evaluate every function once at the zero state; return ``nc``."""
        x = torch.zeros(1, self.nx, dtype=torch.float64)
        want = {"f": (1, self.nx), "g": (1, self.nx, self.nu), "controller": (1, self.nu), "terminal": (1,)}
        fns = {"f": self.f, "g": self.g, "controller": self.backup_set.controller, "terminal": self.backup_set.terminal}
        with torch.no_grad():
            for name, fn in fns.items():
                try:
                    shape = tuple(fn(x).shape)
                except Exception as exc:  # any failure on a well-formed state means a bad function
                    raise ValueError(f"{name} failed on a state batch of shape (1, {self.nx}): {exc}") from exc
                if shape != want[name]:
                    raise ValueError(f"{name} must map (1, {self.nx}) to {want[name]}, got {shape}")
            shape = tuple(self.backup_set.safety(x).shape)
        if shape == (1,):
            return 1
        if len(shape) == 2 and shape[0] == 1 and shape[1] >= 1:
            return shape[1]
        raise ValueError(f"safety must map (1, {self.nx}) to (1,) or (1, nc), got {shape}")

    # --- the implicit barriers ---------------------------------------------------------------------------------------
    def _euler(self, x: Tensor) -> Iterator[Tensor]:
        """The backup trajectory's states ``x_1 .. x_steps`` (each ``(..., nx)``) from ``x (..., nx)``."""
        for _ in range(self.backup_set.steps):
            x = x + control_affine_rate(self.f(x), self.g(x), self.backup_set.controller(x)) * self.backup_set.dt
            yield x

    def _barriers(self, x0: Tensor) -> Tensor:
        """All implicit barriers ``(..., m)`` (tightened) of states ``(..., nx)``: one Euler rollout."""
        bs = self.backup_set
        samples = set(bs.sample_steps)
        out: list[Tensor] = []
        x = x0
        for k, x in enumerate(self._euler(x0), start=1):
            if k in samples:
                lk = bs.safety(x)
                out.append(lk.unsqueeze(-1) if self.nc == 1 and lk.dim() == x.dim() - 1 else lk)
        out.append(bs.terminal(x).unsqueeze(-1))
        return torch.cat(out, dim=-1) - bs.margin

    def rollout(self, x: np.ndarray | Tensor) -> np.ndarray:
        """The backup trajectory ``(steps + 1, nx)`` from one state ``(nx,)`` (the Euler rollout, for inspection)."""
        xt = torch.as_tensor(np.asarray(x, dtype=np.float64)).reshape(self.nx)
        with torch.no_grad():
            return torch.stack([xt, *self._euler(xt)]).numpy()

    def gradients(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The implicit barriers ``h (m,)`` and their gradients ``dh/dx (m, nx)`` (the sensitivity) at ``x (nx,)``.

        Raises:
            ValueError: ``x`` of the wrong shape.
        """
        xt = torch.as_tensor(self._check("x", x, self.nx))[None]
        h, dh = self._values_and_gradients(xt)
        return h[0].numpy(), dh[0].numpy()

    def _values_and_gradients(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``h (B, m)`` and ``dh/dx (B, m, nx)`` at states ``(B, nx)``."""
        if self.gradient == "jacrev":

            def one(xi: Tensor) -> tuple[Tensor, Tensor]:
                hi = self._barriers(xi)
                return hi, hi

            jac, h = torch.func.vmap(torch.func.jacrev(one, has_aux=True))(x)
            return h.detach(), jac.detach()
        # One backward for every row: copy j of the state feeds only barrier j through the diagonal.
        xr = x.detach().unsqueeze(1).expand(-1, self.m, -1).clone().requires_grad_(True)
        with torch.enable_grad():
            hr = self._barriers(xr)  # (B, m copies, m)
            diag = torch.diagonal(hr, dim1=1, dim2=2)  # (B, m)
            (grad,) = torch.autograd.grad(diag.sum(), xr)
        return diag.detach(), grad

    def _evaluate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(h, a, b)`` for a batch ``(B, nx)``; rows that are not finite are marked infeasible."""
        n = x.shape[0]
        h_out = np.full((n, self.m), -math.inf)
        a_out = np.full((n, self.m), -math.inf)
        b_out = np.zeros((n, self.m, self.nu))
        self.fallback_reason = None
        ok = np.all(np.isfinite(x), axis=1)
        if not ok.all():
            self.fallback_reason = "non-finite state"
        if ok.any():
            xt = torch.as_tensor(x[ok])
            h, dh = self._values_and_gradients(xt)
            with torch.no_grad():
                a = (dh @ self.f(xt).unsqueeze(-1)).squeeze(-1) + self.backup_set.alpha * h
                b = dh @ self.g(xt)
            h_np, a_np, b_np = h.numpy(), a.numpy(), b.numpy()
            # A non-finite rollout or gradient would reach the QP as NaN: mark the state infeasible instead.
            fin = np.isfinite(h_np).all(1) & np.isfinite(a_np).all(1) & np.isfinite(b_np).all((1, 2))
            if not fin.all():
                self.fallback_reason = "non-finite backup rollout or sensitivity"
            idx = np.flatnonzero(ok)[fin]
            h_out[idx], a_out[idx], b_out[idx] = h_np[fin], a_np[fin], b_np[fin]
        return h_out, a_out, b_out

    # --- the BarrierConditions contract ------------------------------------------------------------------------------
    def __call__(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate at one state.

        Args:
            x: State ``(nx,)``.
            u_ref: Ignored (the conditions are affine in ``u``); shape ``(nu,)``.

        Returns:
            ``h (m,)``, ``a (m,)``, ``b (m, nu)`` float64; never NaN. At a non-finite state,
            rollout or gradient: ``h = a = -inf`` and ``b = 0`` (no input satisfies the
            conditions; a filter reports it as infeasible) and ``fallback_reason`` says why.

        Raises:
            ValueError: ``x`` or ``u_ref`` of the wrong shape.
        """
        x = self._check("x", x, self.nx)
        self._check("u_ref", u_ref, self.nu)
        h, a, b = self._evaluate(x[None])
        return h[0], a[0], b[0]

    def batch(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate at ``x (B, nx)`` (``u_ref (B, nu)`` ignored) -> ``h (B, m)``, ``a (B, m)``, ``b (B, m, nu)``."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.nx:
            raise ValueError(f"x must have shape (B, {self.nx}), got {x.shape}")
        u = np.asarray(u_ref, dtype=np.float64)
        if u.shape != (x.shape[0], self.nu):
            raise ValueError(f"u_ref must have shape ({x.shape[0]}, {self.nu}), got {u.shape}")
        return self._evaluate(x)

    def backup_action(self, x: np.ndarray) -> np.ndarray:
        """The backup controller's input ``(nu,)`` at state ``(nx,)``, clipped to the box if bounds were given.

        Never NaN: non-finite entries become 0 (then clipped), so a filter can always apply it.
        """
        x = self._check("x", x, self.nx)
        with torch.no_grad():
            u = self.backup_set.controller(torch.as_tensor(x)[None])[0].numpy().astype(np.float64)
        u = np.where(np.isfinite(u), u, 0.0)
        if self.u_low is not None and self.u_high is not None:
            u = np.clip(u, self.u_low, self.u_high)
        return u

    @staticmethod
    def _check(name: str, value: object, size: int) -> np.ndarray:
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != (size,):
            raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
        return arr
