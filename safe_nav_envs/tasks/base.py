"""The task-model interface shared by the envs, the planners and the filter.

A task model is the single source of truth for one task: control-affine
dynamics, costs, safety constraints, barriers and the goal here; its backup
certification, stress controllers and start sets in their own modules beside
this one. Everything is batch first (states ``(..., nx)``, inputs ``(..., nu)``),
differentiable, and works in float32 or float64 and under ``torch.func``.
"""

from __future__ import annotations

import copy
import math
import warnings
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from safe_nav_envs.ranges import MISMATCH_FACTOR_RANGE, check_in_range
from safe_nav_envs.tasks.certification import BackupCertification
from safe_nav_envs.tasks.start_sets import StartSets
from safe_nav_envs.tasks.stress_controllers import StressController, StressControllers
from wrappers.cbf.barrier import Barrier
from wrappers.cbf.model import StepModel, euler_step

__all__ = ["StressController", "TaskModel", "check_finite_vector"]


def __getattr__(name: str) -> Any:
    """``NominalInput``: the old name of :data:`StressController`, kept one release (``DeprecationWarning``)."""
    if name == "NominalInput":
        warnings.warn("NominalInput is deprecated: use StressController", DeprecationWarning, stacklevel=2)
        return StressController
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def check_finite_vector(name: str, value: Sequence[float] | np.ndarray | Tensor, size: int) -> np.ndarray:
    """Validate a finite float vector of a given size and return it as float64.

    Raises:
        ValueError: naming ``name`` if an entry is not a real number (a string, a complex
            number, a bool, ``None``), the shape is wrong or an entry is NaN/inf.
    """
    raw = np.asarray(value.detach().cpu() if isinstance(value, Tensor) else value)
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be real numbers, got {value!r} (dtype {raw.dtype})")
    arr = raw.astype(np.float64)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _positive(name: str, value: float) -> float:
    """``value`` as a float if it is a finite real number ``> 0``.

    Raises:
        ValueError: naming ``name``: a string, a bool, a complex number, ``None``; NaN,
            infinity or a number ``<= 0``.
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a real number > 0, got {value!r}")
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return float(value)


def _two_gains(barrier_alpha: float | Sequence[float]) -> tuple[float, float]:
    """The class-K gains ``(alpha_1, alpha_2)`` of a relative-degree-2 barrier: one for both, or two.

    Raises:
        ValueError: a gain is not finite and > 0, or there are not two.
    """
    alphas = (barrier_alpha, barrier_alpha) if isinstance(barrier_alpha, int | float) else tuple(barrier_alpha)
    gains = tuple(_positive(f"barrier_alpha[{i}]", a) for i, a in enumerate(alphas))
    if len(gains) != 2:
        raise ValueError(f"barrier_alpha must hold 2 gains (alpha_1, alpha_2), got {barrier_alpha}")
    return gains[0], gains[1]


class TaskModel(BackupCertification, StressControllers, StartSets, ABC):
    """A control-affine task ``x_dot = f(x) + g(x) u`` with costs and constraints.

    This module holds the model itself: dynamics, costs, safety constraints and barriers, the
    goal. The concepts built on it have their own modules, each a base of this class:
    the backup certification (:mod:`safe_nav_envs.tasks.certification`), the stress
    controllers (:mod:`safe_nav_envs.tasks.stress_controllers`) and the start sets
    (:mod:`safe_nav_envs.tasks.start_sets`).

    Subclasses set ``nx``, ``nu``, ``dt``, the input box and the goal, and
    implement ``f``, ``g``, ``running_cost``, ``constraints``, ``barriers`` and
    ``sample_initial_state`` (or, for a rejection sampler, the pair ``initial_candidate``
    and ``initial_accepted``, which lets the vector env test many envs' candidates in one
    call); ``certified_box`` (for the ``"certified"`` start set
    of the stress suite) and the backup (:attr:`BACKUP_STEPS`, :meth:`backup_input`,
    :meth:`backup_terminal`: the backup-set filter, :meth:`make_backup_spec`) are optional.

    Attributes:
        nx: State dimension.
        nu: Input dimension.
        dt: Euler step in seconds.
        u_low: Lower input bound, float64 tensor ``(nu,)``.
        u_high: Upper input bound, float64 tensor ``(nu,)``.
        goal: Goal position, float64 tensor ``(len(position_indices),)``.
        position_indices: The state coordinates that make up the position the goal
            and the running cost refer to (default ``(0, 1)``: a planar position first).
        state_names: One label per state coordinate.
        constraint_names: One label per entry of ``constraints(x)``.
    """

    nx: int
    nu: int
    #: Indices of the state coordinates that are angles (wrapped by ``wrap_angles``).
    angle_indices: tuple[int, ...] = ()
    #: The env's ``barrier_form`` choices, if the task offers several barrier sets (the first is the default).
    #: ``"backup"`` is the backup-set CBF of :meth:`make_backup_spec`; the others are explicit barriers.
    barrier_forms: tuple[str, ...] = ()
    #: The selected form (one of ``barrier_forms``); ``None`` for a task with one barrier set.
    barrier_form: str | None = None
    #: Indices of the state coordinates that form the position (the goal has this many entries).
    position_indices: tuple[int, ...] = (0, 1)
    #: The state coordinates whose rates an additive disturbance ``d`` acts on (where a force enters):
    #: ``x_dot = f(x) + g(x) u + D d`` with ``D = disturbance_matrix()``, ``(nx, len(disturbance_dims))``.
    #: Shared by the env's disturbance option and the robust filter, so both mean the same ``d``.
    disturbance_dims: tuple[int, ...] = ()
    #: The physical parameters (attribute names, as the constructor names them) that the env's
    #: ``model_mismatch`` option may scale (:meth:`mismatched`); none by default.
    MISMATCH_PARAMETERS: ClassVar[tuple[str, ...]] = ()
    state_names: tuple[str, ...]
    constraint_names: tuple[str, ...]

    def _check_barrier_form(self, form: str) -> None:
        """Raise ``ValueError`` listing :attr:`barrier_forms` unless ``form`` is one of them."""
        if form not in self.barrier_forms:
            raise ValueError(f"barrier_form must be one of {', '.join(map(repr, self.barrier_forms))}, got {form!r}")

    def __init__(self, dt: float, u_low: Sequence[float], u_high: Sequence[float], goal: Sequence[float]) -> None:
        self.dt = _positive("dt", dt)
        low = check_finite_vector("u_low", u_low, self.nu)
        high = check_finite_vector("u_high", u_high, self.nu)
        if np.any(low > high):
            raise ValueError(f"u_low must be <= u_high elementwise, got u_low={low.tolist()}, u_high={high.tolist()}")
        self.u_low = torch.as_tensor(low)
        self.u_high = torch.as_tensor(high)
        self.goal = torch.as_tensor(check_finite_vector("goal", goal, self.goal_dim))

    @property
    def goal_dim(self) -> int:
        """Number of position coordinates, ``len(position_indices)``."""
        return len(self.position_indices)

    def set_goal(self, goal: Sequence[float] | np.ndarray) -> None:
        """Move the goal ``(goal_dim,)``.

        Raises:
            ValueError: a wrong shape, a non-finite entry, or a goal the task rejects
                (:meth:`check_goal`, e.g. inside an obstacle).
        """
        self.goal = self.validate_goal(goal)

    def validate_goal(self, goal: Sequence[float] | np.ndarray | Tensor) -> Tensor:
        """``goal (goal_dim,)`` checked as :meth:`set_goal` checks it, as a float64 tensor, without moving the goal.

        Raises:
            ValueError: as :meth:`set_goal`.
        """
        new = torch.as_tensor(check_finite_vector("goal", goal, self.goal_dim))
        self.check_goal(new)
        return new

    def check_goal(self, goal: Tensor) -> None:
        """Raise ``ValueError`` if ``goal (goal_dim,)`` is not a valid goal; every finite goal is, by default."""
        del goal

    # --- dynamics -----------------------------------------------------------
    @abstractmethod
    def f(self, x: Tensor) -> Tensor:
        """Drift ``(..., nx) -> (..., nx)``."""

    @abstractmethod
    def g(self, x: Tensor) -> Tensor:
        """Input matrix ``(..., nx) -> (..., nx, nu)``."""

    def xdot(self, x: Tensor, u: Tensor) -> Tensor:
        """``f(x) + g(x) u`` for ``x (..., nx)``, ``u (..., nu)`` -> ``(..., nx)``."""
        return self.f(x) + (self.g(x) @ u.unsqueeze(-1)).squeeze(-1)

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """One explicit Euler step ``x + (f(x) + g(x) u) dt`` -> ``(..., nx)``: the plant (:meth:`step_model`).

        ``u`` is used as given (no clipping): callers keep it inside the box.
        """
        return euler_step(self.f, self.g, x, u, self.dt)

    def step_model(self) -> StepModel:
        """The plant's one-step map as the filter takes it: the explicit Euler step of ``f, g`` (:meth:`step`)."""
        return StepModel.integrate(self.f, self.g, self.dt, "euler")

    def disturbance_matrix(self) -> Tensor:
        """``D (nx, nd)``, float64: column ``k`` is the unit vector of state coordinate ``disturbance_dims[k]``."""
        return torch.eye(self.nx, dtype=torch.float64)[:, list(self.disturbance_dims)]

    def validate_mismatch(self, factors: Mapping[str, float]) -> dict[str, float]:
        """``factors`` (parameter name -> relative factor) checked: names in :attr:`MISMATCH_PARAMETERS`, finite > 0.

        Each factor must also lie in :data:`~safe_nav_envs.ranges.MISMATCH_FACTOR_RANGE`
        (``[0.1, 10]``): beyond, the true plant is another vehicle, not a mismatched one.

        Raises:
            ValueError: not a mapping, an unknown name (the message lists the allowed ones), or a
                factor that is not a finite number > 0 or lies outside the range.
        """
        if not isinstance(factors, Mapping):
            raise ValueError(f"model_mismatch must be a mapping parameter -> factor or None, got {factors!r}")
        allowed = self.MISMATCH_PARAMETERS
        unknown = sorted(str(k) for k in factors if k not in allowed)
        if unknown:
            raise ValueError(
                f"model_mismatch: unknown parameters {unknown} for {type(self).__name__}; "
                f"allowed: {list(allowed) if allowed else 'none'}"
            )
        out: dict[str, float] = {}
        for name, factor in factors.items():
            if isinstance(factor, bool) or not isinstance(factor, int | float | np.integer | np.floating):
                raise ValueError(f"model_mismatch[{name!r}] must be a finite number > 0, got {factor!r}")
            label = f"model_mismatch[{name!r}]"
            out[name] = check_in_range(
                label, _positive(label, factor), MISMATCH_FACTOR_RANGE, "the true parameter over the model's"
            )
        return out

    def mismatched(self, factors: Mapping[str, float]) -> TaskModel:
        """A copy of this model with each parameter of ``factors`` multiplied by its factor: the true plant.

        Only its dynamics (``f``, ``g``, ``step``) are meant to be used: the env steps it while
        planners and the filter keep this, the nominal model. Everything else is this model's
        (shared): the input box (the actuators' limits are known, the vehicle is not), the goal,
        costs and constraints, none of which depends on the scalable parameters; cached filter
        structures are not copied.

        Raises:
            ValueError: as :meth:`validate_mismatch`.
        """
        checked = self.validate_mismatch(factors)
        plant = copy.copy(self)
        plant.__dict__.pop("_certifiers", None)
        for name, factor in checked.items():
            setattr(plant, name, getattr(self, name) * factor)
        return plant

    def wrap_angles(self, x: Tensor) -> Tensor:
        """Wrap the angle coordinates of ``x (..., nx)`` into ``[-pi, pi)``.

        The dynamics, costs and barriers use angles only through their cosine
        and sine, so wrapping changes nothing but the representation.
        """
        if not self.angle_indices:
            return x
        x = x.clone()
        idx = list(self.angle_indices)
        x[..., idx] = torch.remainder(x[..., idx] + math.pi, 2 * math.pi) - math.pi
        return x

    def clip_action(self, u: Tensor) -> Tensor:
        """Clamp ``u (..., nu)`` into ``[u_low, u_high]``."""
        return torch.minimum(torch.maximum(u, self.u_low.to(u)), self.u_high.to(u))

    # --- costs --------------------------------------------------------------
    def position(self, x: Tensor) -> Tensor:
        """The position ``(..., goal_dim)`` of states ``x (..., nx)`` that the goal and costs refer to."""
        idx = self.position_indices
        if idx == tuple(range(idx[0], idx[0] + len(idx))):
            return x[..., idx[0] : idx[0] + len(idx)]  # a view: no gather in the planners' hot loop
        return x[..., list(idx)]

    def distance_to_goal(self, x: Tensor) -> Tensor:
        """``||position(x) - goal||`` -> ``(...)``."""
        return torch.linalg.vector_norm(self.position(x) - self.goal.to(x), dim=-1)

    def running_cost(self, x: Tensor, u: Tensor) -> Tensor:
        """Running cost ``r(x, u) -> (...)``; the default is the distance to the goal."""
        del u
        return self.distance_to_goal(x)

    def terminal_cost(self, x: Tensor) -> Tensor:
        """Terminal cost ``phi(x) -> (...)``; zero for both SafeNav tasks."""
        return torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)

    # --- safety -------------------------------------------------------------
    @abstractmethod
    def constraints(self, x: Tensor) -> Tensor:
        """The individual safety constraints ``(..., nx) -> (..., nc)``; each ``> 0`` is safe."""

    def safety(self, x: Tensor) -> Tensor:
        """The safety function ``l(x) = min_i constraints(x)_i -> (...)``; ``l <= 0`` is failure."""
        return self.constraints(x).min(dim=-1).values

    @abstractmethod
    def barriers(self) -> list[Barrier]:
        """The explicit barrier functions of the CBF filter, with their relative degrees.

        With ``barrier_form == "backup"`` the filter enforces :meth:`backup_set` instead;
        tasks then return the barriers of their first explicit form.
        """

    def validate_state(self, x: np.ndarray | Sequence[float]) -> np.ndarray:
        """Check a user-supplied state and return it as float64 ``(nx,)``."""
        return check_finite_vector("initial_state", x, self.nx)
