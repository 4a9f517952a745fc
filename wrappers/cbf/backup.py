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

Verification (the discrete-time guarantee). The filter does not rely on the
sampled conditions alone: :meth:`BackupConditions.accepts` rolls the backup out
from the state the candidate input leads to (one Euler step of the model) and
checks every step ``k = 0 .. steps`` (not only the sampled ones) and the backup
set; a filter with ``infeasible_fallback="backup"`` applies ``pi_b(x)`` instead of
an input that fails it. By induction, on a plant that *is* the Euler model: if
the backup trajectory from ``x_t`` is safe and ends in ``S`` (``x_t`` is
*certified*), then either the applied input leads to a certified ``x_{t+1}``, or
``pi_b`` is applied and ``x_{t+1}`` continues that safe backup trajectory; and
from a point of a backup trajectory the same holds again. So every state of the
closed loop is safe for every nominal input, as long as ``S`` is invariant under
the Euler closed loop and inside the safe set (the tasks check theirs,
DECISIONS.md#backup-cbf-defaults). The guarantee is the model's: a plant that
differs from it (disturbances, another integrator) needs margins.

Robustness (``disturbance``: an additive ``D d``, ``||d|| <= d_max``; :mod:`wrappers.cbf.robust`,
:mod:`wrappers.cbf.backup_drift`). Three tightenings, all in this class so that every filter path
and both backends get them: (1) every sampled value and the backup set's value are lowered by
``d_max`` times their first-order *drift*, the worst case over the disturbed backup trajectory
(Gurriet et al. 2020; Chen et al. 2021; exact for the unicycle, a first-order heuristic for the
quadrotor, :mod:`wrappers.cbf.backup_drift`), so ``h_j <- h_j - d_max drift_j`` and with it
``a_j <- a_j - alpha d_max drift_j``; (2) each condition's instantaneous term, ``a_j <- a_j -
d_max ||grad h_j^T D||`` (and the input-to-state-safe ``||grad h_j^T D||^2 / epsilon``), the
gradient's projections propagated as ``nd`` extra forward directions beside ``[f g]``; (3) the
verification and the certificate (:meth:`BackupConditions.accepts`, :meth:`~BackupConditions.lowest`)
use the drifted values, the verification with the next state itself off by up to ``dt d_max``
along ``D``. With tightening the backup input no longer satisfies the conditions by construction:
an infeasible QP or an uncertified input gets the backup action (flagged, never NaN), as
without. ``disturbance=None`` runs the nominal code, untouched.

Cost: the rollout and its sensitivity run as generated, compiled C
(:mod:`wrappers.cbf.native`; ``backend="auto"``): ~20 us per call for the
quadrotor's 40 steps. ``backend="torch"`` (or no C compiler) is eager
autograd, ~3 ms for 16 unicycle steps (``gradient="replicate"``) and ~6.5 ms
with ``"jacrev"`` (DECISIONS.md#backup-cbf-speed).
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from wrappers.cbf.backup_drift import drift_rows
from wrappers.cbf.backup_set import BackupSet, _positive_int
from wrappers.cbf.barrier import Dynamics, control_affine_rate
from wrappers.cbf.conditions import Backend
from wrappers.cbf.native import NativeUnavailableError, RolloutKernel, build_kernel
from wrappers.cbf.robust import Disturbance

__all__ = ["BackupConditions", "BackupSet", "Gradient", "trajectory_lowest"]

#: How the implicit barriers' gradients are computed: ``"replicate"`` (one backward over
#: ``m`` copies of the state, summed diagonal) or ``"jacrev"`` (``torch.func.jacrev`` + ``vmap``).
Gradient = Literal["replicate", "jacrev"]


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
        gradient: Eager path only: ``"replicate"`` (default, faster per single state) or ``"jacrev"``.
        backend: ``"auto"`` / ``"compiled"`` (generated C, :mod:`wrappers.cbf.native`; falls back to
            eager torch with a warning if it cannot be built or disagrees with autograd at
            ``probe_states``) or ``"torch"`` (eager autograd every call).
        probe_states: States ``(P, nx)`` at which the compiled code is checked against eager
            autograd; default 16 standard-normal states (seed 0).
        disturbance: Tighten against this additive disturbance (module docstring, "Robustness");
            ``None`` (default): the nominal conditions. :meth:`with_disturbance` makes a tightened
            copy that shares the compiled kernel.

    Attributes:
        m: Number of conditions: ``len(sample_steps) * nc + nt`` (the terminal ones last).
        names: One label per condition (``"l{c}@k{k}"`` and ``"terminal@k{steps}"``, numbered when ``nt > 1``).
        backend: ``"compiled"`` or ``"torch"``, the path in use.
        fallback_reason: Why the last call returned a marked-infeasible answer (a non-finite
            state, rollout or gradient), or, before any call, why the compiled path is not in
            use; else ``None``.

    Raises:
        ValueError: a non-:class:`BackupSet`, bad dimensions or bounds, an unknown
            ``gradient`` or ``backend``, or ``f``, ``g``, ``controller``, ``safety`` or
            ``terminal`` returning the wrong shape at the zero state (the message names which).
    """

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
        backend: Backend = "auto",
        probe_states: np.ndarray | None = None,
        disturbance: Disturbance | None = None,
    ) -> None:
        if not isinstance(backup_set, BackupSet):
            raise ValueError(f"backup_set must be a BackupSet, got {type(backup_set).__name__}")
        if not callable(f) or not callable(g):
            raise ValueError("f and g must be callables (..., nx) -> (..., nx) and (..., nx) -> (..., nx, nu)")
        self.nx, self.nu = _positive_int("nx", nx), _positive_int("nu", nu)
        if gradient not in ("replicate", "jacrev"):
            raise ValueError(f"gradient must be 'replicate' or 'jacrev', got {gradient!r}")
        if backend not in ("auto", "compiled", "torch"):
            raise ValueError(f"backend must be 'auto', 'compiled' or 'torch', got {backend!r}")
        if (u_low is None) != (u_high is None):
            raise ValueError("u_low and u_high must be given together")
        self.u_low, self.u_high = _bounds("u_low", u_low, self.nu), _bounds("u_high", u_high, self.nu)
        if self.u_low is not None and self.u_high is not None and np.any(self.u_low > self.u_high):
            raise ValueError(f"u_low must be <= u_high, got {self.u_low.tolist()}, {self.u_high.tolist()}")
        self.f, self.g, self.backup_set, self.gradient = f, g, backup_set, gradient
        self.nc = _rows("safety", self._shape_check(), self.nx)
        self.nt = _rows("terminal", self._terminal_shape, self.nx)
        ks = backup_set.sample_steps
        self.m = len(ks) * self.nc + self.nt
        self.names = (
            *(f"l{c}@k{k}" for k in ks for c in range(self.nc)),
            *(f"terminal{'' if self.nt == 1 else c}@k{backup_set.steps}" for c in range(self.nt)),
        )
        self.fallback_reason: str | None = None
        self._kernel: RolloutKernel | None = None
        if backend == "torch":
            self.fallback_reason = "backend='torch' requested"
        else:
            try:
                bs = backup_set
                self._kernel = build_kernel(
                    f, g, bs.controller, bs.safety, bs.terminal, self.nx, self.nu, self.nc, self.nt, bs.dt
                )
                self._validate(probe_states)
            except NativeUnavailableError as exc:
                self._kernel = None
                self.fallback_reason = str(exc)
                warnings.warn(
                    f"BackupConditions: using eager torch autograd (slow) because {exc}", RuntimeWarning, stacklevel=2
                )
        self.backend = "compiled" if self._kernel is not None else "torch"
        self._probe_states = probe_states
        self.disturbance: Disturbance | None = None
        if disturbance is not None:
            self._set_disturbance(disturbance)

    def with_disturbance(self, disturbance: Disturbance | None) -> BackupConditions:
        """A copy tightened against ``disturbance`` (``None``: nominal), sharing the compiled kernel.

        Raises:
            ValueError: ``disturbance`` is not a :class:`~wrappers.cbf.robust.Disturbance` with ``nx`` rows.
        """
        out = copy.copy(self)
        out.disturbance = None
        if disturbance is not None:
            out._set_disturbance(disturbance)
        return out

    def _set_disturbance(self, disturbance: Disturbance) -> None:
        if not isinstance(disturbance, Disturbance) or disturbance.nx != self.nx:
            raise ValueError(f"disturbance must be a Disturbance with a ({self.nx}, nd) matrix, got {disturbance!r}")
        self.disturbance = disturbance
        if self._kernel is not None:
            self._validate_robust(self._probe_states)

    def _validate_robust(self, probe_states: np.ndarray | None) -> None:
        """The compiled disturbed rollout against eager autograd at the probe states (raises if it disagrees)."""
        xs = np.random.default_rng(0).standard_normal((16, self.nx)) if probe_states is None else probe_states
        xs = np.asarray(xs, dtype=np.float64)
        got = (*self._robust_raw(xs, compiled=True), self._robust_lowest(xs, compiled=True))
        ref = (*self._robust_raw(xs, compiled=False), self._robust_lowest(xs, compiled=False))
        for g_, r_ in zip(got, ref, strict=True):
            fin = np.isfinite(r_)
            if not np.allclose(g_[fin], r_[fin], rtol=1e-8, atol=1e-8):
                raise ValueError("the compiled disturbed rollout disagrees with eager autograd at a probe state")

    # --- set-up ------------------------------------------------------------------------------------------------------
    def _shape_check(self) -> tuple[int, ...]:
        """Evaluate every function once at the zero state; return the shape of ``safety``'s output."""
        x = torch.zeros(1, self.nx, dtype=torch.float64)
        want = {"f": (1, self.nx), "g": (1, self.nx, self.nu), "controller": (1, self.nu)}
        fns = {"f": self.f, "g": self.g, "controller": self.backup_set.controller}
        with torch.no_grad():
            for name, fn in fns.items():
                shape = _shape_of(name, fn, x, self.nx)
                if shape != want[name]:
                    raise ValueError(f"{name} must map (1, {self.nx}) to {want[name]}, got {shape}")
            self._terminal_shape = _shape_of("terminal", self.backup_set.terminal, x, self.nx)
            return _shape_of("safety", self.backup_set.safety, x, self.nx)

    def _validate(self, probe_states: np.ndarray | None) -> None:
        """The compiled barriers and gradients against eager autograd at the probe states."""
        assert self._kernel is not None
        xs = np.random.default_rng(0).standard_normal((16, self.nx)) if probe_states is None else probe_states
        xs = np.asarray(xs, dtype=np.float64)
        if xs.ndim != 2 or xs.shape[1] != self.nx:
            raise ValueError(f"probe_states must have shape (P, {self.nx}), got {xs.shape}")
        bs = self.backup_set
        h, dh = self._kernel.gradients(xs, bs.steps, bs.sample_every, bs.margin, self.m)
        h_ref, dh_ref = (t.numpy() for t in self._values_and_gradients(torch.as_tensor(xs)))
        for got, ref in ((h, h_ref), (dh, dh_ref)):
            fin = np.isfinite(ref)
            if not np.allclose(got[fin], ref[fin], rtol=1e-8, atol=1e-8) or not np.isfinite(got[fin]).all():
                raise NativeUnavailableError("the compiled rollout disagrees with autograd at a probe state")

    # --- the implicit barriers (eager torch: the reference and the fallback) -----------------------------------------
    def _euler(self, x: Tensor) -> Iterator[Tensor]:
        """The backup trajectory's states ``x_1 .. x_steps`` (each ``(..., nx)``) from ``x (..., nx)``."""
        return _euler(self.f, self.g, self.backup_set, x)

    def _barriers(self, x0: Tensor) -> Tensor:
        """All implicit barriers ``(..., m)`` (tightened) of states ``(..., nx)``: one Euler rollout."""
        bs = self.backup_set
        samples = set(bs.sample_steps)
        out: list[Tensor] = []
        x = x0
        for k, x in enumerate(self._euler(x0), start=1):
            if k in samples:
                out.append(_as_rows(bs.safety, x))
        out.append(_as_rows(bs.terminal, x))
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
        xv = self._check("x", x, self.nx)[None]
        if self._kernel is not None:
            bs = self.backup_set
            h, dh = self._kernel.gradients(xv, bs.steps, bs.sample_every, bs.margin, self.m)
            return h[0], dh[0]
        ht, dht = self._values_and_gradients(torch.as_tensor(xv))
        return ht[0].numpy(), dht[0].numpy()

    def _values_and_gradients(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``h (B, m)`` and ``dh/dx (B, m, nx)`` at states ``(B, nx)`` by eager autograd."""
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

    def _robust_raw(
        self, x: np.ndarray, compiled: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nominal ``h, a, b`` of states ``(B, nx)`` with the projections ``(B, m, nd)`` and drifts ``(B, m)``."""
        bs, dist = self.backup_set, self.disturbance
        assert dist is not None
        if compiled and self._kernel is not None:
            return self._kernel.robust_conditions(
                x, bs.steps, bs.sample_every, bs.margin, bs.alpha, self.m, dist.matrix, bs.dt
            )
        xt = torch.as_tensor(x)
        mat = torch.tensor(dist.matrix)
        _, proj, drift = drift_rows(self.f, self.g, bs, xt, mat, every_step=False, init=False)
        return (*self._eager_conditions(xt), proj.numpy(), drift.numpy())

    def _robust_lowest(self, x: np.ndarray, compiled: bool, init: bool = False) -> np.ndarray:
        """The drifted certificate of states ``(B, nx)``: lowest value less ``d_max`` drift (``init``: verification)."""
        bs, dist = self.backup_set, self.disturbance
        assert dist is not None
        if compiled and self._kernel is not None and not init:
            return self._kernel.robust_lowest(x, bs.steps, bs.margin, dist.matrix, bs.dt, dist.bound)
        values, _, drift = drift_rows(self.f, self.g, bs, torch.as_tensor(x), torch.tensor(dist.matrix), True, init)
        return (values - bs.margin - dist.bound * drift).min(-1).values.numpy()

    def _conditions(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw ``(h, a, b)`` of finite states ``(B, nx)`` (compiled, else eager), tightened with a disturbance."""
        bs = self.backup_set
        if self.disturbance is not None:
            hr, ar, br, proj, drift = self._robust_raw(x, compiled=True)
            lowered = self.disturbance.bound * drift  # the drifted values (module docstring, "Robustness")
            return hr - lowered, self.disturbance.tighten(ar - bs.alpha * lowered, proj), br
        if self._kernel is not None:
            return self._kernel.conditions(x, bs.steps, bs.sample_every, bs.margin, bs.alpha, self.m)
        return self._eager_conditions(torch.as_tensor(x))

    def _eager_conditions(self, xt: Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nominal ``(h, a, b)`` of states ``(B, nx)`` by eager autograd."""
        h, dh = self._values_and_gradients(xt)
        with torch.no_grad():
            a = (dh @ self.f(xt).unsqueeze(-1)).squeeze(-1) + self.backup_set.alpha * h
            b = dh @ self.g(xt)
        return h.numpy(), a.numpy(), b.numpy()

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
            with np.errstate(all="ignore"):
                h_np, a_np, b_np = self._conditions(np.ascontiguousarray(x[ok]))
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
        if self._kernel is not None and self.disturbance is None:  # the control loop's path: one C call, one check
            bs = self.backup_set
            h, a, b = self._kernel.conditions(x[None], bs.steps, bs.sample_every, bs.margin, bs.alpha, self.m)
            if np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(h).all():
                self.fallback_reason = None
                return h[0], a[0], b[0]
        h, a, b = self._evaluate(x[None])
        return h[0], a[0], b[0]

    def batch(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate at ``x (B, nx)`` (``u_ref (B, nu)`` ignored) -> ``h (B, m)``, ``a (B, m)``, ``b (B, m, nu)``."""
        x = self._check_batch(x)
        u = np.asarray(u_ref, dtype=np.float64)
        if u.shape != (x.shape[0], self.nu):
            raise ValueError(f"u_ref must have shape ({x.shape[0]}, {self.nu}), got {u.shape}")
        return self._evaluate(x)

    # --- certification and the backup action -------------------------------------------------------------------------
    def lowest(self, x: np.ndarray) -> np.ndarray:
        """The lowest tightened value on the backup trajectory of each state ``x (B, nx)`` -> ``(B,)``.

        The minimum over every ``l(x_k) - margin`` for ``k = 0 .. steps`` (every step, not
        only the sampled ones) and ``h_S(x_steps) - margin``; ``-inf`` where not finite.
        ``x`` is *certified* where it is ``>= 0``. With a disturbance every value is lowered by
        ``d_max`` times its drift (the disturbed trajectory's worst case, module docstring).
        """
        x = self._check_batch(x)
        bs = self.backup_set
        if self.disturbance is not None:
            with np.errstate(all="ignore"):
                low = self._robust_lowest(x, compiled=True)
        elif self._kernel is not None:
            with np.errstate(all="ignore"):
                low = self._kernel.lowest(x, bs.steps, bs.margin)
        else:
            with torch.no_grad():
                low = trajectory_lowest(self.f, self.g, bs, torch.as_tensor(x)).numpy()
        return np.where(np.isfinite(low), low, -math.inf)

    def certified(self, x: np.ndarray) -> np.ndarray:
        """Whether the backup trajectory of each ``x (B, nx)`` is safe and ends in the backup set: ``(B,)`` bool."""
        return self.lowest(x) >= 0.0

    def next_state(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One Euler step of the model, ``x + dt (f(x) + g(x) u)``, of ``x (B, nx)`` under ``u (B, nu)``."""
        x = self._check_batch(x)
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (x.shape[0], self.nu):
            raise ValueError(f"u must have shape ({x.shape[0]}, {self.nu}), got {u.shape}")
        if self._kernel is not None:
            with np.errstate(all="ignore"):
                return self._kernel.euler(x, u, self.backup_set.dt)
        xt, ut = torch.as_tensor(x), torch.as_tensor(u)
        with torch.no_grad():
            return (xt + control_affine_rate(self.f(xt), self.g(xt), ut) * self.backup_set.dt).numpy()

    def accepts(self, x: np.ndarray, u: np.ndarray) -> bool:
        """Whether the input ``u (nu,)`` at ``x (nx,)`` leads to a certified state (the filter's verification).

        With a disturbance: whether the drifted certificate of the next state holds with that state
        itself off by up to ``dt d_max`` along ``D`` (module docstring, "Robustness").
        """
        x = self._check("x", x, self.nx)
        u = self._check("u", u, self.nu)
        if self._kernel is not None and self.disturbance is None:  # C never warns, NaN compares False: no isfinite
            bs = self.backup_set
            return bool(self._kernel.verify(x[None], u[None], bs.dt, bs.steps, bs.margin)[0] >= 0.0)
        return bool(self._accepts(x[None], u[None])[0])

    def _accepts(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`batch_accepts` off the nominal compiled path: eager, or with a disturbance."""
        dist = self.disturbance
        if dist is None:
            return self.certified(self.next_state(x, u))
        bs = self.backup_set
        with np.errstate(all="ignore"):
            if self._kernel is not None:
                low = self._kernel.robust_verify(x, u, bs.dt, bs.steps, bs.margin, dist.matrix, dist.bound)
            else:
                low = self._robust_lowest(self.next_state(x, u), compiled=False, init=True)
        return np.asarray(low >= 0.0)

    def batch_accepts(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`accepts` of ``B`` states and inputs: ``x (B, nx)``, ``u (B, nu)`` -> ``(B,)`` bool, one C call.

        Raises:
            ValueError: ``x`` or ``u`` of the wrong shape.
        """
        x = self._check_batch(x)
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.shape != (x.shape[0], self.nu):
            raise ValueError(f"u must have shape ({x.shape[0]}, {self.nu}), got {u.shape}")
        if self._kernel is not None and self.disturbance is None:
            bs = self.backup_set
            return self._kernel.verify(x, u, bs.dt, bs.steps, bs.margin) >= 0.0
        return self._accepts(x, u)

    def backup_action(self, x: np.ndarray) -> np.ndarray:
        """The backup controller's input ``(nu,)`` at state ``(nx,)``, clipped to the box if bounds were given.

        Never NaN: non-finite entries become 0 (then clipped), so a filter can always apply it.
        """
        return self.batch_backup_action(self._check("x", x, self.nx)[None])[0]

    def batch_backup_action(self, x: np.ndarray) -> np.ndarray:
        """:meth:`backup_action` of ``B`` states: ``x (B, nx)`` -> ``(B, nu)``, never NaN, one C call.

        Raises:
            ValueError: ``x`` of the wrong shape.
        """
        x = self._check_batch(x)
        if self._kernel is not None:
            u = self._kernel.backup(x)
        else:
            with torch.no_grad():
                u = self.backup_set.controller(torch.as_tensor(x)).numpy().astype(np.float64)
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

    def _check_batch(self, x: object) -> np.ndarray:
        arr = np.ascontiguousarray(x, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != self.nx:
            raise ValueError(f"x must have shape (B, {self.nx}), got {arr.shape}")
        return arr


def trajectory_lowest(f: Dynamics, g: Dynamics, backup_set: BackupSet, x: Tensor) -> Tensor:
    """Eager torch: the lowest tightened value on the backup trajectory of states ``x (..., nx)`` -> ``(...)``.

    The minimum of every ``l(x_k) - margin`` (``k = 0 .. steps``) and of ``h_S(x_steps) - margin``
    (every row of both): ``>= 0`` where ``x`` is certified. Differentiable by torch autograd
    (a planner's filter-aware penalty, ``PenalisedCost(penalty_on="backup")``, descends it); call
    it under ``torch.no_grad()`` where no gradient is wanted. Used where no compiled kernel is
    wanted; :meth:`BackupConditions.lowest` is the same, compiled.
    """
    bs = backup_set
    low = _as_rows(bs.safety, x).min(-1).values
    last = x
    for last in _euler(f, g, bs, x):
        low = torch.minimum(low, _as_rows(bs.safety, last).min(-1).values)
    low = torch.minimum(low, _as_rows(bs.terminal, last).min(-1).values)
    return low - bs.margin


def _euler(f: Dynamics, g: Dynamics, bs: BackupSet, x: Tensor) -> Iterator[Tensor]:
    """The Euler backup trajectory ``x_1 .. x_steps`` (each ``(..., nx)``) from ``x (..., nx)`` (eager)."""
    for _ in range(bs.steps):
        x = x + control_affine_rate(f(x), g(x), bs.controller(x)) * bs.dt
        yield x


def _as_rows(fn: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """``fn(x)`` as rows ``(..., n)`` (a one-constraint ``(...)`` output gets a trailing axis)."""
    out = fn(x)
    return out.unsqueeze(-1) if out.dim() == x.dim() - 1 else out


def _shape_of(name: str, fn: Callable[[Tensor], Tensor], x: Tensor, nx: int) -> tuple[int, ...]:
    try:
        return tuple(fn(x).shape)
    except Exception as exc:  # any failure on a well-formed state means a bad function
        raise ValueError(f"{name} failed on a state batch of shape (1, {nx}): {exc}") from exc


def _rows(name: str, shape: tuple[int, ...], nx: int) -> int:
    """Rows of a constraint function from its output shape at ``(1, nx)``: ``(1,)`` or ``(1, n)``."""
    if shape == (1,):
        return 1
    if len(shape) == 2 and shape[0] == 1 and shape[1] >= 1:
        return shape[1]
    raise ValueError(f"{name} must map (1, {nx}) to (1,) or (1, n), got {shape}")
