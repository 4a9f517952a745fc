"""The task-model interface shared by the envs, the planners and the filter.

A task model is the single source of truth for one task: control-affine
dynamics, costs, safety constraints, barriers, the goal and the initial-state
distribution. Everything is batch first (states ``(..., nx)``, inputs
``(..., nu)``), differentiable, and works in float32 or float64 and under
``torch.func``.
"""

from __future__ import annotations

import copy
import math
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from torch import Tensor

from safe_nav_envs.ranges import MISMATCH_FACTOR_RANGE, check_in_range
from wrappers.cbf.backup import BackupConditions
from wrappers.cbf.backup_spec import BackupSpec, ParameterBox, ParameterCase
from wrappers.cbf.barrier import Barrier, psi_sequence
from wrappers.cbf.config import SafetyFilterConfig
from wrappers.cbf.model import StepModel, euler_step
from wrappers.cbf.robust import Disturbance

__all__ = ["StressController", "TaskModel", "check_finite_vector"]


def __getattr__(name: str) -> Any:
    """``NominalInput``: the old name of :data:`StressController`, kept one release (``DeprecationWarning``)."""
    if name == "NominalInput":
        warnings.warn("NominalInput is deprecated: use StressController", DeprecationWarning, stacklevel=2)
        return StressController
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class _RenamedClassVar:
    """A class attribute's old name, read through to the new one with a ``DeprecationWarning``."""

    def __init__(self, new: str) -> None:
        self.new = new

    def __set_name__(self, owner: type, name: str) -> None:
        self.old = name

    def __get__(self, obj: object, owner: type) -> Any:
        warnings.warn(f"{self.old} is deprecated: use {self.new}", DeprecationWarning, stacklevel=2)
        return getattr(owner, self.new)


#: ``(x (..., nx), w (..., nu)) -> u (..., nu)``: a stress controller; ``w`` is
#: uniform noise in ``[0, 1)`` drawn by the caller's generator (ignored by deterministic ones).
StressController = Callable[[Tensor, Tensor], Tensor]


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


