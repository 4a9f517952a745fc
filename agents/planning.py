"""The one rollout and penalised cost (paper Problem 4) shared by GMPC and MPPI.

Both planners optimise a plan ``U = (u_0, ..., u_{H-1})`` of shape
``(..., H, nu)`` from the current state ``x_0`` of shape ``(..., nx)`` with the
task model's own Euler ``step``, ``running_cost``, ``terminal_cost`` and
``safety``; nothing here knows a particular task.

Indexing of Problem 4 (the paper's sum over ``k = j .. j+h`` leaves the ends
open; this is the choice made here)::

    x_{k+1} = step(x_k, u_k)                                   k = 0 .. H-1
    C(x_0, U) = sum_{k=0}^{H-1} r(x_k, u_k)
              + lambda * sum_{k=1}^{H} max(0, delta - l(x_k))
              + phi(x_H)

With ``penalty_on="backup"`` (the filter-aware penalty) ``l`` is replaced by the
task's backup certificate ``TaskModel.backup_margin`` (the lowest tightened
safety value along the backup trajectory from ``x_k``, >= 0 exactly where the
default backup-set filter certifies ``x_k``): the planner then keeps its plan
where the filter will let it go, instead of planning a path the filter bends
away (DECISIONS.md#filter-aware-penalty).

The running cost is charged on the states the inputs act from (``x_0`` is
fixed, so ``r(x_0, u_0)`` only matters if ``r`` depends on ``u``), the safety
penalty on every *predicted* state including the last one (the penalty of the
fixed ``x_0`` is a constant and is left out), the terminal cost on ``x_H``.
Costs are not multiplied by ``dt`` (as in the paper); ``lambda`` is relative to
that sum.
"""

from __future__ import annotations

import functools
import getpass
import math
import os
import re
import tempfile
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar, cast

import torch
from torch import Tensor

from agents.smoothing import SmoothedCosts, check_cost_smoothing
from safe_nav_envs.profiles import TaskProfile, profile_for
from safe_nav_envs.tasks.base import TaskModel
from wrappers.cbf.compiler import CacheError, user_cache_dir

__all__ = [
    "PenalisedCost",
    "PenaltyOn",
    "action_box",
    "backup_plan",
    "check_count",
    "check_penalty_on",
    "compile_solver",
    "default_penalty",
    "num_threads",
    "penalised_cost",
    "rollout",
    "shift_plan",
    "to_state_batch",
]

_F = TypeVar("_F", bound=Callable[..., Any])

#: ``(lambda, delta)`` of a task without a profile: the :class:`TaskProfile` defaults.
_UNREGISTERED_PENALTY = (TaskProfile.penalty_weight, TaskProfile.penalty_margin)

#: What the soft penalty of Problem 4 is on: ``l(x)`` (the paper) or the backup certificate.
PenaltyOn = Literal["safety", "backup"]
_PENALTY_ON = ("safety", "backup")

#: Compiled variants allowed per code object while a planner compiles (dynamo's default: 8).
_RECOMPILE_LIMIT = 1024


def default_penalty(task: TaskModel) -> tuple[float, float]:
    """The default ``(lambda, delta)`` of the soft safety penalty for ``task``.

    Read from the task's profile (``TaskProfile.penalty_weight`` and
    ``penalty_margin``, tuned per task: DECISIONS.md#penalty-defaults); an
    unregistered task gets the profile defaults ``(1.0, 0.1)``. These are the
    planners' own defaults, tuned without a filter; a comparison method may
    override them per task (``Experiment.method_overrides``, :mod:`agents.harness.experiments`).
    """
    profile = profile_for(task)
    if profile is None:
        return _UNREGISTERED_PENALTY
    return profile.penalty_weight, profile.penalty_margin


