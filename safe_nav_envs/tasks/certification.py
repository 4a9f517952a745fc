"""A task model's backup certification: its backup controller and set, and the one certifier built from them.

:class:`BackupCertification` is the part of :class:`~safe_nav_envs.tasks.base.TaskModel` that
turns the task's backup controller ``pi_b`` and backup set ``h_S`` into the backup-set CBF
(:meth:`~BackupCertification.make_backup_spec`, a ``wrappers.BackupSpec`` on the task's step
model) and asks one certifier (``wrappers.cbf.backup.BackupConditions``) whether states are
certified: for the env's start cut, the filter and the planners' filter-aware penalty alike.
"""

from __future__ import annotations

import math
import warnings
from abc import abstractmethod
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, ClassVar, Literal, NamedTuple, cast

import torch
from torch import Tensor

from safe_nav_envs.tasks.renames import RenamedClassVar, adopt_renamed
from wrappers.cbf.backup import BackupConditions
from wrappers.cbf.backup_choice import DEFAULT_HYSTERESIS, MultiBackupConditions
from wrappers.cbf.backup_spec import BackupSpec, ParameterBox, ParameterCase
from wrappers.cbf.barrier import Barrier, psi_sequence
from wrappers.cbf.config import SafetyFilterConfig
from wrappers.cbf.model import StepModel
from wrappers.cbf.robust import Disturbance

if TYPE_CHECKING:
    from safe_nav_envs.tasks.base import TaskModel

__all__ = ["BackupCertification", "Certifier", "NamedBackup"]

#: What :meth:`BackupCertification.certifier` returns: one backup's certifier, or several backups' (their union).
Certifier = BackupConditions | MultiBackupConditions


class NamedBackup(NamedTuple):
    """One backup controller of a task with its backup set (:meth:`BackupCertification.backups`).

    Attributes:
        name: The backup's name (reported as the filter's chosen backup, ``info["cbf_backup"]``).
        controller: ``pi_b``, smooth and inside the input box, ``(..., nx) -> (..., nu)``.
        terminal: Its backup set ``h_S >= 0`` (invariant under ``pi_b``, inside the safe set).
    """

    name: str
    controller: Callable[[Tensor], Tensor]
    terminal: Callable[[Tensor], Tensor]


