"""Backup-set control barrier functions: implicit barriers from a backup controller's rollout, certified on the plant.

Construction (Gurriet et al., "Scalable safety-critical control of robotic systems", Proc. IEEE
2020; Chen, Jankovic, Santillo, Ames, "Backup control barrier functions: formulation and
comparative study", CDC 2021). Given a smooth backup controller ``pi_b(x)`` inside the input box,
a backup set ``S = {h_S(x) >= 0}`` that ``pi_b`` keeps forward invariant and the safety
constraints ``l(x) >= 0``, let ``x_k = phi_b(k, x)`` be the backup trajectory. The set::

    C_I = {x : l(phi_b(k, x)) >= 0 for k = 0 .. K,  h_S(phi_b(K, x)) >= 0}

is controlled invariant: from any ``x`` in it, ``pi_b`` stays safe for ``K`` steps and then stays
in ``S``, which is safe. Each ``h_j(x) = l(phi_b(k_j, x))`` (sampled ``k_j``) and ``h_K(x) =
h_S(phi_b(K, x))`` is an *implicit* barrier, whose gradient is the trajectory's sensitivity; the
QP imposes one affine condition ``a + b u >= 0`` per barrier.

**The model is the plant's one-step map.** The trajectory is rolled out with the one-step map ``F``
of the spec's :class:`~wrappers.cbf.model.StepModel`, ``x_{k+1} = F(x_k, pi_b(x_k))``: the plant's
own step (semi-implicit Euler, RK4, sub-steps, clipping, not necessarily control-affine) or, for a
spec without a model, the explicit Euler step of the ``f, g`` given beside it (the SafeNav tasks'
plants). The conditions come in two forms (:data:`~wrappers.cbf.backup_spec.ConditionForm`):

- *continuous* (needs ``f, g``): ``dh_j/dx (f(x) + g(x) u) >= -alpha h_j``, the sensitivity
  propagated along ``[f g]``; under ``u = pi_b(x)`` it holds where the backup trajectory does not
  approach a constraint fast relative to its distance, so ``alpha`` must not be too small;
- *discrete* (Agrawal and Sreenath, "Discrete control barrier functions for safety-critical
  control of discrete systems with application to bipedal robot navigation", RSS 2017):
  ``h_j(F(x, u)) >= (1 - gamma) h_j(x)``, linearised in ``u`` at the nominal input (exact when
  ``h_j o F`` is affine in ``u``); ``0 < gamma <= 1``.

Either way the conditions only steer. **The verification is the guarantee**:
:meth:`BackupConditions.accepts` rolls the backup out from the state the candidate input leads to,
``F(x, u)`` (the same map), and checks every step ``k = 0 .. K`` (not only the sampled ones) and the
backup set; a filter with ``infeasible_fallback="backup"`` applies ``pi_b(x)`` instead of an input
that fails it. By induction, on any plant whose step *is* ``F``: if the backup trajectory from
``x_t`` is safe and ends in ``S`` (``x_t`` is *certified*), then either the applied input leads to a
certified ``x_{t+1}``, or ``pi_b`` is applied and ``x_{t+1}`` continues that safe trajectory (whose
tail, one step longer, ends in ``S`` because ``S`` is invariant under ``F(., pi_b)``). So every state
of the closed loop is safe for every nominal input, provided ``S`` is invariant under the model's
closed loop and inside the safe set, and the plant steps with ``F``. In exact arithmetic that is all;
in floating point the compiled ``F`` and the plant's own code differ in the last bits, and from an
unstable point on the certified set's edge one ulp is never recovered, so ``tightening`` (default
``1e-9``) absorbs that, and whatever else the user knows the model misses. The wrappers verify the
input rounded to their action space's dtype, the input the env is given
(:meth:`~wrappers.cbf.filter.SafetyFilter.as_applied`).

**When the plant is not the model.** Three ways a plant may differ, each folded into the same
tightening (:mod:`wrappers.cbf.robust`, :mod:`wrappers.cbf.backup_drift`):

- an additive disturbance ``x_dot = f + g u + D d``, ``||d|| <= d_max`` (the filter's
  ``disturbance_bound``): every value is lowered by ``d_max`` times its first-order *drift*, the
  worst case over the disturbed trajectory (exact for the unicycle, a first-order heuristic for
  the quadrotor), each continuous condition also by ``d_max ||grad h^T D||``, and the verification
  uses the drifted values with the next state itself off by ``dt d_max`` along ``D``;
- a plant step that integrates ``f, g`` otherwise than the model (``BackupSpec.step_error``, e.g.
  from :func:`~wrappers.cbf.model.one_step_error`): a disturbance of every step, ``D = diag(e) /
  dt``, combined with the above (:func:`~wrappers.cbf.robust.combine_disturbances`);
- parameters known only to lie in a box (``BackupSpec.parameters``): one rollout per point of the
  box's grid (its vertices by default), each with that point's model and backup set; a state is
  certified when every rollout certifies it, the QP imposes every rollout's conditions and an input
  is accepted when the next state of *every* point's model is certified by that point's rollout.
  For the true parameter ``p*``, the induction above needs only ``C_I(p*)``: exact when ``p*`` is a
  grid point, and between grid points sound where the certificate is monotone in each parameter
  along the box's edges (the worst case is then a vertex, design.md 9), a heuristic otherwise,
  checked against dense sampling of the box (DECISIONS.md#parameter-box). The backup controller is
  the model's and is applied as is, so it must itself be safe for every parameter of the box.

Cost: generated, compiled C (:mod:`wrappers.cbf.native`; ``backend="auto"``) with eager torch
autograd as the fallback and the reference (:mod:`wrappers.cbf.rollout`), DECISIONS.md#backup-cbf-speed.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from wrappers.cbf.backup_spec import BackupSpec, ParameterBox, ParameterCase
from wrappers.cbf.barrier import Dynamics
from wrappers.cbf.checks import positive_int, state_batch
from wrappers.cbf.conditions import Backend
from wrappers.cbf.model import StepModel
from wrappers.cbf.robust import Disturbance, combine_disturbances, step_error_disturbance
from wrappers.cbf.rollout import BackupRollout, Gradient

__all__ = ["BackupConditions", "BackupSpec", "Gradient", "ParameterBox", "ParameterCase"]


def __getattr__(name: str) -> Any:
    """``BackupSet``: the name :class:`~wrappers.cbf.backup_spec.BackupSpec` had, deprecated (one release)."""
    return deprecated_alias(__name__, name)


def deprecated_alias(module: str, name: str) -> Any:
    """The object an old public name of ``wrappers`` stands for, with a ``DeprecationWarning``.

    Raises:
        AttributeError: ``name`` is not a deprecated name (the module's own ``__getattr__`` contract).
    """
    if name == "BackupSet":
        warnings.warn("BackupSet is deprecated: use BackupSpec (the same class)", DeprecationWarning, stacklevel=3)
        return BackupSpec
    raise AttributeError(f"module {module!r} has no attribute {name!r}")


def _bounds(name: str, value: Sequence[float] | np.ndarray | None, nu: int) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (nu,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite with shape ({nu},), got {arr.tolist()}")
    return arr


class BackupConditions:
    """The backup-set CBF: the conditions ``(h, a, b)`` (the call contract of
    :class:`~wrappers.cbf.BarrierConditions`), the certificate and the verification: the one certifier.

    Args:
        f: Drift ``(..., nx) -> (..., nx)`` of the continuous-time system, or ``None``; the model's
            step is its explicit Euler step when ``backup_set.model`` is ``None`` (then ``f`` and ``g``
            are required), and ignored otherwise (the model carries its own ``f, g``).
        g: Input matrix ``(..., nx) -> (..., nx, nu)``, with ``f``.
        backup_set: The :class:`~wrappers.cbf.backup_spec.BackupSpec`.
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
        disturbance: Tighten against this additive disturbance (module docstring); ``None``
            (default): none beyond the spec's ``step_error``. :meth:`with_disturbance` makes a
            tightened copy that shares the compiled kernels.

    Attributes:
        m: Number of conditions: ``P * (len(sample_steps) * nc + nt)`` for ``P`` parameter points
            (1 without a box); the terminal ones last within each point's block.
        names: One label per condition (``"l{c}@k{k}"``, ``"terminal@k{steps}"``, numbered when
            ``nt > 1``; ``"...@p{i}"`` per parameter point).
        spec: The :class:`~wrappers.cbf.backup_spec.BackupSpec` (also ``backup_set``).
        model: The :class:`~wrappers.cbf.model.StepModel` (the nominal one with a parameter box).
        form: ``"continuous"`` or ``"discrete"``, the conditions in use.
        points: The parameter points, one dict per rollout (``[{}]`` without a box).
        backend: ``"compiled"`` or ``"torch"`` (``"torch"`` if any rollout is eager).
        fallback_reason: Why the last call returned a marked-infeasible answer (a non-finite
            state, rollout or gradient), or, before any call, why the compiled path is not in
            use; else ``None``.
        disturbance: The configured disturbance (:meth:`with_disturbance`), ``None`` for none.

    Raises:
        ValueError: a non-:class:`BackupSpec`, bad dimensions or bounds, an unknown ``gradient`` or
            ``backend``, no model and no ``f, g``, a ``step_error`` of the wrong length, or a model
            step, ``f``, ``g``, ``controller``, ``safety`` or ``terminal`` that fails or returns
            the wrong shape at the zero state (the message names which).
    """

    def __init__(
        self,
        f: Dynamics | None,
        g: Dynamics | None,
        backup_set: BackupSpec,
        nx: int,
        nu: int,
        u_low: Sequence[float] | np.ndarray | None = None,
        u_high: Sequence[float] | np.ndarray | None = None,
        gradient: Gradient = "replicate",
        backend: Backend = "auto",
        probe_states: np.ndarray | None = None,
        disturbance: Disturbance | None = None,
    ) -> None:
        if not isinstance(backup_set, BackupSpec):
            raise ValueError(f"backup_set must be a BackupSpec, got {type(backup_set).__name__}")
        self.nx, self.nu = positive_int("nx", nx), positive_int("nu", nu)
        if gradient not in ("replicate", "jacrev"):
            raise ValueError(f"gradient must be 'replicate' or 'jacrev', got {gradient!r}")
        if backend not in ("auto", "compiled", "torch"):
            raise ValueError(f"backend must be 'auto', 'compiled' or 'torch', got {backend!r}")
        if (u_low is None) != (u_high is None):
            raise ValueError("u_low and u_high must be given together")
        self.u_low, self.u_high = _bounds("u_low", u_low, self.nu), _bounds("u_high", u_high, self.nu)
        if self.u_low is not None and self.u_high is not None and np.any(self.u_low > self.u_high):
            raise ValueError(f"u_low must be <= u_high, got {self.u_low.tolist()}, {self.u_high.tolist()}")
        spec = backup_set
        if spec.model is not None:
            model = spec.model
        elif f is None or g is None:
            raise ValueError("a BackupSpec without a model needs f and g (its model is their Euler step)")
        elif not callable(f) or not callable(g):
            raise ValueError("f and g must be callables (..., nx) -> (..., nx) and (..., nx) -> (..., nx, nu)")
        else:
            model = StepModel.integrate(f, g, spec.dt)
        self.spec = self.backup_set = spec
        self.model, self.gradient = model, gradient
        self.f, self.g = model.f, model.g
        self.form = spec.condition_form(model.continuous)
        cases = spec.cases(model)
        self.points = [point for point, _ in cases]
        self.nc, self.nt = self._check_functions(cases)
        self._rollouts = [self._rollout(case, backend, probe_states) for _, case in cases]
        self._single = self._rollouts[0] if len(self._rollouts) == 1 else None
        ks = spec.sample_steps
        one = (
            *(f"l{c}@k{k}" for k in ks for c in range(self.nc)),
            *(f"terminal{'' if self.nt == 1 else c}@k{spec.steps}" for c in range(self.nt)),
        )
        self.m = len(one) * len(cases)
        self.names = one if len(cases) == 1 else tuple(f"{n}@p{i}" for i in range(len(cases)) for n in one)
        self._m1 = len(one)
        if spec.step_error is not None and len(spec.step_error) != self.nx:
            raise ValueError(f"step_error must have {self.nx} entries (one per state), got {len(spec.step_error)}")
        self._step_error = None if spec.step_error is None else step_error_disturbance(spec.step_error, spec.dt)
        eager = [r for r in self._rollouts if r.kernel is None]
        self.backend = "torch" if eager else "compiled"
        self.fallback_reason: str | None = eager[0].fallback_reason if eager else None
        self.disturbance: Disturbance | None = None
        self._effective: Disturbance | None = self._step_error
        if disturbance is not None:
            self._set_disturbance(disturbance)
        elif self._step_error is not None:
            for r in self._rollouts:
                r.validate_robust(self._step_error)

    def _rollout(self, case: ParameterCase, backend: str, probe_states: np.ndarray | None) -> BackupRollout:
        terminal = self.spec.terminal if case.terminal is None else case.terminal
        return BackupRollout(
            self.spec, case.model, terminal, self.nx, self.nu, self.nc, self.nt, self.form, backend, probe_states,
            self.gradient,
        )  # fmt: skip

    def _check_functions(self, cases: list[tuple[dict[str, float], ParameterCase]]) -> tuple[int, int]:
        """Every model, the controller, the constraints and the backup sets at the zero state: ``(nc, nt)``."""
        x = torch.zeros(1, self.nx, dtype=torch.float64)
        spec = self.spec
        for point, case in cases:
            try:
                case.model.check(self.nx, self.nu)
            except ValueError as exc:
                raise ValueError(f"the model{f' at {point}' if point else ''}: {exc}") from exc
        with torch.no_grad():
            shape = _shape_of("controller", spec.controller, x, self.nx)
            if shape != (1, self.nu):
                raise ValueError(f"controller must map (1, {self.nx}) to (1, {self.nu}), got {shape}")
            nc = _rows("safety", _shape_of("safety", spec.safety, x, self.nx), self.nx)
            nts = {
                _rows("terminal", _shape_of("terminal", t, x, self.nx), self.nx)
                for t in [spec.terminal, *(c.terminal for _, c in cases if c.terminal is not None)]
            }
        if len(nts) != 1:
            raise ValueError(f"every parameter point's terminal must have the spec's rows, got {sorted(nts)}")
        return nc, nts.pop()

    # --- disturbances ------------------------------------------------------------------------------------------------
    def with_disturbance(self, disturbance: Disturbance | None) -> BackupConditions:
        """A copy tightened against ``disturbance`` (``None``: none but the spec's ``step_error``), sharing the kernels.

        Raises:
            ValueError: ``disturbance`` is not a :class:`~wrappers.cbf.robust.Disturbance` with ``nx`` rows,
                or the compiled disturbed rollout disagrees with eager autograd.
        """
        out = copy.copy(self)
        out.disturbance, out._effective = None, self._step_error
        if disturbance is not None:
            out._set_disturbance(disturbance)
        return out

    def _set_disturbance(self, disturbance: Disturbance) -> None:
        if not isinstance(disturbance, Disturbance) or disturbance.nx != self.nx:
            raise ValueError(f"disturbance must be a Disturbance with a ({self.nx}, nd) matrix, got {disturbance!r}")
        if self.form == "discrete" and disturbance.iss_epsilon is not None:
            raise ValueError("iss_epsilon needs the continuous conditions (BackupSpec conditions='continuous')")
        self.disturbance = disturbance
        effective = combine_disturbances(disturbance, self._step_error)
        assert effective is not None
        self._effective = effective
        for r in self._rollouts:
            r.validate_robust(effective)

    @property
    def rollouts(self) -> tuple[BackupRollout, ...]:
        """One :class:`~wrappers.cbf.rollout.BackupRollout` per parameter point (its kernel, eager reference)."""
        return tuple(self._rollouts)

    @property
    def tightening(self) -> Disturbance | None:
        """The disturbance every value is tightened against: the configured one and the spec's ``step_error``."""
        return self._effective

    # --- the implicit barriers ---------------------------------------------------------------------------------------
    def rollout(self, x: np.ndarray | Tensor) -> np.ndarray:
        """The backup trajectory ``(steps + 1, nx)`` from one state ``(nx,)`` on the (nominal) model, for inspection."""
        xt = torch.as_tensor(np.asarray(x, dtype=np.float64)).reshape(self.nx)
        with torch.no_grad():
            return torch.stack([xt, *self._rollouts[0].states(xt)]).numpy()

    def gradients(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The implicit barriers ``h (m,)`` and their gradients ``dh/dx (m, nx)`` (the sensitivity) at ``x (nx,)``.

        Raises:
            ValueError: ``x`` of the wrong shape.
        """
        xv = self._check("x", x, self.nx)[None]
        parts = [r.gradients(xv) for r in self._rollouts]
        return np.concatenate([h[0] for h, _ in parts]), np.concatenate([dh[0] for _, dh in parts])

    def _conditions(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw ``(h, a, b)`` of finite states ``(B, nx)``: every rollout's rows, tightened."""
        parts = [r.conditions(x, u_ref, self._effective) for r in self._rollouts]
        if len(parts) == 1:
            return parts[0]
        return tuple(np.concatenate(p, axis=1) for p in zip(*parts, strict=True))  # type: ignore[return-value]

    def _evaluate(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(h, a, b)`` for a batch ``(B, nx)``; rows that are not finite are marked infeasible."""
        n = x.shape[0]
        h_out = np.full((n, self.m), -math.inf)
        a_out = np.full((n, self.m), -math.inf)
        b_out = np.zeros((n, self.m, self.nu))
        self.fallback_reason = None
        ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(u_ref), axis=1)
        if not ok.all():
            self.fallback_reason = "non-finite state"
        if ok.any():
            with np.errstate(all="ignore"):
                h_np, a_np, b_np = self._conditions(np.ascontiguousarray(x[ok]), np.ascontiguousarray(u_ref[ok]))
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
            u_ref: The nominal input ``(nu,)``: the discrete conditions' linearisation point (the
                continuous ones are affine in ``u`` and ignore it).

        Returns:
            ``h (m,)``, ``a (m,)``, ``b (m, nu)`` float64; never NaN. At a non-finite state,
            rollout or gradient: ``h = a = -inf`` and ``b = 0`` (no input satisfies the
            conditions; a filter reports it as infeasible) and ``fallback_reason`` says why.

        Raises:
            ValueError: ``x`` or ``u_ref`` of the wrong shape.
        """
        x = self._check("x", x, self.nx)
        u = self._check("u_ref", u_ref, self.nu)
        one = self._single
        if one is not None and one.kernel is not None and self._effective is None and self.form == "continuous":
            spec = self.spec  # the control loop's path: one C call, one check
            h, a, b = one.kernel.conditions(x[None], spec.steps, spec.sample_every, spec.tightening, spec.alpha, self.m)
            if np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(h).all():
                self.fallback_reason = None
                return h[0], a[0], b[0]
        h, a, b = self._evaluate(x[None], u[None])
        return h[0], a[0], b[0]

    def batch(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate at ``x (B, nx)`` with ``u_ref (B, nu)`` -> ``h (B, m)``, ``a (B, m)``, ``b (B, m, nu)``."""
        x = self._check_batch(x)
        u = np.ascontiguousarray(u_ref, dtype=np.float64)
        if u.shape != (x.shape[0], self.nu):
            raise ValueError(f"u_ref must have shape ({x.shape[0]}, {self.nu}), got {u.shape}")
        return self._evaluate(x, u)

    # --- certification, verification and the backup action ---------------------------------------------------------
    def lowest(self, x: np.ndarray) -> np.ndarray:
        """The certificate of each state ``x (B, nx)`` -> ``(B,)``: ``>= 0`` where certified, ``-inf`` where not finite.

        The minimum over every ``l(x_k) - tightening`` for ``k = 0 .. steps`` (every step, not only the
        sampled ones) and ``h_S(x_steps) - tightening``, over every parameter point's rollout; with a
        tightening every value is lowered by ``d_max`` times its drift (module docstring).
        """
        x = self._check_batch(x)
        one = self._single
        if one is not None and one.kernel is not None and self._effective is None:  # the control loop's path
            low = one.kernel.lowest(x, self.spec.steps, self.spec.tightening)
        else:
            low = np.min([r.lowest(x, self._effective) for r in self._rollouts], axis=0)
        return np.where(np.isfinite(low), low, -math.inf)

    def lowest_of_one(self, x: np.ndarray) -> float:
        """:meth:`lowest` of one well-formed state ``x (1, nx)`` float64, as a float (the control loop's fast path)."""
        one = self._single
        if one is not None and one.kernel is not None and self._effective is None:
            low = float(one.kernel.lowest(x, self.spec.steps, self.spec.tightening)[0])
            return low if math.isfinite(low) else -math.inf
        return float(self.lowest(x)[0])

    def certified(self, x: np.ndarray) -> np.ndarray:
        """Whether every backup trajectory of each ``x (B, nx)`` is safe and ends in its backup set: ``(B,)`` bool."""
        return self.lowest(x) >= 0.0

    def lowest_torch(self, x: Tensor) -> Tensor:
        """:meth:`lowest` without a tightening, in eager torch and differentiable: ``x (..., nx)`` -> ``(...)``.

        The planners' filter-aware penalty descends it; call it under ``torch.no_grad()`` where no
        gradient is wanted. Works in float32 and float64.
        """
        values = [r.lowest_torch(x) for r in self._rollouts]
        return values[0] if len(values) == 1 else torch.stack(values, 0).min(0).values

    def next_state(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The (nominal) model's step ``F(x, u)`` of ``x (B, nx)`` under ``u (B, nu)`` -> ``(B, nx)``."""
        x = self._check_batch(x)
        u = self._check_inputs(u, x.shape[0])
        return self._rollouts[0].step(x, u)

    def accepts(self, x: np.ndarray, u: np.ndarray) -> bool:
        """Whether the input ``u (nu,)`` at ``x (nx,)`` leads to a certified state (the filter's verification).

        With a parameter box: the next state of every point's model, certified by that point's
        rollout. With a tightening: the drifted certificate of the next state, that state itself off
        by up to ``dt d_max`` along ``D`` (module docstring).
        """
        x = self._check("x", x, self.nx)
        u = self._check("u", u, self.nu)
        one = self._single
        if one is not None and one.kernel is not None and self._effective is None:
            spec = self.spec  # C never warns, NaN compares False: no isfinite
            return bool(one.kernel.verify(x[None], u[None], spec.dt, spec.steps, spec.tightening)[0] >= 0.0)
        return bool(self._accepts(x[None], u[None])[0])

    @property
    def plan_kernel(self) -> Any:
        """The compiled kernel that rolls a plan out in one call (:meth:`plan_steps`), ``None`` on the eager path."""
        return self._rollouts[0].kernel

    @property
    def checks_plans(self) -> bool:
        """Whether :meth:`plan_steps` can vouch for a plan: no tightening, no parameter box (the nominal model)."""
        return self._effective is None and len(self._rollouts) == 1

    def plan_steps(self, x: np.ndarray, plan: np.ndarray) -> int:
        """After how many steps of a planner's inputs ``plan (H, nu)`` from ``x (nx,)`` the backup can take over.

        The plan is rolled out on the model (``x_{k+1} = F(x_k, u_k)``, the inputs as given: round
        them as the plant will receive them first). Returns the largest ``j`` (``1 <= j <= H``)
        such that ``x_1 .. x_j`` have ``l - tightening >= 0`` and ``x_j`` is :meth:`certified`, else
        ``0``: then the plan's first ``j`` inputs followed by the backup from ``x_j`` are a safe
        trajectory that ends in the backup set (Agrawal and Panagou, "gatekeeper", IEEE T-RO
        2024), and the plan's first input may be applied. ``0`` without :attr:`checks_plans`
        (the tightened or boxed certificate is the single-step filter's).

        Raises:
            ValueError: ``x`` or ``plan`` of the wrong shape.
        """
        return plan_steps(self, x, plan)

    def _accepts(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        low = np.min([r.verify(x, u, self._effective) for r in self._rollouts], axis=0)
        return np.asarray(low >= 0.0)

    def batch_accepts(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`accepts` of ``B`` states and inputs: ``x (B, nx)``, ``u (B, nu)`` -> ``(B,)`` bool.

        Raises:
            ValueError: ``x`` or ``u`` of the wrong shape.
        """
        x = self._check_batch(x)
        return self._accepts(x, self._check_inputs(u, x.shape[0]))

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
        u = self._rollouts[0].backup_action(x)
        u = np.where(np.isfinite(u), u, 0.0)
        if self.u_low is not None and self.u_high is not None:
            u = np.clip(u, self.u_low, self.u_high)
        return u

    def raw_backup_action(self, x: np.ndarray) -> np.ndarray:
        """:meth:`batch_backup_action` with non-finite rows kept visible: ``x (B, nx)`` -> ``(B, nu)``, NaN rows
        where ``pi_b`` is not finite (what the filter checks before applying it), else clipped to the box.

        Raises:
            ValueError: ``x`` of the wrong shape.
        """
        x = self._check_batch(x)
        u = np.asarray(self._rollouts[0].backup_action(x), dtype=np.float64)
        finite = np.isfinite(u).all(1, keepdims=True)  # before clipping: an infinite action is not finite
        if self.u_low is not None and self.u_high is not None:
            u = np.clip(u, self.u_low, self.u_high)
        return np.where(finite, u, np.nan)

    @staticmethod
    def _check(name: str, value: object, size: int) -> np.ndarray:
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != (size,):
            raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
        return arr

    def _check_batch(self, x: object) -> np.ndarray:
        return state_batch(x, self.nx)

    def _check_inputs(self, u: object, n: int) -> np.ndarray:
        arr = np.ascontiguousarray(u, dtype=np.float64)
        if arr.shape != (n, self.nu):
            raise ValueError(f"u must have shape ({n}, {self.nu}), got {arr.shape}")
        return arr


def plan_steps(cert: Any, x: np.ndarray, plan: np.ndarray) -> int:
    """:meth:`BackupConditions.plan_steps` for ``cert`` (a ``BackupConditions`` or several backups' union).

    ``cert`` needs ``nx``, ``nu``, ``u_low``, ``u_high``, ``checks_plans``, ``next_state``, ``lowest``,
    ``spec`` (the safety constraints and the tightening) and ``plan_kernel`` (the compiled rollout, or
    ``None``: the eager reference).

    Raises:
        ValueError: ``x`` or ``plan`` of the wrong shape.
    """
    xv = np.asarray(x, dtype=np.float64)
    u = np.asarray(plan, dtype=np.float64)
    if xv.shape != (cert.nx,):
        raise ValueError(f"x must have shape ({cert.nx},), got {xv.shape}")
    if u.ndim != 2 or u.shape[1] != cert.nu or u.shape[0] < 1:
        raise ValueError(f"plan must have shape (H, {cert.nu}) with H >= 1, got {u.shape}")
    if not cert.checks_plans or not (np.all(np.isfinite(xv)) and np.all(np.isfinite(u))):
        return 0
    if cert.u_low is not None and (np.any(u < cert.u_low) or np.any(u > cert.u_high)):
        return 0
    spec = cert.spec
    kernel = cert.plan_kernel
    if kernel is not None:  # one C call for the whole plan
        states, low = kernel.plan(xv, u, spec.dt, spec.tightening)
    else:
        states = np.empty((u.shape[0], cert.nx))
        state = xv[None]
        for k in range(u.shape[0]):
            state = cert.next_state(state, u[k : k + 1])
            states[k] = state[0]
        with torch.no_grad():
            values = spec.safety(torch.as_tensor(states)).reshape(u.shape[0], -1).min(-1).values.numpy()
        low = values - spec.tightening
    safe = np.cumprod(np.nan_to_num(low, nan=-1.0) >= 0.0).astype(bool)  # x_1 .. x_k all safe
    if not safe[0]:
        return 0
    prefix = int(np.count_nonzero(safe))
    certified = cert.lowest(np.ascontiguousarray(states[:prefix])) >= 0.0
    ends = np.flatnonzero(certified)
    return 0 if ends.size == 0 else int(ends[-1]) + 1


def _shape_of(name: str, fn: Any, x: Tensor, nx: int) -> tuple[int, ...]:
    try:
        out = fn(x)
    except Exception as exc:  # any failure on a well-formed state means a bad function
        raise ValueError(f"{name} failed on a state batch of shape (1, {nx}): {exc}") from exc
    if not isinstance(out, Tensor):
        raise ValueError(f"{name} must return a torch tensor, got {type(out).__name__}")
    return tuple(out.shape)


def _rows(name: str, shape: tuple[int, ...], nx: int) -> int:
    """Rows of a constraint function from its output shape at ``(1, nx)``: ``(1,)`` or ``(1, n)``."""
    if shape == (1,):
        return 1
    if len(shape) == 2 and shape[0] == 1 and shape[1] >= 1:
        return shape[1]
    raise ValueError(f"{name} must map (1, {nx}) to (1,) or (1, n), got {shape}")
