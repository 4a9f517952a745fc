"""Experiments on the registered tasks: each task's comparison rows, scenarios, robust filter and scaling study.

The env layer (:mod:`safe_nav_envs`) registers tasks; everything about an *experiment* on a
task lives here, one :class:`Experiment` per task, registered by :func:`register_experiment`:
the planner settings each comparison method uses on it (``method_overrides``), the scenarios
``safe-nav compare --scenario`` runs (:class:`Scenario`), the robust filter's disturbance
bound and parameter box (the ``-RCBF`` rows), whether Table I's comparison runs the task, and
its scaling study (:class:`ScalingStudy`). A registered task without an experiment gets the
default one (:func:`experiment_for`): the nominal scenario only, no robust filter, in the
comparison. The shipped tasks' experiments are registered at the end of this module.

A new comparison setting for a task is one ``register_experiment(Experiment(task=..., ...))``
call (``replace=True`` over a registered one); the tuning history of every shipped value is in
``results/DECISIONS.md`` (each entry cited where the value is set).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from agents.harness.registry import register_unique
from safe_nav_envs import TaskProfile, get_profile, profiles

__all__ = [
    "NOMINAL_SCENARIO",
    "Experiment",
    "ScalingStudy",
    "Scenario",
    "comparison_tasks",
    "experiment_for",
    "register_experiment",
]

#: The scenario every task has: the env as registered, no perturbation (the paper's setting).
NOMINAL_SCENARIO = "nominal"


@dataclass(frozen=True)
class Scenario:
    """A documented set of env options under which ``safe-nav compare --scenario NAME`` runs.

    Attributes:
        env_kwargs: ``gym.make`` arguments of the scenario: its ``perturbations`` (a mapping of
            ``disturbance``, ``disturbance_bound``, ``model_mismatch``, ``action_noise``,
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
            {"horizon": 40}}}``), on top of the experiment's ``method_overrides`` (the tuning of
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
class Experiment:
    """The experiments on one registered task.

    Attributes:
        task: The task's Gymnasium id (a registered :class:`~safe_nav_envs.TaskProfile`).
        method_overrides: Planner config fields a comparison method (by its display
            name, e.g. ``"GMPC-CBF"``) uses on this task instead of the config
            defaults; explicit overrides of a run still win. A ``-HOCBF`` or ``-RCBF``
            method uses its ``-CBF`` twin's entry, then its own on top
            (:func:`agents.harness.comparison.build`).
        scenarios: The comparison's scenarios, name -> :class:`Scenario` (``[a-z0-9_]+``);
            :data:`NOMINAL_SCENARIO` (no env options) is always there, added if missing.
            The shipped tasks have ``disturbed``, ``mismatch`` and ``noisy`` as well
            (DECISIONS.md#scenarios).
        robust_bound: The disturbance bound ``d_max`` (``SafetyFilterConfig.disturbance_bound``,
            in the units of the disturbed state rates, ``TaskModel.disturbance_dims``) of the
            comparison's robust filter (the ``-RCBF`` rows): the ``disturbed`` scenario's
            documented bound (DECISIONS.md#robust-filter); ``0``: the task has no ``-RCBF`` rows.
        robust_spread: The relative half-width of the robust filter's parameter box: every one of
            the task's ``MISMATCH_PARAMETERS`` in ``[1 - spread, 1 + spread]`` times the model's
            (``SafetyFilterConfig.parameter_box``, :attr:`robust_parameters`); ``0``: no box. The
            default 0.2 covers the ``mismatch`` scenario's factors (DECISIONS.md#parameter-box).
        comparison: Whether the comparison runs the task by default (:func:`comparison_tasks`:
            ``safe-nav compare`` and ``figures`` without ``--envs``, Table I): the paper's two
            tasks. The multi-robot task (``False``) has its own study, the scaling study;
            ``--envs`` still runs it anywhere.
        scaling: The task's scaling study (``safe-nav scaling``), a :class:`ScalingStudy`, or
            ``None``: the task has none.

    Raises:
        ValueError: an unregistered task, or a field out of its range (the message names it).
    """

    task: str
    method_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    scenarios: Mapping[str, Scenario] = field(default_factory=dict)
    robust_bound: float = 0.0
    robust_spread: float = 0.2
    comparison: bool = True
    scaling: ScalingStudy | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "task", get_profile(self.task).id)  # ValueError naming the registered tasks
        if not (math.isfinite(self.robust_bound) and self.robust_bound >= 0):
            raise ValueError(f"Experiment.robust_bound must be finite and >= 0, got {self.robust_bound!r}")
        if not (math.isfinite(self.robust_spread) and 0 <= self.robust_spread < 1):
            raise ValueError(f"Experiment.robust_spread must be finite and in [0, 1), got {self.robust_spread!r}")
        if not isinstance(self.comparison, bool):
            raise ValueError(f"Experiment.comparison must be a bool, got {self.comparison!r}")
        scenarios = {NOMINAL_SCENARIO: Scenario(description="the env as registered"), **self.scenarios}
        for name, scenario in scenarios.items():
            if not name or not all(c.islower() or c.isdigit() or c == "_" for c in name):
                raise ValueError(f"Experiment.scenarios: a name must match [a-z0-9_]+, got {name!r}")
            if not isinstance(scenario, Scenario):
                raise ValueError(f"Experiment.scenarios[{name!r}] must be a Scenario, got {type(scenario).__name__}")
        if self.scaling is not None and not isinstance(self.scaling, ScalingStudy):
            raise ValueError(f"Experiment.scaling must be None or a ScalingStudy, got {type(self.scaling).__name__}")
        if scenarios[NOMINAL_SCENARIO].env_kwargs:
            raise ValueError(f"Experiment.scenarios[{NOMINAL_SCENARIO!r}] takes no env options")
        object.__setattr__(self, "scenarios", MappingProxyType(scenarios))
        frozen = {str(k): MappingProxyType(dict(v)) for k, v in self.method_overrides.items()}
        object.__setattr__(self, "method_overrides", MappingProxyType(frozen))

    @property
    def profile(self) -> TaskProfile:
        """The task's profile: the registered one, or the caller's own that :meth:`with_profile` attached."""
        own: TaskProfile | None = self.__dict__.get("_profile")
        return own if own is not None else get_profile(self.task)

    def with_profile(self, profile: TaskProfile) -> Experiment:
        """This experiment on ``profile`` of the same id (e.g. ``dataclasses.replace`` of the registered one).

        Raises:
            ValueError: ``profile`` has another id.
        """
        if profile.id != self.task:
            raise ValueError(f"Experiment of {self.task!r} cannot take the profile of {profile.id!r}")
        new = dataclasses.replace(self)
        object.__setattr__(new, "_profile", profile)
        return new

    @property
    def robust_parameters(self) -> tuple[tuple[str, float, float], ...] | None:
        """The robust filter's parameter box ``((name, 1 - spread, 1 + spread), ...)``; ``None`` without one."""
        names = self.profile.task_class.MISMATCH_PARAMETERS
        if not names or self.robust_spread == 0:
            return None
        return tuple((name, 1.0 - self.robust_spread, 1.0 + self.robust_spread) for name in sorted(names))


