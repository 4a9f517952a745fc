"""Task profiles: what the harness, the CLI, the benchmarks and the figures need to know about a task.

A :class:`TaskProfile` is written once, next to the task's Gymnasium
registration (``safe_nav_envs/__init__.py`` for the shipped tasks), and
:func:`register_task` registers both. Everything that enumerates tasks
(``safe-nav compare``, the benchmarks, the figures, ``scripts/train_rl.py``)
reads :func:`profiles`; nothing outside ``safe_nav_envs`` writes a task name.

A new task is three places: its task model (a :class:`~safe_nav_envs.tasks.TaskModel`
subclass), its env (a :class:`~safe_nav_envs.envs.SafeNavEnv` subclass) and one
``register_task(TaskProfile(...))`` call.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import register, registry

from safe_nav_envs.envs.vector import SafeNavVectorEnv
from safe_nav_envs.tasks.base import TaskModel

__all__ = [
    "TaskProfile",
    "get_profile",
    "profile_for",
    "profiles",
    "register_task",
]


@dataclass(frozen=True)
class TaskProfile:
    """One registered task: what its Gymnasium registration and any user of its env need.

    Experiments on the task (the comparison's method overrides and scenarios, the robust
    filter's bounds, the scaling study) are not here: they are the task's
    :class:`agents.harness.experiments.Experiment`.

    Attributes:
        id: The Gymnasium id, e.g. ``"SafeNav/Unicycle-v0"``.
        short: A short lower-case name for the CLI, tables and file names (``[a-z0-9_]+``).
        entry_point: ``"module:EnvClass"`` of the single env (or the env class itself,
            for a task defined where no module path reaches it, e.g. in a test).
        vector_entry_point: ``"module:VectorEnvClass"`` that ``gym.make_vec(id, num_envs=N)``
            builds (called as ``VectorEnvClass(num_envs=N, **kwargs)``), e.g. a
            :class:`~safe_nav_envs.envs.vector.SafeNavVectorEnv` subclass that fixes its
            single env; ``None``: ``SafeNavVectorEnv`` of :attr:`entry_point` as a
            ``functools.partial``, which ``gym.make_vec`` builds as well but
            ``gym.spec(id).to_json()`` refuses (it serialises strings only).
        task_class: The task model class the env builds; :func:`profile_for` maps a
            task model instance back to its profile with it.
        max_episode_steps: Episode length in steps (the registration's time limit).
        goal_radius: Distance to the goal, in m, that counts as reaching it.
        penalty_weight: The planners' default ``lambda`` of the soft safety penalty
            (``GMPCConfig.penalty_weight = None`` and ``MPPIConfig`` resolve to it).
        penalty_margin: The planners' default ``penalty_margin`` ``delta``, in the
            units of the safety function.
        hocbf_form: The env's ``barrier_form`` (one of ``task_class.barrier_forms``)
            whose filter enforces the paper's explicit higher-order barriers: the
            comparison's ``-HOCBF`` rows make the env with it (``-CBF`` rows with the
            env's default filter). ``None``: the task has no paper barriers apart from
            its default, and the comparison no ``-HOCBF`` rows. The unicycle's is
            ``"paper"`` (eq. 9). The quadrotor's is ``"exact"``, the exact HOCBF of
            each wall, not eq. 10 (``"paper"``): it is the form the committed Table I
            ran its ``-CBF`` rows with and the one DECISIONS.md#quadrotor-barrier-form
            chose, safer than eq. 10 under the filter when the nominal input pushes
            at a wall, so the paper-barrier rows are the strongest explicit filter,
            not a straw man.
        title: Human-readable name for figure titles.
    """

    id: str
    short: str
    entry_point: str | Callable[..., gym.Env]
    task_class: type[TaskModel]
    max_episode_steps: int
    vector_entry_point: str | None = None
    goal_radius: float = 0.1
    penalty_weight: float = 1.0
    penalty_margin: float = 0.1
    hocbf_form: str | None = None
    title: str = ""

    def __post_init__(self) -> None:
        if not self.short or not all(c.islower() or c.isdigit() or c == "_" for c in self.short):
            raise ValueError(f"TaskProfile.short must match [a-z0-9_]+, got {self.short!r}")
        if not (callable(self.entry_point) or (isinstance(self.entry_point, str) and ":" in self.entry_point)):
            raise ValueError(f"TaskProfile.entry_point must be 'module:Class' or a class, got {self.entry_point!r}")
        if self.vector_entry_point is not None and not (
            isinstance(self.vector_entry_point, str) and ":" in self.vector_entry_point
        ):
            raise ValueError(
                f"TaskProfile.vector_entry_point must be 'module:Class' or None, got {self.vector_entry_point!r}"
            )
        if not (isinstance(self.task_class, type) and issubclass(self.task_class, TaskModel)):
            raise ValueError(f"TaskProfile.task_class must be a TaskModel subclass, got {self.task_class!r}")
        steps = self.max_episode_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"TaskProfile.max_episode_steps must be an int >= 1, got {steps!r}")
        if not (math.isfinite(self.goal_radius) and self.goal_radius > 0):
            raise ValueError(f"TaskProfile.goal_radius must be finite and > 0, got {self.goal_radius!r}")
        if not (math.isfinite(self.penalty_weight) and self.penalty_weight >= 0):
            raise ValueError(f"TaskProfile.penalty_weight must be finite and >= 0, got {self.penalty_weight!r}")
        if not math.isfinite(self.penalty_margin):
            raise ValueError(f"TaskProfile.penalty_margin must be finite, got {self.penalty_margin!r}")
        forms = self.task_class.barrier_forms
        if self.hocbf_form is not None and self.hocbf_form not in forms:
            raise ValueError(
                f"TaskProfile.hocbf_form must be None or one of {self.task_class.__name__}.barrier_forms "
                f"{forms!r}, got {self.hocbf_form!r}"
            )
        if not self.title:
            object.__setattr__(self, "title", self.short)


_PROFILES: dict[str, TaskProfile] = {}


def register_task(profile: TaskProfile) -> TaskProfile:
    """Register ``profile`` and its env with Gymnasium (``gym.make(profile.id)``, ``gym.make_vec(profile.id, N)``).

    The vector form is :class:`~safe_nav_envs.envs.vector.SafeNavVectorEnv` of the same
    entry point, for every task: nothing to write per task.

    Registering the same profile again is a no-op (a module imported twice).

    Raises:
        ValueError: another profile already holds the id or the short name.
    """
    for other in _PROFILES.values():
        if other == profile:
            return profile
        if profile.id == other.id or profile.short == other.short:
            raise ValueError(f"task {profile.id!r} ({profile.short!r}) clashes with registered {other.id!r}")
    if profile.id not in registry:
        register(
            id=profile.id,
            entry_point=profile.entry_point,
            max_episode_steps=profile.max_episode_steps,
            # gym.make_vec(id, num_envs=N): every task's vector form, built from the same env class.
            vector_entry_point=profile.vector_entry_point or functools.partial(SafeNavVectorEnv, profile.entry_point),
        )
    _PROFILES[profile.id] = profile
    return profile


def profiles() -> tuple[TaskProfile, ...]:
    """Every registered profile, in registration order."""
    return tuple(_PROFILES.values())


def get_profile(name: str) -> TaskProfile:
    """The profile of a Gymnasium id or a short name (case-insensitive for the short name).

    Raises:
        ValueError: no registered task has that id or short name (the message lists them).
    """
    if name in _PROFILES:
        return _PROFILES[name]
    for profile in _PROFILES.values():
        if profile.short == name.lower():
            return profile
    known = ", ".join(f"{p.id} ({p.short})" for p in _PROFILES.values())
    raise ValueError(f"unknown task {name!r}; registered: {known}")


def profile_for(obj: Any) -> TaskProfile | None:
    """The profile of an env (by its spec id, wrappers allowed) or of a task model (by its class).

    Returns ``None`` for anything unregistered, e.g. a user's own task model.
    """
    if isinstance(obj, TaskModel):
        for profile in _PROFILES.values():
            if type(obj) is profile.task_class:
                return profile
        return None
    unwrapped = getattr(obj, "unwrapped", obj)
    spec = getattr(unwrapped, "spec", None)
    if spec is not None and spec.id in _PROFILES:
        return _PROFILES[spec.id]
    task = getattr(unwrapped, "task", None)
    return profile_for(task) if isinstance(task, TaskModel) else None