class BackupCertification:
    """The backup-set CBF and its certifier of a task model (a base of :class:`~safe_nav_envs.tasks.base.TaskModel`)."""

    #: The disturbance bound the start distribution is certified against (:meth:`start_certified`);
    #: ``0``: the nominal certificate. An env with a ``disturbance`` sets it to its ``disturbance_bound``.
    start_disturbance_bound: float = 0.0
    #: The true plant's ``model_mismatch`` factors the start distribution is certified for
    #: (:meth:`start_certified`); ``None``: the model's. An env with a ``model_mismatch`` sets it.
    start_mismatch: Mapping[str, float] | None = None

    if TYPE_CHECKING:  # what the certification needs of the task model
        nx: int
        nu: int
        dt: float
        u_low: Tensor
        u_high: Tensor
        barrier_form: str | None
        disturbance_dims: tuple[int, ...]

        @abstractmethod
        def f(self, x: Tensor) -> Tensor: ...

        @abstractmethod
        def constraints(self, x: Tensor) -> Tensor: ...

        @abstractmethod
        def barriers(self) -> list[Barrier]: ...

        @abstractmethod
        def step_model(self) -> StepModel: ...

        @abstractmethod
        def disturbance_matrix(self) -> Tensor: ...

        @abstractmethod
        def validate_mismatch(self, factors: Mapping[str, float]) -> dict[str, float]: ...

        @abstractmethod
        def mismatched(self, factors: Mapping[str, float]) -> TaskModel: ...

    #: The backup rollout's steps, sampling, conditions' gain (1/s) and tightening (units of ``l``): a task
    #: with a backup controller sets them (DECISIONS.md#backup-cbf-defaults); ``None``: the task has none.
    BACKUP_STEPS: ClassVar[int | None] = None
    BACKUP_SAMPLE_EVERY: ClassVar[int] = 1
    BACKUP_ALPHA: ClassVar[float] = 5.0
    BACKUP_TIGHTENING: ClassVar[float] = 0.0
    #: Deprecated: the old name of :attr:`BACKUP_TIGHTENING` (a subclass that sets it still works, with a warning).
    BACKUP_MARGIN: ClassVar[Any] = RenamedClassVar("BACKUP_TIGHTENING")
    #: The rollout length of the robust backup (:meth:`robust_backup_input`); ``None``: ``BACKUP_STEPS``.
    ROBUST_BACKUP_STEPS: ClassVar[int | None] = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """A subclass written against the old name ``BACKUP_MARGIN`` keeps working, with a ``DeprecationWarning``."""
        super().__init_subclass__(**kwargs)
        adopt_renamed(cls, "BACKUP_MARGIN", "BACKUP_TIGHTENING")

    @property
    def has_backup(self) -> bool:
        """Whether the task has a backup controller and backup set (:attr:`BACKUP_STEPS` set)."""
        return self.BACKUP_STEPS is not None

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

    def backups(self) -> tuple[NamedBackup, ...]:
        """The task's backup controllers with their sets, the *primary* first: certified by any (union).

        The default is the one backup :meth:`backup_input` / :meth:`backup_terminal`, named
        ``"backup"``; a task with several (the unicycle's left and right turns and straight line)
        overrides it. The filter imposes the conditions of the one it chooses
        (:class:`wrappers.cbf.backup_choice.MultiBackupConditions`); the env's start distribution
        is cut to the primary's certificate (:meth:`start_certified`), the stress suite's start sets to
        the union's (:meth:`filter_certifies`).
        """
        return (NamedBackup("backup", self.backup_input, self.backup_terminal),)

    #: How much larger (units of the certificate) another backup's certificate must be before the filter
    #: leaves its chosen backup (:class:`wrappers.cbf.backup_choice.MultiBackupConditions`).
    BACKUP_HYSTERESIS: ClassVar[float] = DEFAULT_HYSTERESIS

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

    def make_backup_spec(
        self, parameter_box: Sequence[tuple[str, float, float]] | None = None, backup: str | None = None
    ) -> BackupSpec:
        """One backup-set CBF of this task, whatever ``barrier_form`` is: controller, backup set, model, rollout.

        Args:
            parameter_box: ``((name, low, high), ...)`` factors on :attr:`MISMATCH_PARAMETERS` (as
                ``SafetyFilterConfig.parameter_box``): the spec then certifies every parameter of the
                box at once, with :meth:`robust_backup_input` and, per point, :meth:`mismatched`'s
                model and :meth:`robust_backup_terminal` (the primary backup's robust form; ``backup``
                must then be ``None``). ``None``: the nominal spec.
            backup: The name of one of :meth:`backups`; ``None``: the primary.

        Raises:
            NotImplementedError: the task has no backup controller.
            ValueError: a box naming a parameter not in :attr:`MISMATCH_PARAMETERS`, a bad factor, an
                unknown ``backup``, or a ``backup`` with a box.
        """
        steps = self.BACKUP_STEPS
        if steps is None:
            raise NotImplementedError(f"{type(self).__name__} has no backup controller")
        box = None if parameter_box is None else self._parameter_box(parameter_box)
        if box is not None and backup is not None:
            raise ValueError("a parameter box certifies with the primary backup's robust form: pass backup=None")
        named = {b.name: b for b in self.backups()}
        if backup is not None and backup not in named:
            raise ValueError(f"unknown backup {backup!r}; {type(self).__name__} has {sorted(named)}")
        chosen = self.backups()[0] if backup is None else named[backup]
        if box is not None and self.ROBUST_BACKUP_STEPS is not None:
            steps = self.ROBUST_BACKUP_STEPS
        return BackupSpec(
            chosen.controller if box is None else self.robust_backup_input,
            self.constraints,
            chosen.terminal if box is None else self.robust_backup_terminal(cast("TaskModel", self)),
            dt=self.dt,
            steps=steps,
            sample_every=self.BACKUP_SAMPLE_EVERY,
            alpha=self.BACKUP_ALPHA,
            tightening=self.BACKUP_TIGHTENING,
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

    def make_backup_specs(
        self, parameter_box: Sequence[tuple[str, float, float]] | None = None
    ) -> Mapping[str, BackupSpec]:
        """Every backup's spec, name -> :class:`~wrappers.cbf.backup_spec.BackupSpec`, the primary first.

        With a ``parameter_box`` the one robust spec of :meth:`make_backup_spec` (the primary's name).

        Raises:
            NotImplementedError: the task has no backup controller.
            ValueError: as :meth:`make_backup_spec`.
        """
        if parameter_box is not None:
            return MappingProxyType({self.backups()[0].name: self.make_backup_spec(parameter_box)})
        return MappingProxyType({b.name: self.make_backup_spec(backup=b.name) for b in self.backups()})

    def backup_specs(
        self, parameter_box: Sequence[tuple[str, float, float]] | None = None
    ) -> Mapping[str, BackupSpec] | None:
        """The backup-set CBFs the filter enforces (:meth:`make_backup_specs`) if the form is ``"backup"``, else None.

        ``wrappers.CBFSafetyFilter`` reads it (one backup: :meth:`backup_spec`'s; several: their
        union, with ``SafetyFilterConfig.backup_hysteresis`` or :attr:`BACKUP_HYSTERESIS`).
        """
        return self.make_backup_specs(parameter_box) if self.barrier_form == "backup" else None

    def backup_spec(self, parameter_box: Sequence[tuple[str, float, float]] | None = None) -> BackupSpec | None:
        """The primary backup-set CBF: :meth:`make_backup_spec` if the form is ``"backup"``, else ``None``.

        ``wrappers.CBFSafetyFilter`` reads :meth:`backup_specs` (every backup) where the task has it,
        else this (and :meth:`barriers` when it is ``None``).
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
        backups: Literal["all", "primary"] = "all",
    ) -> Certifier:
        """The one certifier of this task's backups, built once per key.

        Args:
            disturbance_bound: ``d_max >= 0`` along :meth:`disturbance_matrix` the certificate is
                robust to (the robust filter's, :mod:`wrappers.cbf.robust`); ``0``: none.
            parameter_box: As :meth:`make_backup_spec` (the primary's robust backup only).
            backend: ``"auto"`` (generated C) or ``"torch"`` (eager, differentiable: :meth:`backup_margin`).
            backups: ``"all"``: the union of :meth:`backups` (a ``MultiBackupConditions`` when there
                are several); ``"primary"``: the first alone (a ``BackupConditions``).

        Raises:
            NotImplementedError: the task has no backup controller.
            ValueError: a bad bound, box or ``backups``.
        """
        if backups not in ("all", "primary"):
            raise ValueError(f"backups must be 'all' or 'primary', got {backups!r}")
        box = None if parameter_box is None else SafetyFilterConfig(parameter_box=tuple(parameter_box)).parameter_box
        key = (float(disturbance_bound), box, backend, backups)
        cache = self.__dict__.setdefault("_certifiers", {})
        if key not in cache:
            if not (math.isfinite(key[0]) and key[0] >= 0):
                raise ValueError(f"disturbance_bound must be finite and >= 0, got {disturbance_bound!r}")
            low, high = self.u_low.numpy(), self.u_high.numpy()
            specs = dict(self.make_backup_specs(box))
            if backups == "primary":
                specs = dict([next(iter(specs.items()))])
            members = [
                BackupConditions(None, None, s, self.nx, self.nu, low, high, backend=backend) for s in specs.values()
            ]
            if key[0] > 0 and self.disturbance_dims:
                d = Disturbance(key[0], self.disturbance_matrix().numpy())
                members = [m.with_disturbance(d) for m in members]
            cache[key] = (
                members[0] if len(members) == 1 else MultiBackupConditions(members, list(specs), self.BACKUP_HYSTERESIS)
            )
        return cache[key]

    def backup_margin(self, x: Tensor) -> Tensor:
        """The backup certificate of states ``x (..., nx)``: ``(...)``, ``>= 0`` where :meth:`certified`.

        The lowest tightened value (``l - BACKUP_TIGHTENING`` at every step of the backup trajectory,
        ``h_S - BACKUP_TIGHTENING`` at its end), the largest over :meth:`backups` (the union): the
        eager backend of :meth:`certifier`, differentiable by autograd: the planners' filter-aware
        penalty (``penalty_on="backup"``) is a soft penalty on it. Whatever ``barrier_form`` is.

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
        backups: Literal["all", "primary"] = "all",
    ) -> Tensor:
        """Whether some backup's trajectory from ``x (..., nx)`` is safe and ends in its backup set: bool ``(...)``.

        Asked of :meth:`certifier` (``backend``: generated C, or eager torch, which needs no kernel
        build and agrees but for rounding at the boundary), robustly to ``disturbance_bound`` and
        for every parameter of ``parameter_box`` if given: the set the backup-set filter keeps
        invariant (``backups="primary"``: the primary backup's alone).
        """
        x = torch.as_tensor(x, dtype=torch.float64)
        cert = self.certifier(disturbance_bound, parameter_box, backend, backups)
        if backend == "torch" and disturbance_bound == 0:
            with torch.no_grad():
                return cert.lowest_torch(x) >= 0.0
        flat = x.detach().reshape(-1, self.nx).numpy()
        return torch.as_tensor(cert.certified(flat)).reshape(x.shape[:-1])

    def start_certified(self, x: Tensor) -> Tensor:
        """The certificate the start distribution is cut to, for ``x (..., nx)``: bool ``(...)``.

        :meth:`certified` by the *primary* backup (eager: no kernel build for drawing starts; the
        primary's set lies inside the union the filter keeps invariant, and the env's start
        distribution stays the one it was with one backup: DECISIONS.md#multiple-backups); and, when
        the env perturbs the plant, also certified for the plant it steps: robustly at :attr:`start_disturbance_bound`
        (an env with a disturbance sets it to its ``disturbance_bound``: the robust filter's own
        certificate) and, with :attr:`start_mismatch` (an env with a ``model_mismatch`` sets it), for
        the true plant's parameters with :meth:`robust_backup_input` (a one-point parameter box; a
        plant outside what that backup can hold, such as a quadrotor too light to rest in the room
        under it, is certified with its own :meth:`backup_input` at its own parameters instead).
        From a start no backup can save on the plant the env steps, no filter can be sure to stay
        safe, as none can from an uncertified state of an unperturbed plant (DECISIONS.md#robust-starts).
        """
        ok = self.certified(x, backend="torch", backups="primary")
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
                return ok & self.mismatched(factors).certified(x, bound, backups="primary")
        return ok & self.certified(x, bound, box, backups="primary")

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