_EXPERIMENTS: dict[str, Experiment] = {}


def register_experiment(experiment: Experiment, *, replace: bool = False) -> Experiment:
    """Register ``experiment`` for its task; an equal one again is a no-op.

    Raises:
        ValueError: the task already has another experiment (``replace=True`` replaces it).
    """
    return register_unique(_EXPERIMENTS, experiment.task, experiment, "the experiment of task", replace=replace)


def experiment_for(task: str | TaskProfile) -> Experiment:
    """The experiment of ``task`` (a profile, an id or a short name): the registered one, else the default.

    Raises:
        ValueError: an unregistered task (the message lists the registered ones).
    """
    profile = task if isinstance(task, TaskProfile) else get_profile(task)
    experiment = _EXPERIMENTS.get(profile.id) or Experiment(profile.id)
    # A profile of the caller's own under a registered id (a test's dataclasses.replace): its fields win.
    return experiment if profile is get_profile(profile.id) else experiment.with_profile(profile)


def comparison_tasks() -> tuple[TaskProfile, ...]:
    """The tasks the comparison runs by default (``Experiment.comparison``), in registration order."""
    return tuple(p for p in profiles() if experiment_for(p).comparison)


# --- the shipped tasks' experiments --------------------------------------------------------------------------------


def _tuned(gmpc: dict[str, Any], mppi: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """A scaling study's overrides at one value: each planner's settings, for its ``-CBF`` twin too."""
    return {"GMPC": gmpc, "GMPC-CBF": gmpc, "MPPI": mppi, "MPPI-CBF": mppi}


# DECISIONS.md#gmpc-backtracking: the backtracking line search (the first accepted step, down to 3e-4; one
# value-and-gradient pass where the unit step is taken) makes an iteration cheap enough for 100 iterations to tight
# tolerances within issue 26's pace: the closed loop at IPOPT's optimum on both tasks.
_GMPC_BACKTRACKING: dict[str, Any] = {
    "max_iterations": 100,
    "tol_change": 1e-9,
    "tol_grad": 1e-7,
    "line_search": "first",
    "line_search_steps": (1.0, 0.5, 0.25, 0.1, 0.05, 0.02, 0.01, 0.003, 0.001, 0.0003),
}
# DECISIONS.md#gmpc-unicycle-optimum: solved that far, the default penalty (10 on l(x) within 2 cm) lets 4 of 100
# tuning starts graze the obstacle; 30 keeps all safe, the gap to IPOPT +1.46 -> -0.12 % on the tuning starts.
# GMPC-CBF plans with GMPC's own penalty on l(x) (DECISIONS.md#gmpc-cbf-plain-penalty).
_UNICYCLE_GMPC: dict[str, Any] = {**_GMPC_BACKTRACKING, "penalty_weight": 30.0}
register_experiment(
    Experiment(
        task="SafeNav/Unicycle-v0",
        # DECISIONS.md#gmpc-cbf-plain-penalty: GMPC-CBF plans with GMPC's own penalty on l(x) (the filter's
        # several backups, the plan certificate and the certified nominal leave its plans alone; the
        # filter-aware penalty, DECISIONS.md#filter-aware-penalty, cost 6 points of goal rate at 1,000
        # episodes). GMPC-HOCBF's weaker penalty (DECISIONS.md#gmpc-cbf-unicycle-penalty) goes on top of
        # its -CBF twin's entry.
        method_overrides={
            "GMPC": _UNICYCLE_GMPC,
            "GMPC-CBF": _UNICYCLE_GMPC,
            "GMPC-HOCBF": {"penalty_on": "safety", "penalty_weight": 0.5},
        },
        # DECISIONS.md#scenarios: gusts of 0.1 m/s (the nominal filter fails on 15 % of random-input
        # episodes, the robust one on none), the speed 10 % faster than modelled, sensor and actuator noise.
        scenarios={
            "disturbed": Scenario(
                {"perturbations": {"disturbance": "gust", "disturbance_bound": 0.1}},
                "gusts of 0.1 m/s on the position rates, a random direction held 10 steps",
            ),
            "mismatch": Scenario(
                {"perturbations": {"model_mismatch": {"speed": 1.1}}}, "the true speed 10 % above the model's"
            ),
            "noisy": Scenario(
                {"perturbations": {"observation_noise": (0.01, 0.01, 0.02), "action_noise": 0.05}},
                "state noise 1 cm / 0.02 rad, input noise 5 % of the half-range (std)",
            ),
        },
        robust_bound=0.1,
    )
)
# DECISIONS.md#gmpc-cost-smoothing: the hovering plans meet the distance cost's kink at the goal, where L-BFGS's line
# search stalls; smoothed by 1 cm. DECISIONS.md#gmpc-backtracking: 100 iterations at 0.27-0.53 ms a step (the
# machine's phase): the gap to IPOPT 1.69 -> 0.35 % on the comparison's starts. DECISIONS.md#gmpc-reparam-slope: the
# torque's variable 3x steeper than the thrust's conditions the problem for L-BFGS: 0.68 -> 0.30 % on the tuning
# starts, 0.35 -> 0.29 % on the comparison's.
_QUADROTOR_GMPC: dict[str, Any] = {**_GMPC_BACKTRACKING, "reparam_slope": (1.0, 3.0), "cost_smoothing": 1e-2}
register_experiment(
    Experiment(
        task="SafeNav/QuadrotorRoom-v0",
        method_overrides={"GMPC": _QUADROTOR_GMPC, "GMPC-CBF": _QUADROTOR_GMPC},
        # DECISIONS.md#scenarios: wind gusts of 0.25 m/s^2, a heavier vehicle with less inertia than
        # modelled (+-20 %), sensor and actuator noise.
        scenarios={
            "disturbed": Scenario(
                {"perturbations": {"disturbance": "gust", "disturbance_bound": 0.25}},
                "wind gusts of 0.25 m/s^2 on the translational accelerations, a random direction held 10 steps",
            ),
            "mismatch": Scenario(
                {"perturbations": {"model_mismatch": {"mass": 1.2, "inertia": 0.8}}},
                "the true mass 20 % above, the inertia 20 % below the model's",
            ),
            "noisy": Scenario(
                {"perturbations": {"observation_noise": (0.01, 0.01, 0.02, 0.05, 0.05, 0.1), "action_noise": 0.05}},
                "state noise 1 cm / 0.02 rad / 5 cm/s / 0.1 rad/s, input noise 5 % of the half-range (std)",
            ),
        },
        robust_bound=0.25,
    )
)
register_experiment(
    Experiment(
        task="SafeNav/MultiRobot-v0",
        # Gusts on every robot's acceleration (DECISIONS.md#scenarios).
        scenarios={
            "disturbed": Scenario(
                {"perturbations": {"disturbance": "gust", "disturbance_bound": 0.1}},
                "gusts of 0.1 m/s^2 on every robot's acceleration, a random direction held 10 steps",
            ),
        },
        robust_bound=0.1,
        # Not a Table I task: its experiment is the scaling study over n_robots (safe-nav scaling,
        # DECISIONS.md#scaling-tuning for the per-value planner settings and budgets).
        comparison=False,
        scaling=ScalingStudy(
            env_kwarg="n_robots",
            values=(1, 2, 4, 8, 16),
            # Two episodes per value, one at 16 robots: the budget of the default study (DECISIONS.md#scaling-study).
            episodes=(2, 2, 2, 2, 1),
            samples=1024,
            max_samples=(16384,) * 5,
            ladder_budget=150.0,
            match_tolerance=0.01,
            # DECISIONS.md#scaling-tuning: per value the lowest cost over safe episodes of a small sweep
            # (GMPC: horizon, penalty weight / margin, iterations; MPPI: temperature, noise, horizon);
            # the -CBF rows take their planner's settings.
            overrides={
                1: _tuned({"horizon": 40}, {"horizon": 40, "noise_scale": 0.5}),
                2: _tuned({"horizon": 40, "penalty_weight": 3.0}, {"temperature": 0.1}),
                4: _tuned({"horizon": 40, "penalty_weight": 3.0}, {"temperature": 0.1}),
                8: _tuned({"max_iterations": 50}, {"noise_scale": 0.5}),
                16: _tuned({"penalty_weight": 5.0}, {"noise_scale": 0.5}),
            },
        ),
    )
)
