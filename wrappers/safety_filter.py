"""A Gymnasium action wrapper that passes every action through a CBF-QP safety filter.

It works on any env with a ``Box`` action space whose model is known as torch functions: by
default it takes it from a public task model at ``env.unwrapped.task`` (duck-typed: ``f``, ``g``,
``u_low``, ``u_high``, ``nx`` and either ``backup_specs()`` returning name ->
:class:`~wrappers.cbf.backup_spec.BackupSpec` or ``backup_spec()`` returning one (the backup-set
CBF, used when it is not ``None``; ``(parameter_box=...)`` when the config asks for a parameter
box) or ``barriers()``; the SafeNav envs provide one), otherwise from the explicit arguments:
``f``, ``g`` and ``barriers`` (explicit barriers), or a ``backup_set``: one spec or several (a
sequence or a mapping name -> spec: certified by any, :mod:`wrappers.cbf.backup_choice`), each
carrying its own model (the plant's one-step map, :class:`~wrappers.cbf.model.StepModel`) or
taking the Euler step of the given ``f``, ``g``; and ``state_fn``. It imports neither
``safe_nav_envs`` nor ``agents``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from wrappers.cbf.backup import BackupConditions
from wrappers.cbf.backup_choice import DEFAULT_HYSTERESIS, MultiBackupConditions
from wrappers.cbf.backup_spec import BackupSpec
from wrappers.cbf.barrier import Barrier, Dynamics
from wrappers.cbf.filter import FilterResult, SafetyFilter, SafetyFilterConfig

__all__ = ["BackupSets", "CBFSafetyFilter", "StateFn", "build_filter", "real_action"]

#: A wrapper's ``backup_set``: one :class:`~wrappers.cbf.backup_spec.BackupSpec`, or several (a sequence,
#: named ``backup0``, ``backup1``, ..., or a mapping name -> spec), the first the primary.
BackupSets = BackupSpec | Sequence[BackupSpec] | Mapping[str, BackupSpec]

#: ``(observation, info) -> state (nx,)``: how the wrapper reads the current state.
StateFn = Callable[[Any, dict[str, Any]], np.ndarray]


def _info_state(obs: Any, info: dict[str, Any]) -> np.ndarray:
    del obs
    if "state" not in info:
        raise ValueError(
            "CBFSafetyFilter reads the state from info['state'], which this env does not provide; "
            "pass state_fn=lambda obs, info: ... to say where the state is"
        )
    return np.asarray(info["state"], dtype=np.float64)


def real_action(value: Any, name: str) -> np.ndarray:
    """``value`` as a float64 array (a copy), refused by name unless it is real numbers: not ``None``, a bool,
    complex, a string or an object.

    Raises:
        ValueError: naming ``name`` and what it was.
    """
    if value is None:
        raise ValueError(f"{name} is None; pass an array of real numbers")
    detach = getattr(value, "detach", None)
    if detach is not None:  # a torch tensor, duck-typed
        value = detach().cpu().numpy()
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{name} must hold real numbers, got dtype {arr.dtype} ({value!r})")
    return np.array(arr, dtype=np.float64, copy=True)


def _to_numpy(v: Any) -> np.ndarray:
    detach = getattr(v, "detach", None)
    if detach is not None:  # a torch tensor, duck-typed
        v = detach().cpu().numpy()
    return np.asarray(v, dtype=np.float64)


def build_filter(
    space: gym.Space[Any],
    find_task: Callable[[], Any],
    who: str,
    where: str,
    *,
    f: Dynamics | None,
    g: Dynamics | None,
    barriers: Sequence[Barrier] | None,
    backup_set: BackupSets | None,
    u_low: Sequence[float] | np.ndarray | None,
    u_high: Sequence[float] | np.ndarray | None,
    config: SafetyFilterConfig | None,
    state_dim: int | None,
    disturbance_matrix: np.ndarray | None = None,
) -> SafetyFilter:
    """The :class:`SafetyFilter` of a filter wrapper, from its arguments or its env's task model.

    The one place the wrappers (:class:`CBFSafetyFilter`, and
    :class:`~wrappers.vector_safety_filter.VectorCBFSafetyFilter` with its single action space)
    resolve the system: an explicit ``backup_set`` spec (with its own model, or with ``f`` and
    ``g``), or explicit ``f``, ``g`` and ``barriers``; else the task model ``find_task()`` returns
    (duck-typed: ``f``, ``g``, ``barriers()``, optionally ``backup_spec()``, ``u_low``, ``u_high``,
    ``nx``, ``disturbance_matrix()``); bounds default to the task model's, else the action space's.
    A config's ``parameter_box`` is handed to the task model (``backup_spec(parameter_box=...)``);
    an explicit spec carries its own :class:`~wrappers.cbf.backup_spec.ParameterBox`. The
    disturbance matrix of a robust config (``config.disturbance_bound``, ``iss_epsilon``) is
    ``disturbance_matrix`` if given, else the task model's ``disturbance_matrix()`` when it has one
    with at least one column, else the identity (:class:`~wrappers.cbf.filter.SafetyFilter`).

    Args:
        space: The (single env's) action space: a 1-D ``Box``.
        find_task: Returns the task model or ``None``; called only when no system is given.
        who: The wrapper's name, for the error messages.
        where: Where the task model is looked for, for the error messages.
        f: See :class:`CBFSafetyFilter`.
        g: See :class:`CBFSafetyFilter`.
        barriers: See :class:`CBFSafetyFilter`.
        backup_set: See :class:`CBFSafetyFilter`.
        u_low: See :class:`CBFSafetyFilter`.
        u_high: See :class:`CBFSafetyFilter`.
        config: See :class:`CBFSafetyFilter`.
        state_dim: See :class:`CBFSafetyFilter`.
        disturbance_matrix: See :class:`CBFSafetyFilter`.

    Raises:
        ValueError: as :class:`CBFSafetyFilter`.
    """
    if not isinstance(space, spaces.Box):
        raise ValueError(f"{who} needs a Box action space, got {type(space).__name__}")
    if len(space.shape) != 1:
        raise ValueError(f"{who} needs a 1-D Box action space, got shape {space.shape}")
    if barriers is not None and backup_set is not None:
        raise ValueError("pass barriers or backup_set, not both")
    specs = None if backup_set is None else named_backup_specs(backup_set, "backup_set")
    box = None if config is None else getattr(config, "parameter_box", None)
    own_model = specs is not None and all(s.model is not None for s in specs.values())
    spec = barriers if specs is None else specs
    given = [v is not None for v in (f, g, spec)]
    if own_model:
        if (f is None) != (g is None):
            raise ValueError("pass both f and g or neither (a backup_set with a model carries its own)")
    elif any(given) and not all(given):
        raise ValueError(
            "pass all of f, g and barriers (or backup_set, or a backup_set with its own model) to filter an "
            f"explicit system, or none to use {where}.task"
        )
    if box is not None and spec is not None:
        raise ValueError(
            "config.parameter_box is for a task model's filter; an explicit backup_set carries its own "
            "ParameterBox (BackupSpec(parameters=..., at_parameters=...))"
        )
    task = None
    if spec is None and f is None:
        task = find_task()
        if task is None or not all(hasattr(task, a) for a in ("f", "g", "barriers")):
            raise ValueError(
                f"{where} has no task model (an object with f, g, barriers()); "
                "pass f, g, barriers or backup_set (and state_fn) explicitly"
            )
        f, g = task.f, task.g
        specs = _task_backup(task, box, where)
        barriers = task.barriers() if specs is None else None
        if state_dim is None and hasattr(task, "nx"):
            state_dim = int(task.nx)
    if u_low is None:
        u_low = _to_numpy(task.u_low) if task is not None and hasattr(task, "u_low") else space.low
    if u_high is None:
        u_high = _to_numpy(task.u_high) if task is not None and hasattr(task, "u_high") else space.high
    u_low = np.asarray(u_low, dtype=np.float64)
    u_high = np.asarray(u_high, dtype=np.float64)
    if u_low.shape != space.shape or u_high.shape != space.shape:
        raise ValueError(
            f"u_low/u_high must match the action space shape {space.shape}, got {u_low.shape} and {u_high.shape}"
        )
    # The task's disturbance channel (TaskModel.disturbance_matrix), when it has one: the robust config's D.
    matrix = _task_disturbance(task) if disturbance_matrix is None else disturbance_matrix
    conditions: BackupConditions | MultiBackupConditions | None = None
    if specs is not None:
        if state_dim is None:
            raise ValueError("a backup_set needs state_dim (the state dimension nx)")
        specs = _retuned(specs, config)
        members = [BackupConditions(f, g, s, state_dim, int(space.shape[0]), u_low, u_high) for s in specs.values()]
        if len(members) == 1:
            conditions = members[0]
        else:
            hysteresis = None if config is None else config.backup_hysteresis
            if hysteresis is None:
                hysteresis = float(getattr(task, "BACKUP_HYSTERESIS", DEFAULT_HYSTERESIS))
            conditions = MultiBackupConditions(members, list(specs), hysteresis)
        f, g = conditions.model.f, conditions.model.g
    return SafetyFilter(
        f, g, barriers or [], u_low, u_high, config, state_dim=state_dim, conditions=conditions,
        disturbance_matrix=matrix, input_dtype=space.dtype,
    )  # fmt: skip


def _retuned(specs: dict[str, BackupSpec], config: SafetyFilterConfig | None) -> dict[str, BackupSpec]:
    """``specs`` with ``config.backup_alpha`` / ``backup_tightening`` in place of each spec's own, where set."""
    if config is None or (config.backup_alpha is None and config.backup_tightening is None):
        return specs
    alpha, tightening = config.backup_alpha, config.backup_tightening
    return {
        key: dataclasses.replace(
            spec,
            alpha=spec.alpha if alpha is None else alpha,
            tightening=spec.tightening if tightening is None else tightening,
        )
        for key, spec in specs.items()
    }


def named_backup_specs(value: Any, name: str) -> dict[str, BackupSpec]:
    """``value`` (:data:`BackupSets`) as name -> :class:`~wrappers.cbf.backup_spec.BackupSpec`, the primary first.

    Raises:
        ValueError: naming ``name``: not a spec, a sequence or a mapping of specs, or none at all.
    """
    if isinstance(value, BackupSpec):
        return {"backup": value}
    if isinstance(value, Mapping):
        out = {str(k): v for k, v in value.items()}
    elif isinstance(value, Sequence) and not isinstance(value, str | bytes):
        out = {f"backup{i}": v for i, v in enumerate(value)}
    else:
        raise ValueError(f"{name} must be a BackupSpec or a sequence / mapping of them, got {type(value).__name__}")
    if not out:
        raise ValueError(f"{name} holds no BackupSpec")
    for key, spec in out.items():
        if not isinstance(spec, BackupSpec):
            raise ValueError(f"{name}[{key!r}] must be a BackupSpec, got {type(spec).__name__}")
    return out


def _task_backup(task: Any, box: Any, where: str) -> dict[str, BackupSpec] | None:
    """The task model's backup specs (``None``: its explicit barriers), for ``config.parameter_box`` if given.

    ``backup_specs()`` (name -> spec) where the task has it, else ``backup_spec()`` (one).
    """
    many = getattr(task, "backup_specs", None)
    fn = many if callable(many) else getattr(task, "backup_spec", None)
    label = "backup_specs" if callable(many) else "backup_spec"
    if not callable(fn):
        if box is not None:
            raise ValueError(f"config.parameter_box needs {where}.task.backup_spec(parameter_box=...)")
        return None
    spec = fn() if box is None else fn(parameter_box=box)
    if spec is None:
        if box is not None:
            raise ValueError(f"config.parameter_box needs a backup-set filter; {where}.task has explicit barriers")
        return None
    if not isinstance(spec, BackupSpec | Mapping):
        raise ValueError(
            f"{where}.task.{label}() must return a BackupSpec, a mapping of them or None, got {type(spec).__name__}"
        )
    return named_backup_specs(spec, f"{where}.task.{label}()")


def _task_disturbance(task: Any) -> np.ndarray | None:
    """``task.disturbance_matrix()`` ``(nx, nd)`` if the task model has one with ``nd >= 1``, else ``None``."""
    fn = getattr(task, "disturbance_matrix", None) if task is not None else None
    if not callable(fn):
        return None
    matrix = _to_numpy(fn())
    return matrix if matrix.ndim == 2 and matrix.shape[1] >= 1 else None


class CBFSafetyFilter(gym.ActionWrapper):
    """Filter every action with a :class:`~wrappers.cbf.filter.SafetyFilter` before the env sees it.

    The state at which the filter is evaluated is read from the observation and
    ``info`` of the last ``reset``/``step`` through ``state_fn`` (default:
    ``info["state"]``), never from private env attributes.

    Every ``step`` info gains:

    - ``action_nominal`` ``(nu,)``: the action as given (a copy; the caller's
      array is never modified);
    - ``action_filtered`` ``(nu,)``: the action actually sent to the env;
    - ``cbf_active`` (bool): the filter changed the (box-clipped) action;
    - ``cbf_infeasible`` (bool): no action in the box satisfies every barrier
      condition; the fallback's action was sent;
    - ``cbf_fallback`` (str): where the sent action came from if not from the QP:
      ``"backup"`` (the backup controller: infeasible, or the QP's action failed the
      backup verification), ``"least_violation"``, ``"safe_action"`` (the config's declared
      ``safe_action``, at a state without an answer); else ``"none"``;
    - ``cbf_status`` (str): the solver path (:attr:`~wrappers.cbf.filter.FilterResult.status`);
    - ``cbf_slack`` (float): the largest barrier-condition violation of the
      sent action (0 if none);
    - ``cbf_solve_time`` (float): the filter's wall time in seconds;
    - ``cbf_backup`` (str or ``None``): with several backups, the one whose conditions were
      imposed and whose action is the fallback (:attr:`~wrappers.cbf.filter.FilterResult.backup`).

    The last :class:`~wrappers.cbf.filter.FilterResult` is ``last_result``.

    At a state the filter has no answer for (``f``, ``g`` or a barrier not finite there, every
    solver failed, or a backup action that is not finite) the nominal action is never sent: the
    backup action, else what ``SafetyFilterConfig.nonfinite`` says (by default, without a
    declared ``safe_action``, ``step`` raises :class:`~wrappers.cbf.filter.NonFiniteConditionError`
    naming the state); the first such state of each episode (from one ``reset`` to the next) is a
    ``RuntimeWarning``.

    Args:
        env: The env to protect; its action space must be a 1-D ``Box``.
        f: Drift ``(..., nx) -> (..., nx)`` (torch). With ``g`` and ``barriers`` or
            ``backup_set``, replaces the task model of ``env.unwrapped.task``.
        g: Input matrix ``(..., nx) -> (..., nx, nu)`` (torch).
        barriers: The (higher-order) barriers to enforce.
        backup_set: A backup-set CBF to enforce instead of ``barriers``: a
            :class:`~wrappers.cbf.backup_spec.BackupSpec` with its own ``model`` (the plant's
            one-step map: the guarantee is then the plant's; ``f``, ``g`` not needed), or without
            one, rolled out on the Euler step of ``f``, ``g``
            (:class:`~wrappers.cbf.backup.BackupConditions`; the backup action is the fallback,
            see ``SafetyFilterConfig.infeasible_fallback``); or several (:data:`BackupSets`: a
            sequence or a mapping name -> spec), certified by any, the chosen one's conditions
            imposed (:mod:`wrappers.cbf.backup_choice`).
        u_low: Input lower bound ``(nu,)``; default the task model's, else the
            action space's.
        u_high: Input upper bound ``(nu,)``; default as ``u_low``.
        state_fn: ``(obs, info) -> state``; default ``info["state"]``.
        config: Filter settings (mode, weights, tolerances).
        state_dim: ``nx`` if known (compiles the conditions now rather than at
            the first step); default the task model's ``nx``.
        disturbance_matrix: ``D (nx, nd)`` of the disturbance ``config.disturbance_bound`` bounds;
            default the task model's ``disturbance_matrix()`` (the SafeNav tasks: the unicycle's
            position rates, the quadrotor's translational accelerations), else the identity.

    Raises:
        ValueError: a non-``Box`` or non-1-D action space; some but not all of
            ``f``, ``g`` and one of ``barriers``, ``backup_set`` (a ``backup_set`` with a model
            needs neither); both of those; no system given and no task model found; bounds that
            do not match the action space; a ``config.parameter_box`` with an explicit system or a
            task model without ``backup_spec``.
    """

    def __init__(
        self,
        env: gym.Env,
        f: Dynamics | None = None,
        g: Dynamics | None = None,
        barriers: Sequence[Barrier] | None = None,
        u_low: Sequence[float] | np.ndarray | None = None,
        u_high: Sequence[float] | np.ndarray | None = None,
        state_fn: StateFn | None = None,
        config: SafetyFilterConfig | None = None,
        state_dim: int | None = None,
        backup_set: BackupSets | None = None,
        disturbance_matrix: np.ndarray | None = None,
    ) -> None:
        super().__init__(env)
        space = env.action_space
        self.filter = build_filter(
            space,
            lambda: getattr(env.unwrapped, "task", None),
            "CBFSafetyFilter",
            "env.unwrapped",
            f=f,
            g=g,
            barriers=barriers,
            backup_set=backup_set,
            u_low=u_low,
            u_high=u_high,
            config=config,
            state_dim=state_dim,
            disturbance_matrix=disturbance_matrix,
        )
        assert isinstance(space, spaces.Box)
        self._shape: tuple[int, ...] = tuple(space.shape)
        self._state_fn: StateFn = _info_state if state_fn is None else state_fn
        self._state: np.ndarray | None = None
        self._plan: np.ndarray | None = None
        self.last_result: FilterResult | None = None

    def offer_plan(self, plan: Any) -> None:
        """Offer the planner's inputs ``plan (H, nu)`` for the next ``step`` (its first input is the action).

        The next step's filter call checks it gatekeeper-style (:meth:`SafetyFilter.filter`: the
        plan then the backup from its end, safe and ending certified, lets the action through
        unchanged); it is used once. The evaluation loop offers every planner's plan
        (``agent.last_plan``) to a wrapped env that has this method.

        Raises:
            ValueError: ``plan`` not real numbers of shape ``(H, nu)``.
        """
        p = real_action(plan, "plan")
        if p.ndim != 2 or p.shape[1] != int(np.prod(self._shape)) or p.shape[0] < 1:
            raise ValueError(f"plan must have shape (H, {int(np.prod(self._shape))}), got {p.shape}")
        self._plan = p

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._state = self._read_state(obs, info)
        self.last_result, self._plan = None, None
        self.filter.reset_episode()  # a new episode: its first state without an answer warns again
        return obs, info

    def _read_state(self, obs: Any, info: dict[str, Any]) -> np.ndarray:
        who = "info['state']" if self._state_fn is _info_state else "state_fn"
        state = np.array(self._state_fn(obs, info), dtype=np.float64)  # a copy: the env may reuse its buffer
        nx = self.filter.nx
        if nx is not None and state.shape != (nx,):
            raise ValueError(f"{who} gave a state of shape {state.shape}; the filter's state has shape ({nx},)")
        return state

    def action(self, action: Any) -> np.ndarray:
        """The filtered action for the current state (``gym.ActionWrapper`` API); records ``last_result``."""
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step(): the filter needs the current state")
        shape = self._shape
        u_nom = real_action(action, "action")
        if u_nom.shape != shape:
            if u_nom.size == int(np.prod(shape)) and u_nom.ndim <= 1:
                u_nom = u_nom.reshape(shape)
            else:
                raise ValueError(f"action must have shape {shape}, got {u_nom.shape}")
        plan, self._plan = self._plan, None
        u, result = self.filter.filter(self._state, u_nom, plan)
        self.last_result = result
        return u.astype(self.action_space.dtype)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        filtered = self.action(action)
        obs, reward, terminated, truncated, info = self.env.step(filtered)
        result = self.last_result
        assert result is not None
        info = dict(info)
        info["action_nominal"] = result.nominal.copy()
        info["action_filtered"] = filtered.copy()
        info["cbf_active"] = result.active
        info["cbf_infeasible"] = result.infeasible
        info["cbf_fallback"] = result.fallback
        info["cbf_status"] = result.status
        info["cbf_slack"] = result.slack
        info["cbf_solve_time"] = result.solve_time
        info["cbf_backup"] = result.backup
        self._state = self._read_state(obs, info)
        return obs, reward, terminated, truncated, info