@dataclass(frozen=True)
class PenalisedCost:
    """Problem 4's objective for one task: rollout, running, penalty and terminal cost.

    Attributes:
        task: The task model (dynamics, costs, safety).
        weight: ``lambda >= 0``, the penalty weight.
        penalty_margin: ``delta``, the value of the penalised function below which the penalty starts.
        penalty_on: The penalised function: ``"safety"``, ``l(x)`` (Problem 4), or ``"backup"``,
            the task's backup certificate ``backup_margin(x)`` (the filter-aware penalty).
        cost_smoothing: ``eps >= 0``: the running and terminal cost with every square root and
            absolute value smoothed by ``eps`` (:class:`agents.smoothing.SmoothedCosts`); ``0``
            (default): the task's own costs.
        costs: What the running and terminal cost are read from: the task itself, or its
            :class:`~agents.smoothing.SmoothedCosts` (set from ``cost_smoothing``).

    Raises:
        ValueError: a negative or non-finite ``weight``, a non-finite ``penalty_margin``, an
            unknown ``penalty_on``, ``"backup"`` for a task without a backup controller, a
            negative or non-finite ``cost_smoothing``, or costs that cannot be smoothed.
    """

    task: TaskModel
    weight: float
    penalty_margin: float
    penalty_on: PenaltyOn = "safety"
    cost_smoothing: float = 0.0
    costs: TaskModel | SmoothedCosts = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"penalty weight lambda must be finite and >= 0, got {self.weight!r}")
        if not math.isfinite(self.penalty_margin):
            raise ValueError(f"penalty_margin delta must be finite, got {self.penalty_margin!r}")
        check_penalty_on(self.task, self.penalty_on)
        eps = check_cost_smoothing(self.cost_smoothing)
        object.__setattr__(self, "costs", SmoothedCosts(self.task, eps) if eps > 0 else self.task)
        if self.penalty_on == "backup":
            # Build the eager certifier now, outside any torch.compile trace of the cost (a certifier built
            # inside one would be traced through its numpy set-up checks).
            self.task.certifier(backend="torch")

    @classmethod
    def for_task(
        cls,
        task: TaskModel,
        weight: float | None = None,
        penalty_margin: float | None = None,
        penalty_on: PenaltyOn = "safety",
        cost_smoothing: float = 0.0,
    ) -> PenalisedCost:
        """Build the cost with ``default_penalty(task)`` filling any ``None``."""
        w0, m0 = default_penalty(task)
        delta = m0 if penalty_margin is None else float(penalty_margin)
        return cls(task, w0 if weight is None else float(weight), delta, penalty_on, cost_smoothing)

    def __call__(self, x0: Tensor, U: Tensor) -> tuple[Tensor, Tensor]:
        """Cost and predicted trajectory of plans ``U``.

        Args:
            x0: Start states ``(..., nx)``, broadcastable against ``U``'s batch.
            U: Plans ``(..., H, nu)``, inside the input box.

        Returns:
            ``(cost (...), X (..., H+1, nx))``.
        """
        X = rollout(self.task, x0, U)
        return penalised_cost(self.task, X, U, self.weight, self.penalty_margin, self.penalty_on, self.costs), X


def check_penalty_on(task: TaskModel | None, penalty_on: object) -> None:
    """Raise ``ValueError`` unless ``penalty_on`` is a known choice that ``task`` (if given) supports."""
    if penalty_on not in _PENALTY_ON:
        raise ValueError(f"penalty_on must be one of {_PENALTY_ON}, got {penalty_on!r}")
    if penalty_on == "backup" and task is not None and not getattr(task, "has_backup", False):
        raise ValueError(f"penalty_on='backup' needs a task with a backup controller; {type(task).__name__} has none")


def rollout(task: TaskModel, x0: Tensor, U: Tensor) -> Tensor:
    """Roll the task's Euler ``step`` forward.

    Args:
        task: The task model.
        x0: Start states ``(..., nx)``; broadcast against ``U.shape[:-2]``.
        U: Inputs ``(..., H, nu)``.

    Returns:
        States ``(..., H+1, nx)`` with ``X[..., 0, :] = x0``.
    """
    x = x0.expand(U.shape[:-2] + x0.shape[-1:])
    states = [x]
    for k in range(U.shape[-2]):
        x = task.step(x, U[..., k, :])
        states.append(x)
    return torch.stack(states, dim=-2)