class TaskModel(ABC):
    """A control-affine task ``x_dot = f(x) + g(x) u`` with costs and constraints.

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
    #: The stress controllers, name -> method ``(x (..., nx), w (..., nu)) -> u (..., nu)``:
    #: uniformly random in the box and full input at the nearest constraint; tasks add their own.
    STRESS_CONTROLLERS: ClassVar[Mapping[str, str]] = MappingProxyType(
        {"random": "uniform_input", "adversarial": "adversarial_input"}
    )
    #: Deprecated: the old name of :attr:`STRESS_CONTROLLERS` (a subclass that sets it still works, with a warning).
    NOMINAL_INPUTS: ClassVar[Any] = _RenamedClassVar("STRESS_CONTROLLERS")
    #: The named start sets of the stress suite, name -> method ``(rng) -> (nx,)`` (:meth:`start_sets`): the
    #: env's start distribution and states uniform in the set the filter certifies; tasks add their own.
    START_SETS: ClassVar[Mapping[str, str]] = MappingProxyType(
        {"env": "sample_initial_state", "certified": "sample_certified_state"}
    )
    #: Rejection sampling of the start sets: candidates per round (one batched test) and rounds before giving up.
    REJECTION_BATCH: ClassVar[int] = 128
    REJECTION_ROUNDS: ClassVar[int] = 1000
    #: The env's ``barrier_form`` choices, if the task offers several barrier sets (the first is the default).
    #: ``"backup"`` is the backup-set CBF of :meth:`make_backup_spec`; the others are explicit barriers.
    barrier_forms: tuple[str, ...] = ()
    #: The selected form (one of ``barrier_forms``); ``None`` for a task with one barrier set.
    barrier_form: str | None = None
    #: The disturbance bound the start distribution is certified against (:meth:`start_certified`);
    #: ``0``: the nominal certificate. An env with a ``disturbance`` sets it to its ``disturbance_bound``.
    start_disturbance_bound: float = 0.0
    #: The true plant's ``model_mismatch`` factors the start distribution is certified for
    #: (:meth:`start_certified`); ``None``: the model's. An env with a ``model_mismatch`` sets it.
    start_mismatch: Mapping[str, float] | None = None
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

    # --- the backup-set CBF ---------------------------------------------------
    #: The backup rollout's steps, sampling, conditions' gain (1/s) and tightening (units of ``l``): a task
    #: with a backup controller sets them (DECISIONS.md#backup-cbf-defaults); ``None``: the task has none.
    BACKUP_STEPS: ClassVar[int | None] = None
    BACKUP_SAMPLE_EVERY: ClassVar[int] = 1
    BACKUP_ALPHA: ClassVar[float] = 5.0
    BACKUP_MARGIN: ClassVar[float] = 0.0
    #: The rollout length of the robust backup (:meth:`robust_backup_input`); ``None``: ``BACKUP_STEPS``.
    ROBUST_BACKUP_STEPS: ClassVar[int | None] = None

    @property
    def has_backup(self) -> bool:
        """Whether the task has a backup controller and backup set (:attr:`BACKUP_STEPS` set)."""
        return self.BACKUP_STEPS is not None

    def step_model(self) -> StepModel:
        """The plant's one-step map as the filter takes it: the explicit Euler step of ``f, g`` (:meth:`step`)."""
        return StepModel.integrate(self.f, self.g, self.dt, "euler")

    def backup_input(self, x: Tensor) -> Tensor:
        """The backup controller ``pi_b``: smooth, inside the box, ``(..., nx) -> (..., nu)``.

        Raises:
            NotImplementedError: the task has no backup controller.
        """
        raise NotImplementedError(f"{type(self).__name__} has no backup controller")

    def backup_terminal(self, x: Tensor) -> Tensor:
        """The backup set ``h_S(x) >= 0`` (invariant under ``pi_b``, inside the safe set): ``(...)`` or ``(..., nt)``.

        Raises:
            NotImplementedError: the task has no backup set.
        """
        raise NotImplementedError(f"{type(self).__name__} has no backup set")

    def robust_backup_input(self, x: Tensor) -> Tensor:
        """The backup controller of a parameter box (:meth:`make_backup_spec`): safe for every parameter in it.

        The default is :meth:`backup_input`; a task whose backup relies on a parameter (the
        quadrotor's hover thrust on the mass) overrides it.
        """
        return self.backup_input(x)

    def robust_backup_terminal(self, plant: TaskModel) -> Callable[[Tensor], Tensor]:
        """The backup set of :meth:`robust_backup_input` on ``plant`` (this model at other parameters).

        The default is ``plant``'s :meth:`backup_terminal` (a set that moves with the parameters, as
        the unicycle's turning circle with its speed, moves with them there).
        """
        return plant.backup_terminal

    def make_backup_spec(self, parameter_box: Sequence[tuple[str, float, float]] | None = None) -> BackupSpec:
        """This task's backup-set CBF, whatever ``barrier_form`` is: controller, backup set, model, rollout settings.

        Args:
            parameter_box: ``((name, low, high), ...)`` factors on :attr:`MISMATCH_PARAMETERS` (as
                ``SafetyFilterConfig.parameter_box``): the spec then certifies every parameter of the
                box at once, with :meth:`robust_backup_input` and, per point, :meth:`mismatched`'s
                model and :meth:`robust_backup_terminal`. ``None``: the nominal spec.

        Raises:
            NotImplementedError: the task has no backup controller.
            ValueError: a box naming a parameter not in :attr:`MISMATCH_PARAMETERS`, or a bad factor.
        """
        steps = self.BACKUP_STEPS
        if steps is None:
            raise NotImplementedError(f"{type(self).__name__} has no backup controller")
        box = None if parameter_box is None else self._parameter_box(parameter_box)
        if box is not None and self.ROBUST_BACKUP_STEPS is not None:
            steps = self.ROBUST_BACKUP_STEPS
        return BackupSpec(
            self.backup_input if box is None else self.robust_backup_input,
            self.constraints,
            self.backup_terminal if box is None else self.robust_backup_terminal(self),
            dt=self.dt,
            steps=steps,
            sample_every=self.BACKUP_SAMPLE_EVERY,
            alpha=self.BACKUP_ALPHA,
            margin=self.BACKUP_MARGIN,
            model=self.step_model(),
            parameters=box,
            at_parameters=None if box is None else self._at_parameters,
        )

    def _parameter_box(self, rows: Sequence[tuple[str, float, float]]) -> ParameterBox:
        """``((name, low, high), ...)`` factors as a :class:`~wrappers.cbf.backup_spec.ParameterBox`, names checked."""
        checked = SafetyFilterConfig(parameter_box=tuple(rows)).parameter_box
        assert checked is not None
        self.validate_mismatch({name: low for name, low, _ in checked})
        self.validate_mismatch({name: high for name, _, high in checked})
        return ParameterBox({name: low for name, low, _ in checked}, {name: high for name, _, high in checked})

    def _at_parameters(self, factors: Mapping[str, float]) -> ParameterCase:
        """The model and backup set at a point of a parameter box (``factors`` on :attr:`MISMATCH_PARAMETERS`)."""
        plant = self.mismatched(factors)
        return ParameterCase(plant.step_model(), self.robust_backup_terminal(plant))

    def backup_spec(self, parameter_box: Sequence[tuple[str, float, float]] | None = None) -> BackupSpec | None:
        """The backup-set CBF the filter enforces: :meth:`make_backup_spec` if the form is ``"backup"``, else ``None``.

        ``wrappers.CBFSafetyFilter`` reads it (and :meth:`barriers` when it is ``None``).
        """
        return self.make_backup_spec(parameter_box) if self.barrier_form == "backup" else None

    def make_backup_set(self) -> BackupSpec:
        """Deprecated name of :meth:`make_backup_spec` (one release)."""
        warnings.warn("TaskModel.make_backup_set is deprecated: use make_backup_spec", DeprecationWarning, 2)
        return self.make_backup_spec()

    def backup_set(self) -> BackupSpec | None:
        """Deprecated name of :meth:`backup_spec` (one release)."""
        warnings.warn("TaskModel.backup_set is deprecated: use backup_spec", DeprecationWarning, 2)
        return self.backup_spec()

    def certifier(
        self,
        disturbance_bound: float = 0.0,
        parameter_box: Sequence[tuple[str, float, float]] | None = None,
        backend: Literal["auto", "torch"] = "auto",
    ) -> BackupConditions:
        """The one certifier of this task's backup (``wrappers.cbf.backup.BackupConditions``), built once per key.

        Args:
            disturbance_bound: ``d_max >= 0`` along :meth:`disturbance_matrix` the certificate is
                robust to (the robust filter's, :mod:`wrappers.cbf.robust`); ``0``: none.
            parameter_box: As :meth:`make_backup_spec`.
            backend: ``"auto"`` (generated C) or ``"torch"`` (eager, differentiable: :meth:`backup_margin`).

        Raises:
            NotImplementedError: the task has no backup controller.
            ValueError: a bad bound or box.
        """
        box = None if parameter_box is None else SafetyFilterConfig(parameter_box=tuple(parameter_box)).parameter_box
        key = (float(disturbance_bound), box, backend)
        cache = self.__dict__.setdefault("_certifiers", {})
        if key not in cache:
            if not (math.isfinite(key[0]) and key[0] >= 0):
                raise ValueError(f"disturbance_bound must be finite and >= 0, got {disturbance_bound!r}")
            low, high = self.u_low.numpy(), self.u_high.numpy()
            spec = self.make_backup_spec(box)
            cert = BackupConditions(None, None, spec, self.nx, self.nu, low, high, backend=backend)
            if key[0] > 0 and self.disturbance_dims:
                cert = cert.with_disturbance(Disturbance(key[0], self.disturbance_matrix().numpy()))
            cache[key] = cert
        return cache[key]

    def backup_margin(self, x: Tensor) -> Tensor:
        """The backup certificate of states ``x (..., nx)``: ``(...)``, ``>= 0`` where :meth:`certified`.

        The lowest tightened value (``l - BACKUP_MARGIN`` at every step of the backup trajectory,
        ``h_S - BACKUP_MARGIN`` at its end): the eager backend of :meth:`certifier`, differentiable by
        autograd: the planners' filter-aware penalty (``penalty_on="backup"``) is a soft penalty on
        it. Whatever ``barrier_form`` is.

        Raises:
            NotImplementedError: the task has no backup controller.
        """
        return self.certifier(backend="torch").lowest_torch(x)

    def certified(
        self,
        x: Tensor,
        disturbance_bound: float = 0.0,
        parameter_box: Sequence[tuple[str, float, float]] | None = None,
        backend: Literal["auto", "torch"] = "auto",
    ) -> Tensor:
        """Whether the backup trajectory from ``x (..., nx)`` is safe and ends in the backup set: bool ``(...)``.

        Asked of :meth:`certifier` (``backend``: generated C, or eager torch, which needs no kernel
        build and agrees but for rounding at the boundary), robustly to ``disturbance_bound`` and
        for every parameter of ``parameter_box`` if given: the set the backup-set filter keeps invariant.
        """
        x = torch.as_tensor(x, dtype=torch.float64)
        cert = self.certifier(disturbance_bound, parameter_box, backend)
        if backend == "torch" and disturbance_bound == 0:
            with torch.no_grad():
                return cert.lowest_torch(x) >= 0.0
        flat = x.detach().reshape(-1, self.nx).numpy()
        return torch.as_tensor(cert.certified(flat)).reshape(x.shape[:-1])

    def start_certified(self, x: Tensor) -> Tensor:
        """The certificate the start distribution is cut to, for ``x (..., nx)``: bool ``(...)``.

        :meth:`certified` (eager: no kernel build for drawing starts); and, when the env perturbs the
        plant, also certified for the plant it steps: robustly at :attr:`start_disturbance_bound`
        (an env with a disturbance sets it to its ``disturbance_bound``: the robust filter's own
        certificate) and, with :attr:`start_mismatch` (an env with a ``model_mismatch`` sets it), for
        the true plant's parameters with :meth:`robust_backup_input` (a one-point parameter box; a
        plant outside what that backup can hold, such as a quadrotor too light to rest in the room
        under it, is certified with its own :meth:`backup_input` at its own parameters instead).
        From a start no backup can save on the plant the env steps, no filter can be sure to stay
        safe, as none can from an uncertified state of an unperturbed plant (DECISIONS.md#robust-starts).
        """
        ok = self.certified(x, backend="torch")
        bound, factors = self.start_disturbance_bound, self.start_mismatch
        bound = bound if bound > 0 and self.disturbance_dims else 0.0
        if bound == 0 and not factors:
            return ok
        box = tuple((name, factors[name], factors[name]) for name in sorted(factors)) if factors else None
        if box is not None:
            spec = self.make_backup_spec(box)
            try:
                spec.cases(self.step_model())  # the robust backup's rest point and backup set at the true parameters
            except ValueError:  # outside the robust backup's range (e.g. no rest point): the plant's own backup
                assert factors is not None
                return ok & self.mismatched(factors).certified(x, bound)
        return ok & self.certified(x, bound, box)

    def filter_certifies(self, x: Tensor) -> Tensor:
        """Whether the filter of the selected ``barrier_form`` holds from ``x (..., nx)``: bool ``(...)``.

        The backup-set CBF: :meth:`certified`. Explicit barriers: :meth:`in_barrier_safe_set` of
        :meth:`barriers`. The start sets other than ``"env"`` are cut to it.
        """
        if self.backup_spec() is None:
            return self.in_barrier_safe_set(torch.as_tensor(x, dtype=torch.float64))
        return self.certified(x)

    def in_barrier_safe_set(self, x: Tensor, barriers: Sequence[Barrier] | None = None) -> Tensor:
        """Whether every input-free ``psi_i`` of every barrier is ``>= 0`` -> bool ``(...)``.

        For ``frozen_input`` barriers only the orders that cannot depend on the
        input are checked (``psi_0``, ``psi_1``): their later orders are
        conditions on the input, not on the state.
        """
        barriers = self.barriers() if barriers is None else barriers
        x = torch.as_tensor(x, dtype=torch.float64)
        ok = torch.ones(x.shape[:-1], dtype=torch.bool)
        with torch.enable_grad():
            for barrier in barriers:
                if barrier.frozen_input:
                    probe = Barrier(barrier.h, min(barrier.relative_degree, 2), barrier.alphas[:2], barrier.name)  # type: ignore[index]
                else:
                    probe = barrier
                for psi in psi_sequence(probe, self.f, x):
                    ok &= psi.detach() >= 0
        return ok

    # --- stress controllers -------------------------------
    def __init_subclass__(cls, **kwargs: Any) -> None:
        """A subclass written against the old name ``NOMINAL_INPUTS`` keeps working, with a ``DeprecationWarning``."""
        super().__init_subclass__(**kwargs)
        old = cls.__dict__.get("NOMINAL_INPUTS")
        if old is not None and not isinstance(old, _RenamedClassVar):
            warnings.warn(
                f"{cls.__name__}.NOMINAL_INPUTS is deprecated: name it STRESS_CONTROLLERS", DeprecationWarning, 2
            )
            if "STRESS_CONTROLLERS" not in cls.__dict__:
                cls.STRESS_CONTROLLERS = old
            cls.NOMINAL_INPUTS = _RenamedClassVar("STRESS_CONTROLLERS")

    def nominal_inputs(self) -> dict[str, StressController]:
        """Deprecated: :meth:`stress_controllers` (kept one release)."""
        warnings.warn("nominal_inputs() is deprecated: use stress_controllers()", DeprecationWarning, stacklevel=2)
        return self.stress_controllers()

    def stress_controllers(self) -> dict[str, StressController]:
        """The stress controllers a safety filter must survive, by name (:attr:`STRESS_CONTROLLERS`).

        ``agents.StressAgent`` runs any of them in the evaluation loop.
        """
        return {name: getattr(self, method) for name, method in self.STRESS_CONTROLLERS.items()}

    def uniform_input(self, x: Tensor, w: Tensor) -> Tensor:
        """``u_low + w (u_high - u_low)``: uniform in the box for ``w (..., nu)`` uniform in ``[0, 1)``."""
        del x
        low, high = self.u_low.to(w), self.u_high.to(w)
        return low + w * (high - low)

    def adversarial_input(self, x: Tensor, w: Tensor | None = None) -> Tensor:
        """Full input driving at the nearest constraint: ``(..., nx) -> (..., nu)`` on the box's corners (``w`` unused).

        The default picks the corner of the input box that lowers the constraint
        nearest to violation most over two Euler steps (so that inputs acting
        through a velocity count too); tasks override it with a geometric rule.
        """
        del w
        nu = self.nu
        corners = torch.cartesian_prod(*[torch.stack((self.u_low, self.u_high)).to(x)[:, i] for i in range(nu)])
        corners = corners.reshape(-1, nu)  # (C, nu)
        nearest = self.constraints(x).argmin(-1, keepdim=True)  # (..., 1)
        xc = x.unsqueeze(-2).expand(*x.shape[:-1], corners.shape[0], self.nx)
        ahead = self.step(self.step(xc, corners), corners)  # (..., C, nx)
        index = nearest.unsqueeze(-2).expand(*nearest.shape[:-1], corners.shape[0], 1)
        value = self.constraints(ahead).gather(-1, index).squeeze(-1)  # (..., C)
        return corners[value.argmin(-1)]

    # --- starts -------------------------------------------------------------
    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Draw one start ``(nx,)`` float64 from the task's documented distribution.

        A task overrides either this method or the pair :meth:`initial_candidate` and
        :meth:`initial_accepted`; the default is rejection sampling with the pair: candidates
        from ``rng`` one at a time until one is accepted. The pair lets the vector env
        (``safe_nav_envs.envs.vector``) test the candidates of many envs in one batched call
        while drawing exactly the same starts from each env's generator.

        Raises:
            NotImplementedError: the task defines neither.
        """
        while True:
            x = self.initial_candidate(rng)
            if bool(self.initial_accepted(torch.as_tensor(x))):
                return x

    def initial_candidate(self, rng: np.random.Generator) -> np.ndarray:
        """One candidate start ``(nx,)`` float64 of the rejection sampler :meth:`sample_initial_state`.

        Raises:
            NotImplementedError: the task overrides :meth:`sample_initial_state` instead.
        """
        del rng
        raise NotImplementedError(
            f"{type(self).__name__} must define sample_initial_state, or initial_candidate and initial_accepted"
        )

    def initial_accepted(self, x: Tensor) -> Tensor:
        """Whether candidate starts ``x (..., nx)`` are accepted: bool ``(...)``; every candidate by default.

        Must not depend on the batch: a candidate's verdict is the same alone and in a batch.
        """
        return torch.ones(x.shape[:-1], dtype=torch.bool)

    @property
    def batched_starts(self) -> bool:
        """Whether :meth:`sample_initial_state` is the default rejection loop over :meth:`initial_candidate`.

        Only then can many generators' candidates be tested at once (the vector env's batched
        resets); a task (or instance) with its own sampler is drawn from one start at a time.
        """
        own = "sample_initial_state" in vars(self) or type(self).sample_initial_state is not (
            TaskModel.sample_initial_state
        )
        return not own and type(self).initial_candidate is not TaskModel.initial_candidate

    @staticmethod
    def accepted_by_all(x: Tensor, tests: Sequence[Callable[[Tensor], Tensor]]) -> Tensor:
        """``tests[0](x) & tests[1](x) & ...`` -> bool ``(...)``, each test run only where the earlier ones hold.

        One state ``(nx,)`` is tested as ``bool(t0(x)) and bool(t1(x))`` would; a batch
        ``(..., nx)`` runs each later test once, on the rows still accepted (so an expensive
        test runs only where a cheap one passed, as in a single rejection draw).
        """
        if x.dim() == 1:
            ok = torch.ones((), dtype=torch.bool)
            for test in tests:
                ok = torch.as_tensor(test(x)).to(torch.bool)
                if not bool(ok):
                    return ok
            return ok
        flat = x.reshape(-1, x.shape[-1])
        ok = torch.ones(flat.shape[0], dtype=torch.bool)
        for test in tests:
            rows = ok.nonzero().squeeze(-1)
            if rows.numel() == 0:
                break
            ok[rows] = torch.as_tensor(test(flat[rows])).to(torch.bool)
        return ok.reshape(x.shape[:-1])

    def start_sets(self) -> dict[str, Callable[[np.random.Generator], np.ndarray]]:
        """The named start sets (:attr:`START_SETS`), name -> ``rng -> (nx,)`` float64.

        ``"env"`` is :meth:`sample_initial_state` (what ``env.reset`` draws), ``"certified"``
        :meth:`sample_certified_state`; the stress suite (``agents.harness.stress``) runs every one.
        """
        return {name: getattr(self, method) for name, method in self.START_SETS.items()}

    def certified_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The box ``(low (nx,), high (nx,))`` that :meth:`sample_certified_state` draws in; tasks define it.

        Raises:
            NotImplementedError: the task defines none.
        """
        raise NotImplementedError(f"{type(self).__name__} defines no certified_box for sample_certified_state")

    def sample_certified_state(self, rng: np.random.Generator) -> np.ndarray:
        """A state ``(nx,)`` uniform in :meth:`certified_box` intersected with the set :meth:`filter_certifies`.

        Rejection sampling: uniform candidates in the box, the first one the filter certifies
        (so the draw is exactly uniform on the intersection); angles are drawn in ``[-pi, pi)``
        if the box spans them so.

        Raises:
            RuntimeError: no candidate of ``REJECTION_BATCH * REJECTION_ROUNDS`` was certified.
        """
        low, high = self.certified_box()
        return self.sample_accepted(rng, lambda r, n: r.uniform(low, high, size=(n, self.nx)), "certified_box")

    def sample_accepted(
        self, rng: np.random.Generator, draw: Callable[[np.random.Generator, int], np.ndarray], what: str
    ) -> np.ndarray:
        """The first of the candidates ``draw(rng, n) -> (n, nx)`` that :meth:`filter_certifies` (float64 ``(nx,)``).

        Candidates come in rounds of :attr:`REJECTION_BATCH` (one batched test per round), so the
        result is deterministic given ``rng``'s state and uniform on the accepted part of ``draw``'s
        distribution.

        Raises:
            RuntimeError: no candidate was accepted in :attr:`REJECTION_ROUNDS` rounds (``what`` names the set).
        """
        for _ in range(self.REJECTION_ROUNDS):
            candidates = np.asarray(draw(rng, self.REJECTION_BATCH), dtype=np.float64)
            ok = self.filter_certifies(torch.as_tensor(candidates)).numpy()
            if ok.any():
                return candidates[int(np.argmax(ok))].copy()
        n = self.REJECTION_BATCH * self.REJECTION_ROUNDS
        raise RuntimeError(f"{type(self).__name__}: none of {n} candidates in {what} is certified by the filter")

    def validate_state(self, x: np.ndarray | Sequence[float]) -> np.ndarray:
        """Check a user-supplied state and return it as float64 ``(nx,)``."""
        return check_finite_vector("initial_state", x, self.nx)
