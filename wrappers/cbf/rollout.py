"""One model's backup rollout: the implicit barriers, their conditions and the certificate, compiled and eager.

:class:`BackupRollout` is the backup-set CBF of *one* :class:`~wrappers.cbf.model.StepModel` (one
point of a parameter box): the rollout ``x_{k+1} = F(x_k, pi_b(x_k))`` of the model's one-step map
``F``, the sampled barriers ``h_j(x) = l(x_{k_j}) - tightening`` and ``h_S(x_K) - tightening``, their
conditions in the continuous or the discrete form, the certificate (every step's lowest value) and
the verification of an input (the certificate of ``F(x, u)``), each with a disturbance's tightening
(:mod:`wrappers.cbf.robust`, :mod:`wrappers.cbf.backup_drift`). It runs the generated C of
:mod:`wrappers.cbf.native` when it can be built and agrees with eager torch autograd at probe
states, else eager autograd (the reference, kept beside the fast path). The aggregate over a
parameter box, the filter's contract and the guarantee are :class:`wrappers.cbf.backup.BackupConditions`'.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from wrappers.cbf.backup_drift import drift_rows
from wrappers.cbf.backup_spec import BackupSpec
from wrappers.cbf.model import StepModel
from wrappers.cbf.native import NativeUnavailableError, RolloutKernel, build_kernel
from wrappers.cbf.robust import Disturbance

__all__ = ["BackupRollout", "Gradient", "as_rows"]

#: ``(kernel digest, form, probe states, disturbance)`` that agreed with eager autograd in this process: the same C
#: source checked at the same states again would agree again, so :meth:`BackupRollout._validate` skips it.
_AGREED: set[tuple[str, str, bytes, bytes]] = set()

#: How the eager path computes the implicit barriers' gradients: ``"replicate"`` (one backward over
#: ``m`` copies of the state, summed diagonal) or ``"jacrev"`` (``torch.func.jacrev`` + ``vmap``).
Gradient = Literal["replicate", "jacrev"]


def as_rows(fn: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """``fn(x)`` as rows ``(..., n)`` (a one-constraint ``(...)`` output gets a trailing axis)."""
    out = fn(x)
    return out.unsqueeze(-1) if out.dim() == x.dim() - 1 else out


class BackupRollout:
    """The backup rollout, conditions and certificate of one model (module docstring).

    Args:
        spec: The :class:`~wrappers.cbf.backup_spec.BackupSpec` (controller, safety, steps, gains, tightening).
        model: The model of this rollout (``spec.model`` or one parameter point's).
        terminal: The backup set ``h_S`` of this rollout.
        nx: State dimension.
        nu: Input dimension.
        nc: Rows of ``spec.safety``.
        nt: Rows of ``terminal``.
        form: ``"continuous"`` (needs the model's ``f, g``) or ``"discrete"``.
        backend: ``"auto"`` / ``"compiled"`` (generated C, with a warning and eager torch if it cannot
            be built or disagrees with autograd at ``probe_states``) or ``"torch"``.
        probe_states: ``(P, nx)`` states of that check; default 16 standard-normal states (seed 0).
        gradient: The eager path's gradient method.

    Attributes:
        m: Conditions: ``len(spec.sample_steps) * nc + nt``.
        kernel: The compiled kernel, or ``None`` (eager).
        fallback_reason: Why the kernel is not in use, else ``None``.
    """

    def __init__(
        self,
        spec: BackupSpec,
        model: StepModel,
        terminal: Callable[[Tensor], Tensor],
        nx: int,
        nu: int,
        nc: int,
        nt: int,
        form: Literal["continuous", "discrete"],
        backend: str = "auto",
        probe_states: np.ndarray | None = None,
        gradient: Gradient = "replicate",
    ) -> None:
        self.spec, self.model, self.terminal, self.form, self.gradient = spec, model, terminal, form, gradient
        self.nx, self.nu, self.nc, self.nt = nx, nu, nc, nt
        self.m = len(spec.sample_steps) * nc + nt
        self.gamma = spec.discrete_gamma
        xs = np.random.default_rng(0).standard_normal((16, nx)) if probe_states is None else probe_states
        self._probes = np.asarray(xs, dtype=np.float64)
        if self._probes.ndim != 2 or self._probes.shape[1] != nx:
            raise ValueError(f"probe_states must have shape (P, {nx}), got {self._probes.shape}")
        self.kernel: RolloutKernel | None = None
        self.fallback_reason: str | None = None
        if backend == "torch":
            self.fallback_reason = "backend='torch' requested"
            return
        try:
            self.kernel = build_kernel(model, spec.controller, spec.safety, terminal, nx, nu, nc, nt)
            self._validate()
        except NativeUnavailableError as exc:
            self.kernel = None
            self.fallback_reason = str(exc)
            warnings.warn(f"BackupConditions: using eager torch autograd (slow) because {exc}", RuntimeWarning, 3)

    # --- the eager reference ------------------------------------------------------------------------------------------
    def closed_step(self, x: Tensor) -> Tensor:
        """One step of the backup's closed loop, ``F(x, pi_b(x))``, of ``x (..., nx)`` (eager torch)."""
        return self.model.step(x, self.spec.controller(x))

    def states(self, x: Tensor) -> Iterator[Tensor]:
        """The backup trajectory ``x_1 .. x_steps`` (each ``(..., nx)``) from ``x (..., nx)`` (eager)."""
        for _ in range(self.spec.steps):
            x = self.closed_step(x)
            yield x

    def barriers(self, x0: Tensor) -> Tensor:
        """All implicit barriers ``(..., m)``, tightened, of states ``(..., nx)``: one eager rollout."""
        spec = self.spec
        samples = set(spec.sample_steps)
        out: list[Tensor] = []
        x = x0
        for k, x in enumerate(self.states(x0), start=1):
            if k in samples:
                out.append(as_rows(spec.safety, x))
        out.append(as_rows(self.terminal, x))
        return torch.cat(out, dim=-1) - spec.tightening

    def lowest_torch(self, x: Tensor) -> Tensor:
        """The certificate of ``x (..., nx)``: the lowest tightened value on its backup trajectory, ``(...)``.

        The minimum of every ``l(x_k) - tightening`` (``k = 0 .. steps``, every step) and ``h_S(x_steps) - tightening``,
        eager and differentiable by autograd (call it under ``torch.no_grad()`` where no gradient is wanted).
        """
        spec = self.spec
        low = as_rows(spec.safety, x).min(-1).values
        last = x
        for last in self.states(x):
            low = torch.minimum(low, as_rows(spec.safety, last).min(-1).values)
        low = torch.minimum(low, as_rows(self.terminal, last).min(-1).values)
        return low - spec.tightening

    def values_and_gradients(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``h (B, m)`` and ``dh/dx (B, m, nx)`` at states ``(B, nx)`` by eager autograd."""
        if self.gradient == "jacrev":

            def one(xi: Tensor) -> tuple[Tensor, Tensor]:
                hi = self.barriers(xi)
                return hi, hi

            jac, h = torch.func.vmap(torch.func.jacrev(one, has_aux=True))(x)
            return h.detach(), jac.detach()
        # One backward for every row: copy j of the state feeds only barrier j through the diagonal.
        xr = x.detach().unsqueeze(1).expand(-1, self.m, -1).clone().requires_grad_(True)
        with torch.enable_grad():
            hr = self.barriers(xr)  # (B, m copies, m)
            diag = torch.diagonal(hr, dim1=1, dim2=2)  # (B, m)
            (grad,) = torch.autograd.grad(diag.sum(), xr)
        return diag.detach(), grad

    def input_jacobian(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """``F(x, u) (B, nx)`` and ``dF/du (B, nx, nu)`` of states ``x (B, nx)`` and inputs ``u (B, nu)`` (eager)."""
        xr = x.detach().unsqueeze(1).expand(-1, self.nx, -1)
        ur = u.detach().unsqueeze(1).expand(-1, self.nx, -1).clone().requires_grad_(True)
        with torch.enable_grad():
            diag = torch.diagonal(self.model.step(xr, ur), dim1=1, dim2=2)  # (B, nx): output i of copy i
            (grad,) = torch.autograd.grad(diag.sum(), ur)
        return diag.detach(), grad

    def _eager_conditions(
        self, x: np.ndarray, u_ref: np.ndarray, dist: Disturbance | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(h, a, b)`` of finite states ``x (B, nx)`` by eager autograd, tightened against ``dist``."""
        xt = torch.as_tensor(x)
        if self.form == "continuous":
            assert self.model.f is not None and self.model.g is not None
            if dist is not None:
                _, proj, drift = self._drift(xt, dist, every_step=False, init=False)
            h, dh = self.values_and_gradients(xt)
            with torch.no_grad():
                a = (dh @ self.model.f(xt).unsqueeze(-1)).squeeze(-1) + self.spec.alpha * h
                b = dh @ self.model.g(xt)
            if dist is None:
                return h.numpy(), a.numpy(), b.numpy()
            lowered = dist.bound * drift.numpy()
            ar = dist.tighten(a.numpy() - self.spec.alpha * lowered, proj.numpy())
            return h.numpy() - lowered, ar, b.numpy()
        ut = torch.as_tensor(u_ref)
        x1, bu = self.input_jacobian(xt, ut)
        with torch.no_grad():
            h0 = self.barriers(xt)
        h1, dh1 = self.values_and_gradients(x1)
        if dist is not None and dist.bound > 0:
            h0 = h0 - dist.bound * self._drift(xt, dist, every_step=False, init=False)[2]
            h1 = h1 - dist.bound * self._drift(x1, dist, every_step=False, init=True)[2]
        b = dh1 @ bu
        a = h1 - (b @ ut.unsqueeze(-1)).squeeze(-1) - (1.0 - self.gamma) * h0
        return h0.numpy(), a.numpy(), b.numpy()

    def _drift(self, x: Tensor, dist: Disturbance, every_step: bool, init: bool) -> tuple[Tensor, Tensor, Tensor]:
        return drift_rows(self.closed_step, self.spec, self.terminal, x, torch.tensor(dist.matrix), every_step, init)

    def _eager_lowest(self, x: np.ndarray, dist: Disturbance | None, init: bool = False) -> np.ndarray:
        xt = torch.as_tensor(x)
        with torch.no_grad():
            if dist is None:
                return self.lowest_torch(xt).numpy()
        values, _, drift = self._drift(xt, dist, every_step=True, init=init)
        return (values - self.spec.tightening - dist.bound * drift).min(-1).values.numpy()

    def _validate(self) -> None:
        """The compiled rollout against eager autograd at the probe states (raises if it disagrees)."""
        assert self.kernel is not None
        xs, spec = self._probes, self.spec
        key = (self.kernel.digest, self.form, xs.tobytes(), b"")
        if self.kernel.digest and key in _AGREED:
            return
        u = np.random.default_rng(1).uniform(-1.0, 1.0, (xs.shape[0], self.nu))
        h, dh = self.kernel.gradients(xs, spec.steps, spec.sample_every, spec.tightening, self.m)
        h_ref, dh_ref = (t.numpy() for t in self.values_and_gradients(torch.as_tensor(xs)))
        with torch.no_grad():
            step_ref = self.model.step(torch.as_tensor(xs), torch.as_tensor(u)).numpy()
        pairs = [(h, h_ref), (dh, dh_ref), (self.kernel.step(xs, u, spec.dt), step_ref)]
        pairs += [(self.lowest(xs, None), self._eager_lowest(xs, None))]
        if self.form == "discrete":
            pairs += list(zip(self.conditions(xs, u, None), self._eager_conditions(xs, u, None), strict=True))
        for got, ref in pairs:
            fin = np.isfinite(ref)
            if not np.allclose(got[fin], ref[fin], rtol=1e-8, atol=1e-8) or not np.isfinite(got[fin]).all():
                raise NativeUnavailableError("the compiled rollout disagrees with autograd at a probe state")
        _AGREED.add(key)

    def validate_robust(self, dist: Disturbance) -> None:
        """The compiled disturbed rollout against eager autograd at the first two probe states.

        The per-step maps are the nominal path's, checked at every probe state by the constructor;
        the disturbed entries add fixed C loops (the drift), so two states check their wiring.

        Raises:
            ValueError: they disagree.
        """
        if self.kernel is None:
            return
        xs = self._probes[:2]
        key = (
            self.kernel.digest,
            self.form,
            xs.tobytes(),
            dist.matrix.tobytes() + repr((dist.bound, dist.iss_epsilon)).encode(),
        )
        if self.kernel.digest and key in _AGREED:
            return
        u = np.random.default_rng(1).uniform(-1.0, 1.0, (xs.shape[0], self.nu))
        pairs = list(zip(self.conditions(xs, u, dist), self._eager_conditions(xs, u, dist), strict=True))
        pairs += [(self.lowest(xs, dist), self._eager_lowest(xs, dist))]
        pairs += [(self.verify(xs, u, dist), self._eager_verify(xs, u, dist))]
        for got, ref in pairs:
            fin = np.isfinite(ref)
            if not np.allclose(got[fin], ref[fin], rtol=1e-8, atol=1e-8):
                raise ValueError("the compiled disturbed rollout disagrees with eager autograd at a probe state")
        _AGREED.add(key)

    # --- the evaluations (compiled, else eager) -----------------------------------------------------------------------
    def conditions(
        self, x: np.ndarray, u_ref: np.ndarray, dist: Disturbance | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``h (B, m)``, ``a (B, m)``, ``b (B, m, nu)`` of finite states ``x (B, nx)`` (``u_ref (B, nu)``: the
        discrete form's linearisation point), tightened against ``dist``."""
        k, spec = self.kernel, self.spec
        if k is None:
            return self._eager_conditions(x, u_ref, dist)
        if self.form == "discrete":
            iss = dist is not None and dist.iss_epsilon is not None
            if iss:
                raise ValueError("iss_epsilon needs the continuous conditions (conditions='continuous')")
            mat, bound = (None, 0.0) if dist is None else (dist.matrix, dist.bound)
            return k.discrete_conditions(
                x, u_ref, spec.steps, spec.sample_every, spec.tightening, self.gamma, self.m, mat, spec.dt, bound
            )
        if dist is None:
            return k.conditions(x, spec.steps, spec.sample_every, spec.tightening, spec.alpha, self.m)
        hr, ar, br, proj, drift = k.robust_conditions(
            x, spec.steps, spec.sample_every, spec.tightening, spec.alpha, self.m, dist.matrix, spec.dt
        )
        lowered = dist.bound * drift  # the drifted values (wrappers.cbf.backup, "Robustness")
        return hr - lowered, dist.tighten(ar - spec.alpha * lowered, proj), br

    def lowest(self, x: np.ndarray, dist: Disturbance | None) -> np.ndarray:
        """The certificate of ``x (B, nx)`` -> ``(B,)`` (drifted with ``dist``); may be NaN where not finite."""
        k, spec = self.kernel, self.spec
        with np.errstate(all="ignore"):
            if k is None:
                return self._eager_lowest(x, dist)
            if dist is None:
                return k.lowest(x, spec.steps, spec.tightening)
            return k.robust_lowest(x, spec.steps, spec.tightening, dist.matrix, spec.dt, dist.bound)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The model's step ``F(x, u)`` of ``x (B, nx)`` under ``u (B, nu)`` -> ``(B, nx)``."""
        if self.kernel is not None:
            with np.errstate(all="ignore"):
                return self.kernel.step(x, u, self.spec.dt)
        with torch.no_grad():
            return self.model.step(torch.as_tensor(x), torch.as_tensor(u)).numpy()

    def verify(self, x: np.ndarray, u: np.ndarray, dist: Disturbance | None) -> np.ndarray:
        """The certificate of the state each input leads to: ``x (B, nx)``, ``u (B, nu)`` -> ``(B,)``.

        With ``dist``: the drifted certificate, the next state itself off by up to ``dt d_max`` along ``D``.
        """
        k, spec = self.kernel, self.spec
        if k is None:
            return self._eager_verify(x, u, dist)
        with np.errstate(all="ignore"):
            if dist is None:
                return k.verify(x, u, spec.dt, spec.steps, spec.tightening)
            return k.robust_verify(x, u, spec.dt, spec.steps, spec.tightening, dist.matrix, dist.bound)

    def _eager_verify(self, x: np.ndarray, u: np.ndarray, dist: Disturbance | None) -> np.ndarray:
        with torch.no_grad():
            nxt = self.model.step(torch.as_tensor(x), torch.as_tensor(u)).numpy()
        with np.errstate(all="ignore"):
            return self._eager_lowest(nxt, dist, init=dist is not None)

    def gradients(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The implicit barriers ``h (B, m)`` and their gradients ``(B, m, nx)`` at ``x (B, nx)``."""
        spec = self.spec
        if self.kernel is not None:
            return self.kernel.gradients(x, spec.steps, spec.sample_every, spec.tightening, self.m)
        h, dh = self.values_and_gradients(torch.as_tensor(x))
        return h.numpy(), dh.numpy()

    def backup_action(self, x: np.ndarray) -> np.ndarray:
        """``pi_b(x)`` of ``x (B, nx)`` -> ``(B, nu)`` (unclipped; may be non-finite)."""
        if self.kernel is not None:
            return self.kernel.backup(x)
        with torch.no_grad():
            return self.spec.controller(torch.as_tensor(x)).numpy().astype(np.float64)