def penalised_cost(
    task: TaskModel,
    X: Tensor,
    U: Tensor,
    weight: float,
    penalty_margin: float,
    penalty_on: PenaltyOn = "safety",
    costs: TaskModel | SmoothedCosts | None = None,
) -> Tensor:
    """Problem 4's cost of a rolled-out plan (indexing in the module docstring).

    Args:
        task: The task model.
        X: States ``(..., H+1, nx)`` from :func:`rollout`.
        U: Inputs ``(..., H, nu)``.
        weight: ``lambda``.
        penalty_margin: ``delta``.
        penalty_on: ``"safety"`` (``l``) or ``"backup"`` (``task.backup_margin``).
        costs: Where the running and terminal cost come from (``None``: ``task``; a
            :class:`~agents.smoothing.SmoothedCosts`: the smoothed ones).

    Returns:
        Cost ``(...)``.
    """
    costs = task if costs is None else costs
    running = costs.running_cost(X[..., :-1, :], U).sum(-1)
    predicted = X[..., 1:, :]
    value = task.backup_margin(predicted) if penalty_on == "backup" else task.safety(predicted)
    penalty = torch.relu(penalty_margin - value).sum(-1)
    return running + weight * penalty + costs.terminal_cost(X[..., -1, :])


def _inductor_default_dir() -> str:
    """Inductor's default cache, ``<tmp>/torchinductor_<user>``, named as ``torch._inductor`` names it.

    Not imported from there: importing ``torch._inductor`` imports dynamo, which writes this name
    into ``$TORCHINDUCTOR_CACHE_DIR`` and creates the directory.
    """
    try:
        user = getpass.getuser()
    except (KeyError, ModuleNotFoundError, OSError):
        user = f"uid_{os.getuid()}"
    return os.path.abspath(os.path.join(tempfile.gettempdir(), "torchinductor_" + re.sub(r'[\\/:*?"<>|]', "_", user)))


@functools.cache
def _private_inductor_cache() -> None:
    """Point inductor's cache at a private per-user directory unless the user chose one.

    Inductor's default, ``<tmp>/torchinductor_<user>``, is a predictable name in a world-writable
    directory that another user can create first, and inductor loads the code it finds there.
    Unless ``$TORCHINDUCTOR_CACHE_DIR`` names another directory (that default counts as unset:
    importing ``torch._dynamo`` writes it there), it becomes ``<user cache>/safe_nav/torchinductor``
    (``$XDG_CACHE_HOME`` or ``~/.cache``; created 0700, ownership checked:
    :func:`wrappers.cbf.compiler.user_cache_dir`), or, if that cannot be used, a fresh private
    ``tempfile.mkdtemp()`` for this process with a ``RuntimeWarning``. Set in the environment, so
    inductor's compile workers and Ray workers started later use it too. Once per process, before
    the first ``torch.compile`` (DECISIONS.md#kernel-cache).
    """
    chosen = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if chosen and os.path.abspath(chosen) != _inductor_default_dir():
        return
    try:
        path = str(user_cache_dir("torchinductor"))
    except CacheError as exc:
        path = tempfile.mkdtemp(prefix="torchinductor_")
        warnings.warn(f"torch inductor cache: {exc}; using {path} for this process", RuntimeWarning, stacklevel=3)
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = path


def compile_solver(fn: _F) -> _F:
    """``torch.compile`` as both planners use it: static shapes, one graph, inductor's C++ wrapper.

    The compiled graph of one GMPC iteration is a single fused CPU kernel plus
    about 200 small buffer allocations, so it is bound by the wrapper code that
    allocates them, not by arithmetic. Inductor's ``cpp_wrapper`` does that in
    C++ instead of Python, which makes both planners' steps cheaper for a few
    seconds more compile from a cold cache (DECISIONS.md#compile-cpp-wrapper).

    Every planner instance (and batch size) is one more compiled variant of the
    same code object, and dynamo refuses more than its ``recompile_limit`` (8 by
    default; a hard error with ``fullgraph=True``): a sweep builds more than
    that. So the calls that compile (the first one per set of input shapes) run
    with the limit raised to :data:`_RECOMPILE_LIMIT`; the others go straight to
    the compiled code (DECISIONS.md#compile-recompile-limit).

    Inductor's cache is a private per-user directory unless the user chose one
    (:func:`_private_inductor_cache`).
    """
    _private_inductor_cache()
    compiled = torch.compile(fn, dynamic=False, fullgraph=True, options={"cpp_wrapper": True})
    seen: set[tuple[tuple[int, ...], ...]] = set()

    @functools.wraps(fn)
    def call(*args: Any) -> Any:
        key = tuple(tuple(a.shape) for a in args if isinstance(a, Tensor))
        if key in seen:
            return compiled(*args)
        with torch._dynamo.config.patch(recompile_limit=_RECOMPILE_LIMIT):
            out = compiled(*args)
        seen.add(key)
        return out

    return cast(_F, call)


