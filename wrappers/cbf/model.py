"""The discrete-time model a backup-set filter rolls out and verifies: :class:`StepModel`.

The backup-set argument (:mod:`wrappers.cbf.backup`) needs only a one-step map ``x_{k+1} =
F(x_k, u_k)`` of the plant: roll the backup controller out with ``F`` itself, check that the state
an input leads to, ``F(x, u)``, is certified, and the induction "a certified state stays certified
or is continued on its safe backup trajectory" holds *on that plant exactly*. Most Gymnasium envs
are such maps (semi-implicit Euler, RK4, sub-steps, clipping), not the explicit Euler step of
``x_dot = f + g u``. A :class:`StepModel` is that map, batch first, in torch:

- :meth:`StepModel.from_step`: the env's own step, as the env writes it (any differentiable torch
  function ``(x (..., nx), u (..., nu)) -> (..., nx)``, control-affine or not; clipping with
  ``torch.clamp`` is fine); optionally with the continuous-time ``f``, ``g`` it discretises, which
  the continuous-time conditions need;
- :meth:`StepModel.integrate`: a step built from ``f``, ``g`` by one of :data:`INTEGRATORS` with
  ``substeps`` sub-steps and the input held over the step (zero-order hold): ``"euler"``
  (``x + h (f + g u)``), ``"semi_implicit"`` (the coordinates ``first`` (velocities) are advanced
  by Euler, then the others with the advanced ones: symplectic Euler, as Gymnasium's classic-control
  envs step) or ``"rk4"`` (the classical Runge-Kutta step).

When only ``f, g`` are known and the plant integrates them differently (a declared integrator, or
a declared step), :func:`one_step_error` bounds the difference of one step over a region of states
and the input box; :class:`~wrappers.cbf.backup_spec.BackupSpec` ``step_error`` folds it into the
robust tightening (:mod:`wrappers.cbf.robust`) so that no disturbance bound is guessed
(DECISIONS.md#plant-step). Nothing here imports Gymnasium, ``safe_nav_envs`` or ``agents``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from scipy.stats import qmc
from torch import Tensor

from wrappers.cbf.barrier import Dynamics, check_dynamics, control_affine_rate
from wrappers.cbf.checks import check_on_batches

__all__ = ["INTEGRATORS", "Integrator", "StepFn", "StepModel", "euler_step", "one_step_error"]

#: ``(x (..., nx), u (..., nu)) -> x_next (..., nx)``: a batch-first torch one-step map.
StepFn = Callable[[Tensor, Tensor], Tensor]
#: The integrators :meth:`StepModel.integrate` builds a step from ``f, g`` with.
Integrator = Literal["euler", "semi_implicit", "rk4"]
INTEGRATORS: tuple[str, ...] = ("euler", "semi_implicit", "rk4")


def euler_step(f: Dynamics, g: Dynamics, x: Tensor, u: Tensor, dt: float) -> Tensor:
    """One explicit Euler step ``x + dt (f(x) + g(x) u)`` of ``x (..., nx)`` under ``u (..., nu)``: ``(..., nx)``."""
    return x + control_affine_rate(f(x), g(x), u) * dt


@dataclass(frozen=True, eq=False)
class StepModel:
    """A one-step map ``x_{k+1} = step(x_k, u_k)`` of period ``dt``: what a backup filter rolls out and verifies.

    Build it with :meth:`from_step` (the plant's own step) or :meth:`integrate` (from ``f, g``);
    the constructor takes the same fields.

    Attributes:
        step: ``(x (..., nx), u (..., nu)) -> (..., nx)``, batch-first torch, differentiable in both
            arguments (its Jacobians steer the filter's conditions; the verification uses its
            values only). ``u`` is held over the step.
        dt: The step's period in s, ``> 0``.
        f: Drift ``(..., nx) -> (..., nx)`` of the continuous-time system ``step`` discretises, or
            ``None`` (then only the discrete-time conditions are available).
        g: Input matrix ``(..., nx) -> (..., nx, nu)``, given with ``f`` or not at all.
        integrator: How ``step`` was made: one of :data:`INTEGRATORS` (by :meth:`integrate`) or
            ``"step"`` (given as is).
        substeps: Sub-steps of ``integrator`` per ``dt`` (1 for a given step).
        first: ``"semi_implicit"``: the coordinates advanced first (velocities); else ``()``.

    Raises:
        ValueError: a ``step`` that is not callable, ``dt`` not finite and ``> 0``, one of ``f``,
            ``g`` without the other, an unknown ``integrator``, ``substeps < 1``, or ``first``
            given for another integrator (or missing for ``"semi_implicit"``).
    """

    step: StepFn
    dt: float
    f: Dynamics | None = None
    g: Dynamics | None = None
    integrator: str = "step"
    substeps: int = 1
    first: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        if not callable(self.step):
            raise ValueError(f"step must be a callable (x (..., nx), u (..., nu)) -> (..., nx), got {self.step!r}")
        dt = self.dt
        if isinstance(dt, bool) or not isinstance(dt, int | float) or not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite number > 0 (seconds), got {dt!r}")
        object.__setattr__(self, "dt", float(dt))
        if (self.f is None) != (self.g is None):
            raise ValueError("pass both f and g (the continuous-time system) or neither")
        for name in ("f", "g"):
            fn = getattr(self, name)
            if fn is not None and not callable(fn):
                raise ValueError(f"{name} must be a callable on torch states (..., nx), got {fn!r}")
        if self.integrator not in (*INTEGRATORS, "step"):
            raise ValueError(f"integrator must be one of {', '.join(map(repr, INTEGRATORS))}, got {self.integrator!r}")
        n = self.substeps
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"substeps must be an int >= 1, got {n!r}")
        first = tuple(self.first)
        if any(isinstance(i, bool) or not isinstance(i, int | np.integer) or i < 0 for i in first):
            raise ValueError(f"first must hold state indices (ints >= 0), got {self.first!r}")
        if (self.integrator == "semi_implicit") != bool(first):
            raise ValueError("first (the coordinates advanced first) is given exactly for integrator='semi_implicit'")
        object.__setattr__(self, "first", tuple(int(i) for i in first))

    @classmethod
    def from_step(cls, step: StepFn, dt: float, f: Dynamics | None = None, g: Dynamics | None = None) -> StepModel:
        """The plant's own one-step map ``step`` of period ``dt`` (optionally with the ``f, g`` it discretises).

        Raises:
            ValueError: as the class.
        """
        return cls(step=step, dt=dt, f=f, g=g)

    @classmethod
    def integrate(
        cls,
        f: Dynamics,
        g: Dynamics,
        dt: float,
        integrator: Integrator = "euler",
        substeps: int = 1,
        first: Sequence[int] = (),
    ) -> StepModel:
        """The step of ``x_dot = f(x) + g(x) u`` by ``integrator`` with ``substeps`` sub-steps of ``dt / substeps``.

        Args:
            f: Drift ``(..., nx) -> (..., nx)``, torch.
            g: Input matrix ``(..., nx) -> (..., nx, nu)``, torch.
            dt: Period in s.
            integrator: ``"euler"``, ``"semi_implicit"`` (needs ``first``) or ``"rk4"`` (module docstring).
            substeps: Sub-steps per period, ``>= 1``; the input is held over all of them.
            first: ``"semi_implicit"``: the state coordinates advanced first (e.g. the velocities).

        Raises:
            ValueError: an unknown integrator (the message lists :data:`INTEGRATORS`), and as the class.
        """
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {', '.join(map(repr, INTEGRATORS))}, got {integrator!r}")
        if not callable(f) or not callable(g):
            raise ValueError("f and g must be callables (..., nx) -> (..., nx) and (..., nx) -> (..., nx, nu)")
        picked = tuple(first)
        n = substeps if isinstance(substeps, int) and not isinstance(substeps, bool) and substeps >= 1 else 1
        h = float(dt) / n if isinstance(dt, int | float) and not isinstance(dt, bool) else 1.0
        step = _integrated(f, g, h, n, integrator, picked)
        return cls(step=step, dt=dt, f=f, g=g, integrator=integrator, substeps=substeps, first=picked)

    @property
    def continuous(self) -> bool:
        """Whether the continuous-time ``f``, ``g`` are known (the continuous-time conditions need them)."""
        return self.f is not None

    @property
    def is_euler(self) -> bool:
        """One explicit Euler step of ``f, g`` (the SafeNav tasks' plants)."""
        return self.integrator == "euler" and self.substeps == 1

    def check(self, nx: int, nu: int) -> None:
        """Evaluate ``step`` (and ``f``, ``g``) at zero states of batches 1 and 2; check shapes and finiteness.

        Raises:
            ValueError: naming ``step``, ``f`` or ``g``: it fails, returns the wrong shape or a non-finite value.
        """
        if self.integrator == "semi_implicit" and max(self.first) >= nx:
            raise ValueError(f"first must hold state indices < nx = {nx}, got {self.first}")
        if self.f is not None and self.g is not None:
            check_dynamics(self.f, self.g, nx, nu)
        check_on_batches("step", self.step, nx, (nx, nu), lambda batch: (batch, nx))


def _integrated(f: Dynamics, g: Dynamics, h: float, n: int, integrator: str, first: tuple[int, ...]) -> StepFn:
    """The torch step of ``integrator`` with ``n`` sub-steps of ``h`` s (traceable: no in-place ops)."""

    def rate(x: Tensor, u: Tensor) -> Tensor:
        return control_affine_rate(f(x), g(x), u)

    def euler(x: Tensor, u: Tensor) -> Tensor:
        return x + rate(x, u) * h

    def semi_implicit(x: Tensor, u: Tensor) -> Tensor:
        # Column by column (select and stack: traceable, torch.func-safe): ``first`` by Euler, then the rest
        # by Euler at the state with ``first`` advanced.
        r = rate(x, u)
        y = torch.stack([x[..., i] + r[..., i] * h if i in first else x[..., i] for i in range(x.shape[-1])], -1)
        r = rate(y, u)
        return torch.stack([y[..., i] if i in first else y[..., i] + r[..., i] * h for i in range(x.shape[-1])], -1)

    def rk4(x: Tensor, u: Tensor) -> Tensor:
        k1 = rate(x, u)
        k2 = rate(x + k1 * (h / 2), u)
        k3 = rate(x + k2 * (h / 2), u)
        k4 = rate(x + k3 * h, u)
        return x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6)

    one = {"euler": euler, "semi_implicit": semi_implicit, "rk4": rk4}[integrator]
    if n == 1:
        return one

    def step(x: Tensor, u: Tensor) -> Tensor:
        for _ in range(n):
            x = one(x, u)
        return x

    return step


def one_step_error(
    model: StepModel,
    plant: StepModel,
    low: Sequence[float] | np.ndarray,
    high: Sequence[float] | np.ndarray,
    u_low: Sequence[float] | np.ndarray,
    u_high: Sequence[float] | np.ndarray,
    samples: int = 4096,
    inflation: float = 1.5,
    seed: int = 0,
) -> np.ndarray:
    """A bound on ``|plant.step(x, u) - model.step(x, u)|`` per state coordinate over a box of states and inputs.

    The largest difference over a scrambled Sobol sample of ``samples`` points of the box
    ``[low, high] x [u_low, u_high]`` and its ``2^(nx + nu)`` corners, times ``inflation``: an
    estimate from samples (so not a proof), made conservative by the factor; it covers the true
    maximum when the sampled one is within ``1 / inflation`` of it (the tests compare it with a
    dense grid; DECISIONS.md#plant-step). The box must hold every state the backup rollouts visit
    (the safe set, with its speeds).

    Args:
        model: The model the filter rolls out (e.g. ``StepModel.integrate(f, g, dt, "euler")``).
        plant: The declared plant step (e.g. ``StepModel.integrate(f, g, dt, "semi_implicit", first=(1,))``,
            or the env's own step); the same ``dt``.
        low: Lower corner of the state box ``(nx,)``.
        high: Upper corner ``(nx,)``, ``>= low``.
        u_low: Lower input bounds ``(nu,)``.
        u_high: Upper input bounds ``(nu,)``, ``>= u_low``.
        samples: Sobol points, ``>= 1`` (rounded up to a power of two).
        inflation: Factor ``>= 1`` on the sampled maximum.
        seed: Seed of the Sobol scrambling.

    Returns:
        ``e (nx,)`` float64, ``>= 0``: the per-coordinate bound, in the state's units.

    Raises:
        ValueError: boxes of the wrong shape, not finite or inverted, a different ``dt``, ``samples < 1``,
            ``inflation < 1``, or a step that returns a non-finite value in the box.
    """
    lo, hi = _box("low/high", low, high)
    ul, uh = _box("u_low/u_high", u_low, u_high)
    if not math.isclose(model.dt, plant.dt, rel_tol=0, abs_tol=1e-12):
        raise ValueError(f"model and plant must have the same dt, got {model.dt} and {plant.dt}")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples must be an int >= 1, got {samples!r}")
    if not (isinstance(inflation, int | float) and math.isfinite(inflation) and inflation >= 1):
        raise ValueError(f"inflation must be a finite number >= 1, got {inflation!r}")
    nx, nu = lo.size, ul.size
    lows, highs = np.concatenate((lo, ul)), np.concatenate((hi, uh))
    unit = qmc.Sobol(d=nx + nu, scramble=True, seed=seed).random_base2(max(0, math.ceil(math.log2(samples))))
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * (nx + nu), indexing="ij")).reshape(nx + nu, -1).T
    points = lows + np.concatenate((unit, corners)) * (highs - lows)
    x = torch.as_tensor(points[:, :nx])
    u = torch.as_tensor(points[:, nx:])
    with torch.no_grad():
        diff = (plant.step(x, u) - model.step(x, u)).abs().numpy()
    if diff.shape != (points.shape[0], nx) or not np.isfinite(diff).all():
        raise ValueError(f"the model or plant step gave a non-finite value or a wrong shape {diff.shape} in the box")
    return diff.max(0) * float(inflation)


def _box(name: str, low: object, high: object) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(low, dtype=np.float64).reshape(-1)
    hi = np.asarray(high, dtype=np.float64).reshape(-1)
    if lo.shape != hi.shape or lo.size == 0 or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError(f"{name} must be finite vectors of one non-zero length, got {lo.tolist()} and {hi.tolist()}")
    if np.any(lo > hi):
        raise ValueError(f"{name}: the box is inverted (low > high), got {lo.tolist()} and {hi.tolist()}")
    return lo, hi
