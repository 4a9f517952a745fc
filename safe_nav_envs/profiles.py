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
import itertools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import register, registry

from safe_nav_envs.envs.vector import SafeNavVectorEnv
from safe_nav_envs.tasks.base import TaskModel

__all__ = [
    "NOMINAL_SCENARIO",
    "ScalingStudy",
    "Scenario",
    "TaskProfile",
    "comparison_profiles",
    "get_profile",
    "profile_for",
    "profiles",
    "register_task",
]

#: The scenario every task has: the env as registered, no perturbation (the paper's setting).
NOMINAL_SCENARIO = "nominal"


@dataclass(frozen=True)
class Scenario:
    """A documented set of env options under which ``safe-nav compare --scenario NAME`` runs.

    Attributes:
        env_kwargs: ``gym.make`` arguments of the scenario: the env's perturbation options
            (``disturbance``, ``disturbance_bound``, ``model_mismatch``, ``action_noise``,
            ``observation_noise``; the env docstrings' Arguments section).
        description: One line for the scenario's table header and the README.
    """

    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "env_kwargs", MappingProxyType(dict(self.env_kwargs)))


def _is_count(value: object, low: int) -> bool:
    """Whether ``value`` is an ``int`` (not a ``bool``) ``>= low``."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


@dataclass(frozen=True)
class ScalingStudy:
    """How ``safe-nav scaling`` (:mod:`agents.harness.scaling`) runs a task: its dimension swept over values.

    For each value of :attr:`env_kwarg` the study runs GMPC, MPPI with :attr:`samples`
    samples and their ``-CBF`` twins on the same starts, then MPPI with ``samples *
    ladder_factor^k`` samples (the *ladder*) until its mean cost over safe episodes
    matches GMPC's (:attr:`match_tolerance`), the next ``K`` would exceed the value's
    :attr:`max_samples`, or the value's :attr:`ladder_budget` runs out.

    Attributes:
        env_kwarg: The ``gym.make`` argument that sets the task's dimension (the
            multi-robot task's ``"n_robots"``).
        values: Its values, strictly increasing ints ``>= 1``.
        episodes: Episodes per value, one entry per value, each ``>= 1`` (fewer at large
            values, where an episode costs more).
        samples: MPPI's sample count ``K`` of the base rows (``MPPI``, ``MPPI-CBF``) and the
            ladder's first rung, ``>= 1``.
        max_samples: The ladder's largest ``K`` per value, one entry per value, each
            ``>= samples``: the study reports ``> K`` when MPPI has not matched GMPC by then.
        ladder_factor: The ladder's step factor, an int ``>= 2``.
        ladder_budget: Wall-clock seconds per value the ladder may spend (the recorded
            agent and env time of its rungs' episodes, the base MPPI row included), ``> 0``:
            the next rung is not started when the last one's time times ``ladder_factor``
            would exceed what is left.
        match_tolerance: MPPI *matches* GMPC when its mean cost over safe episodes is at
            most ``(1 + match_tolerance)`` times GMPC's (``0.01``: within 1 %), ``>= 0``.
        overrides: Planner config fields per value, then per method name (``{8: {"GMPC":
            {"horizon": 40}}}``), on top of the profile's ``method_overrides`` (the tuning of
            the study, DECISIONS.md#scaling-tuning). A ``-CBF`` method does not inherit its
            unfiltered twin's entry; the ladder's rungs take ``"MPPI"``'s with ``samples``
            replaced. Keys must be among :attr:`values`.

    Raises:
        ValueError: any of the above violated (the message names the field).
    """

    env_kwarg: str
    values: tuple[int, ...]
    episodes: tuple[int, ...]
    samples: int = 1024
    max_samples: tuple[int, ...] = ()
    ladder_factor: int = 2
    ladder_budget: float = 240.0
    match_tolerance: float = 0.01
    overrides: Mapping[int, Mapping[str, Mapping[str, Any]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.env_kwarg or not self.env_kwarg.isidentifier():
            raise ValueError(f"ScalingStudy.env_kwarg must be an argument name, got {self.env_kwarg!r}")
        values = tuple(self.values)
        if not values or not all(_is_count(v, 1) for v in values):
            raise ValueError(f"ScalingStudy.values must be non-empty ints >= 1, got {self.values!r}")
        if any(b <= a for a, b in itertools.pairwise(values)):
            raise ValueError(f"ScalingStudy.values must be strictly increasing, got {values!r}")
        episodes = tuple(self.episodes)
        if len(episodes) != len(values) or not all(_is_count(e, 1) for e in episodes):
            raise ValueError(
                f"ScalingStudy.episodes must hold one int >= 1 per value ({len(values)}), got {self.episodes!r}"
            )
        if not _is_count(self.samples, 1):
            raise ValueError(f"ScalingStudy.samples must be an int >= 1, got {self.samples!r}")
        max_samples = tuple(self.max_samples) or (self.samples,) * len(values)
        if len(max_samples) != len(values) or not all(_is_count(k, self.samples) for k in max_samples):
            raise ValueError(
                f"ScalingStudy.max_samples must hold one int >= samples ({self.samples}) per value "
                f"({len(values)}), got {self.max_samples!r}"
            )
        if not _is_count(self.ladder_factor, 2):
            raise ValueError(f"ScalingStudy.ladder_factor must be an int >= 2, got {self.ladder_factor!r}")
        if not (math.isfinite(self.ladder_budget) and self.ladder_budget > 0):
            raise ValueError(f"ScalingStudy.ladder_budget must be finite and > 0 (s), got {self.ladder_budget!r}")
        if not (math.isfinite(self.match_tolerance) and self.match_tolerance >= 0):
            raise ValueError(f"ScalingStudy.match_tolerance must be finite and >= 0, got {self.match_tolerance!r}")
        unknown = sorted(set(self.overrides) - set(values))
        if unknown:
            raise ValueError(f"ScalingStudy.overrides has entries for values {unknown} not in values {values}")
        frozen = {
            int(v): MappingProxyType({str(m): MappingProxyType(dict(f)) for m, f in by_method.items()})
            for v, by_method in self.overrides.items()
        }
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "episodes", episodes)
        object.__setattr__(self, "max_samples", max_samples)
        object.__setattr__(self, "overrides", MappingProxyType(frozen))

    def overrides_for(self, value: int, method: str) -> dict[str, Any]:
        """The planner config fields of ``method`` (a display name, e.g. ``"GMPC-CBF"``) at ``value``."""
        return dict(self.overrides.get(value, {}).get(method, {}))


@dataclass(frozen=True)
class TaskProfile:
    """One registered task and the defaults every experiment on it uses.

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
        method_overrides: Planner config fields a comparison method (by its display
            name, e.g. ``"GMPC-CBF"``) uses on this task instead of the config
            defaults; explicit overrides of a run still win. A ``-HOCBF`` method
            (the paper's barriers) uses its ``-CBF`` twin's entry, then its own on
            top (:func:`agents.harness.comparison.build`).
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
        scenarios: The comparison's scenarios, name -> :class:`Scenario` (``[a-z0-9_]+``);
            :data:`NOMINAL_SCENARIO` (no env options) is always there, added if missing.
            The shipped tasks have ``disturbed``, ``mismatch`` and ``noisy`` as well
            (DECISIONS.md#scenarios).
        robust_bound: The disturbance bound ``d_max`` (``SafetyFilterConfig.disturbance_bound``,
            in the units of the disturbed state rates, ``TaskModel.disturbance_dims``) of the
            comparison's robust filter (the ``-RCBF`` rows): the ``disturbed`` scenario's
            documented bound (DECISIONS.md#robust-filter).
        robust_spread: The relative half-width of the robust filter's parameter box: every one of
            the task's ``MISMATCH_PARAMETERS`` in ``[1 - spread, 1 + spread]`` times the model's
            (``SafetyFilterConfig.parameter_box``, :attr:`robust_parameters`); ``0``: no box. The
            default 0.2 covers the ``mismatch`` scenario's factors (DECISIONS.md#parameter-box).
        comparison: Whether the comparison runs the task by default (:func:`comparison_profiles`:
            ``safe-nav compare`` and ``figures`` without ``--envs``, Table I): the paper's two
            tasks. The multi-robot task (``False``) has its own study, the scaling study;
            ``--envs`` still runs it anywhere.
        scaling: The task's scaling study (``safe-nav scaling``), a :class:`ScalingStudy`, or
            ``None``: the task has none.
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
    method_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    hocbf_form: str | None = None
    title: str = ""
    scenarios: Mapping[str, Scenario] = field(default_factory=dict)
    robust_bound: float = 0.0
    robust_spread: float = 0.2
    comparison: bool = True
    scaling: ScalingStudy | None = None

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
        if not (math.isfinite(self.robust_bound) and self.robust_bound >= 0):
            raise ValueError(f"TaskProfile.robust_bound must be finite and >= 0, got {self.robust_bound!r}")
        if not (math.isfinite(self.robust_spread) and 0 <= self.robust_spread < 1):
            raise ValueError(f"TaskProfile.robust_spread must be finite and in [0, 1), got {self.robust_spread!r}")
        scenarios = {NOMINAL_SCENARIO: Scenario(description="the env as registered"), **self.scenarios}
        for name, scenario in scenarios.items():
            if not name or not all(c.islower() or c.isdigit() or c == "_" for c in name):
                raise ValueError(f"TaskProfile.scenarios: a name must match [a-z0-9_]+, got {name!r}")
            if not isinstance(scenario, Scenario):
                raise ValueError(f"TaskProfile.scenarios[{name!r}] must be a Scenario, got {type(scenario).__name__}")
        if self.scaling is not None and not isinstance(self.scaling, ScalingStudy):
            raise ValueError(f"TaskProfile.scaling must be None or a ScalingStudy, got {type(self.scaling).__name__}")
        if scenarios[NOMINAL_SCENARIO].env_kwargs:
            raise ValueError(f"TaskProfile.scenarios[{NOMINAL_SCENARIO!r}] takes no env options")
        object.__setattr__(self, "scenarios", MappingProxyType(scenarios))
        frozen = {str(k): MappingProxyType(dict(v)) for k, v in self.method_overrides.items()}
        object.__setattr__(self, "method_overrides", MappingProxyType(frozen))

    @property
    def robust_parameters(self) -> tuple[tuple[str, float, float], ...] | None:
        """The robust filter's parameter box ``((name, 1 - spread, 1 + spread), ...)``; ``None`` without one."""
        names = self.task_class.MISMATCH_PARAMETERS
        if not names or self.robust_spread == 0:
            return None
        return tuple((name, 1.0 - self.robust_spread, 1.0 + self.robust_spread) for name in sorted(names))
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
            vector_entry_point=profile.vector_entry_point
            or functools.partial(SafeNavVectorEnv, profile.entry_point),
        )
    _PROFILES[profile.id] = profile
    return profile


def profiles() -> tuple[TaskProfile, ...]:
    """Every registered profile, in registration order."""
    return tuple(_PROFILES.values())


def comparison_profiles() -> tuple[TaskProfile, ...]:
    """The profiles the comparison runs by default (``TaskProfile.comparison``), in registration order."""
    return tuple(p for p in _PROFILES.values() if p.comparison)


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