def shift_plan(U: Tensor) -> Tensor:
    """Drop the applied first input and repeat the last: ``(..., H, nu) -> (..., H, nu)``."""
    return torch.cat((U[..., 1:, :], U[..., -1:, :]), dim=-2)


def backup_plan(task: TaskModel, x0: Tensor, horizon: int, low: Tensor, high: Tensor) -> Tensor:
    """The task's backup controller rolled out from ``x0`` for ``horizon`` Euler steps, as a plan.

    ``u_k = clip(backup_input(x_k), low, high)``, ``x_{k+1} = step(x_k, u_k)``.

    Args:
        task: A task with a backup controller (``task.has_backup``).
        x0: Start states ``(..., nx)``.
        horizon: ``H``, the plan's length.
        low: The input box's lower bounds ``(nu,)`` (e.g. :func:`action_box`).
        high: Its upper bounds ``(nu,)``.

    Returns:
        The inputs ``(..., H, nu)`` (non-finite wherever the backup or the model is).

    Raises:
        NotImplementedError: the task has no backup controller.
    """
    x, inputs = x0, []
    for _ in range(horizon):
        u = torch.minimum(torch.maximum(task.backup_input(x), low), high)
        inputs.append(u)
        x = task.step(x, u)
    return torch.stack(inputs, dim=-2)


def action_box(task: TaskModel, dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor]:
    """The input box ``(low (nu,), high (nu,))`` narrowed to what float32 can represent.

    The env's action space is a float32 ``Box``; an action inside these bounds
    is inside both that box and the task's float64 box.
    """
    low = task.u_low.to(torch.float64)
    high = task.u_high.to(torch.float64)
    low32 = low.to(torch.float32).to(torch.float64)
    high32 = high.to(torch.float32).to(torch.float64)
    return torch.maximum(low, low32).to(dtype), torch.minimum(high, high32).to(dtype)


def to_state_batch(task: TaskModel, x: Tensor | object, dtype: torch.dtype) -> tuple[Tensor, bool]:
    """Validate states and make them a batch.

    Args:
        task: The task model (for ``nx``).
        x: One state ``(nx,)`` or a batch ``(B, nx)``; array-like.
        dtype: The planner's dtype.

    Returns:
        ``(x (B, nx), was_single)``.

    Raises:
        ValueError: on a wrong shape or a non-finite entry.
    """
    xt = torch.as_tensor(x).to(dtype)
    single = xt.dim() == 1
    if single:
        xt = xt.unsqueeze(0)
    if xt.dim() != 2 or xt.shape[-1] != task.nx:
        raise ValueError(f"state must have shape ({task.nx},) or (B, {task.nx}), got {tuple(xt.shape)}")
    if not bool(torch.isfinite(xt).all()):
        raise ValueError(f"state must be finite, got {xt.tolist()}")
    return xt, single


def check_count(name: str, value: object, minimum: int) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is an ``int >= minimum`` (bools refused).

    Config counts (horizon, samples, iterations) are used in ``range`` and as
    tensor sizes, where a float such as ``8.0`` would fail far from its cause.
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


@contextmanager
def num_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, restoring the previous count (``None``: unchanged)."""
    if n is None:
        yield
        return
    previous = torch.get_num_threads()
    if previous == n:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
