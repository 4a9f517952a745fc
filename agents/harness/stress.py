"""The safety filter's stress suite: stress controllers and agents over named start sets (issue 12).

A :class:`StressCase` is one (task, method, start set) run for some episodes:

- ``method`` is a comparison method name (:func:`agents.harness.comparison.parse_method`):
  ``"random-CBF"`` or ``"adversarial-CBF"`` (a task's stress controller,
  ``task.stress_controllers()``, behind the env's own filter ``CBFSafetyFilter(env)``), or a
  planner or shipped policy (``"GMPC-CBF"``, ``"SAC-shielded-CBF"``, ...); without
  ``-CBF`` the same agent runs unfiltered (a reference);
- ``start_set`` is one of the task model's ``START_SETS`` (``task.start_sets()``): ``"env"``
  (the env's own start distribution), ``"certified"`` (uniform in a documented box, cut to
  the set the filter certifies) and the task's own (the unicycle's ``"head_on"``);
- ``barrier_form`` (optional) picks the env's filter; default the task's (the backup-set CBF);
- ``env_kwargs`` (optional) are further ``gym.make`` arguments of the env (e.g. a task's size).

Every case runs through the episode core (:func:`agents.harness.episodes.evaluate`):
episode ``i`` of a run with seed ``s`` resets env and agent with ``episode_seed(s, i)``;
for a start set other than ``"env"`` it starts from the state the start set's sampler
draws from ``np.random.default_rng(episode_seed(s, i))`` (:func:`start_states`), the
generator the env's own reset would draw from, passed as ``initial_states``. So a case
is deterministic per seed (up to the timings), and one episode of it can be replayed
alone (:func:`replay`: states, nominal and applied inputs, fallbacks per step).

:class:`StressSummary` reports what the issue asks for: unsafe episodes (and which),
infeasible steps, fallback steps by kind, interventions, the mean change the filter
made to the nominal input ``||u_filtered - u_nominal||`` per step (Euclidean, in the
input's units: for the quadrotor N and N m together), the filter's time per call and
the lowest safety margin, and the filter's part of the price of safety
(:func:`agents.harness.price_of_safety.intervention_stats`): the intervention share and the
mean correction, each with its 95 % interval over episodes, and the largest correction. The
stress controllers run behind the filter only: their cost and goal rate are no one's
objective, so the suite prices nothing against an unfiltered run (``safe-nav compare``
does, for the planners and policies). ``scripts/stress_filter.py`` runs the whole suite.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents.harness.comparison import (
    DEFAULT_METHODS,
    build,
    build_vector,
    check_filter_overrides,
    methods_for,
    parse_method,
)
from agents.harness.episodes import InitialStates, RunOptions, evaluate, run_episode
from agents.harness.experiments import comparison_tasks, experiment_for
from agents.harness.price_of_safety import intervention_stats
from agents.harness.records import EpisodeRecord, episode_seed
from agents.harness.statistics import format_interval
from agents.planning import check_count
from safe_nav_envs import TaskModel, get_profile, profiles

__all__ = [
    "AGENT_METHODS",
    "SCENARIO_METHODS",
    "EpisodeTrace",
    "StressCase",
    "StressSummary",
    "agent_cases",
    "controller_cases",
    "nominal_cases",
    "replay",
    "run_case",
    "scenario_cases",
    "start_states",
    "summarize_stress",
    "table_markdown",
]

#: The planner and policy rows of the suite: the comparison's filtered methods.
AGENT_METHODS: tuple[str, ...] = tuple(m for m in DEFAULT_METHODS if m.endswith("-CBF"))
#: The kinds of ``info["cbf_fallback"]`` other than ``"none"``, in table order.
FALLBACK_KINDS: tuple[str, ...] = ("backup", "blend", "least_violation", "safe_action")


def _kwargs_text(env_kwargs: Mapping[str, Any], prefix: str = "") -> str:
    """``" key=value ..."``, sorted by key: a case's env arguments (or, ``prefix="filter."``, filter
    overrides) in its label and table row."""
    return "".join(f" {prefix}{k}={v}" for k, v in sorted(env_kwargs.items()))


@dataclass(frozen=True)
class StressCase:
    """One (task, method, start set) of the stress suite.

    Attributes:
        task: A registered task's short name or id.
        method: A comparison method name, e.g. ``"random-CBF"``, ``"adversarial-CBF"``, ``"GMPC-CBF"``.
        start_set: One of the task model's ``START_SETS`` (``"env"``, ``"certified"``, ...).
        episodes: Number of episodes, ``>= 1``.
        seed: Run seed; episode ``i`` uses ``episode_seed(seed, i)``.
        barrier_form: The env's ``barrier_form`` (``None``: the task's default).
        env_kwargs: Further ``gym.make`` arguments of the env (``{}``: the registered env); the
            env checks them when a case is run.
        filter_overrides: ``SafetyFilterConfig`` fields of a filtered method's filter to replace
            (e.g. ``{"backup_blend": ()}``: the filter without backup blends); ``{}``: the
            experiment's filter (tuples given as lists are stored as tuples).

    Raises:
        ValueError: an unknown task, method, start set or barrier form, a bad count,
            ``env_kwargs`` not a mapping with string keys or holding ``barrier_form``, or filter
            overrides that are no ``SafetyFilterConfig`` fields, bad values, or on an unfiltered method.
    """

    task: str
    method: str
    start_set: str = "env"
    episodes: int = 100
    seed: int = 0
    barrier_form: str | None = None
    env_kwargs: Mapping[str, Any] = field(default_factory=dict, hash=False)
    filter_overrides: Mapping[str, Any] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        profile = get_profile(self.task)
        overrides = check_filter_overrides(parse_method(self.method), self.filter_overrides)
        object.__setattr__(self, "filter_overrides", overrides)
        if not isinstance(self.env_kwargs, Mapping) or not all(isinstance(k, str) for k in self.env_kwargs):
            raise ValueError(f"env_kwargs must be a mapping with str keys, got {self.env_kwargs!r}")
        if "barrier_form" in self.env_kwargs:
            raise ValueError("env_kwargs: give the filter's form as barrier_form, not in env_kwargs")
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs))
        object.__setattr__(self, "task", profile.short)
        object.__setattr__(self, "method", parse_method(self.method).name)
        check_count("episodes", self.episodes, 1)
        sets = profile.task_class.START_SETS
        if self.start_set not in sets:
            raise ValueError(f"{profile.short} has no start set {self.start_set!r}; it has: {', '.join(sets)}")
        forms = profile.task_class.barrier_forms
        if self.barrier_form is not None and self.barrier_form not in forms:
            raise ValueError(
                f"{profile.short} has no barrier_form {self.barrier_form!r}; it has: {', '.join(forms) or 'none'}"
            )

    @property
    def label(self) -> str:
        """``"task method start_set[ barrier_form][ key=value ...]"`` (the env kwargs sorted by key)."""
        form = "" if self.barrier_form is None else f" {self.barrier_form}"
        label = f"{self.task} {self.method} {self.start_set}{form}{_kwargs_text(self.env_kwargs)}"
        return label + _kwargs_text(self.filter_overrides, "filter.")

    @property
    def slug(self) -> str:
        """A file-name-safe version of :attr:`label`."""
        return re.sub(r"[^a-z0-9_.=]", "_", "_".join(self.label.lower().split()).replace("-", "_"))


@dataclass(frozen=True)
class StressSummary:
    """What one case measured.

    Attributes:
        task: The task's short name.
        method: The method's display name.
        start_set: The start set.
        barrier_form: The filter's barrier form as the env built it (``None``: the task has one set).
        seed: The run seed.
        episodes: Number of episodes.
        unsafe_episodes: Episodes that visited an unsafe state (``l(x) <= 0``).
        unsafe: Their indices (replay one with :func:`replay`).
        steps: Steps over all episodes.
        filtered_steps: Steps the filter ran on (0 unfiltered).
        interventions: Steps on which the filter changed the (clipped) nominal input.
        infeasible_steps: Steps with an infeasible filter QP.
        fallback_steps: Steps whose input came from a fallback, by kind (every kind of
            :data:`FALLBACK_KINDS`, zeros included, then any other kind seen).
        mean_action_change: Mean of ``||u_filtered - u_nominal||`` over the filtered steps, pooled
            (NaN unfiltered); equal to :attr:`correction_mean` when every episode has the same length
            (the suite's envs run every episode to its end).
        intervention_share: The intervention share, a fraction: the mean over episodes of the share
            of steps the filter changed the input (``EpisodeRecord.intervention_share``; NaN
            unfiltered, and for a case not run through the episode core).
        intervention_share_low: Lower end of its 95 % BCa bootstrap interval over episodes.
        intervention_share_high: Its upper end.
        correction_mean: The mean correction, in the input's units: the mean over episodes of each
            episode's mean ``||u_filtered - u_nominal||`` per step (NaN as ``intervention_share``).
        correction_mean_low: Lower end of its 95 % interval.
        correction_mean_high: Its upper end.
        correction_max: The largest correction of any step, in the input's units (NaN as above, or
            when a record predates ``EpisodeRecord.correction_max``).
        filter_time_median_ms: Median filter time per call in ms (NaN unfiltered).
        filter_time_p95_ms: Its 95th percentile in ms.
        min_safety_margin: Lowest ``l(x)`` over every visited state, in the task's units.
        wall_time_s: Wall time of the whole case in s (env and filter build included).
        env_kwargs: The case's further ``gym.make`` arguments (:attr:`StressCase.env_kwargs`).
        filter_overrides: The case's filter overrides (:attr:`StressCase.filter_overrides`).
    """

    task: str
    method: str
    start_set: str
    barrier_form: str | None
    seed: int
    episodes: int
    unsafe_episodes: int
    unsafe: tuple[int, ...]
    steps: int
    filtered_steps: int
    interventions: int
    infeasible_steps: int
    fallback_steps: dict[str, int] = field(default_factory=dict)
    mean_action_change: float = math.nan
    intervention_share: float = math.nan
    intervention_share_low: float = math.nan
    intervention_share_high: float = math.nan
    correction_mean: float = math.nan
    correction_mean_low: float = math.nan
    correction_mean_high: float = math.nan
    correction_max: float = math.nan
    filter_time_median_ms: float = math.nan
    filter_time_p95_ms: float = math.nan
    min_safety_margin: float = math.nan
    wall_time_s: float = math.nan
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    filter_overrides: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON-ready values (NaN stays a float; ``json.dumps`` writes it as ``NaN``)."""
        out = dataclasses.asdict(self)
        out["unsafe"] = list(self.unsafe)
        return out


def summarize_stress(
    case: StressCase, records: Sequence[EpisodeRecord], barrier_form: str | None, wall_time_s: float = math.nan
) -> StressSummary:
    """Aggregate one case's episode records into a :class:`StressSummary`.

    Raises:
        ValueError: ``records`` is empty.
    """
    if not records:
        raise ValueError("summarize_stress needs at least one episode record")
    times = np.asarray([t for r in records for t in r.filter_times]) * 1e3
    filtered = int(times.size)
    fallbacks = dict.fromkeys(FALLBACK_KINDS, 0)
    for r in records:
        for kind, n in r.fallbacks.items():
            fallbacks[kind] = fallbacks.get(kind, 0) + n
    unsafe = tuple(r.episode for r in records if not r.safe)
    price: dict[str, float] = {}
    if filtered:
        stats = intervention_stats(records)
        share, correction = stats.share, stats.correction
        price = {
            "intervention_share": share.estimate,
            "intervention_share_low": share.low,
            "intervention_share_high": share.high,
            "correction_mean": correction.estimate,
            "correction_mean_low": correction.low,
            "correction_mean_high": correction.high,
            "correction_max": stats.correction_max,
        }
    return StressSummary(
        task=case.task,
        method=case.method,
        start_set=case.start_set,
        barrier_form=barrier_form,
        seed=case.seed,
        episodes=len(records),
        unsafe_episodes=len(unsafe),
        unsafe=unsafe,
        steps=sum(r.length for r in records),
        filtered_steps=filtered,
        interventions=sum(r.interventions for r in records),
        infeasible_steps=sum(r.infeasible for r in records),
        fallback_steps=fallbacks,
        mean_action_change=sum(r.action_change for r in records) / filtered if filtered else math.nan,
        **price,
        filter_time_median_ms=float(np.median(times)) if filtered else math.nan,
        filter_time_p95_ms=float(np.percentile(times, 95)) if filtered else math.nan,
        min_safety_margin=min(r.min_safety_margin for r in records),
        wall_time_s=wall_time_s,
        env_kwargs=dict(case.env_kwargs),
        filter_overrides=dict(case.filter_overrides),
    )


def start_states(task: TaskModel, start_set: str, seed: int) -> InitialStates | None:
    """The per-episode starts of ``start_set``: ``None`` for ``"env"`` (the env draws them), else ``i -> (nx,)``.

    Episode ``i``'s start is drawn by ``task.start_sets()[start_set]`` from
    ``np.random.default_rng(episode_seed(seed, i))``, the generator ``env.reset(seed=episode_seed(seed, i))``
    draws its own start from (so ``"env"`` through the sampler gives the env's starts exactly).

    Raises:
        ValueError: the task has no such start set.
    """
    samplers = task.start_sets()
    if start_set not in samplers:
        raise ValueError(f"{type(task).__name__} has no start set {start_set!r}; it has: {', '.join(samplers)}")
    if start_set == "env":
        return None
    sampler = samplers[start_set]

    def start(i: int) -> np.ndarray:
        return sampler(np.random.default_rng(episode_seed(seed, i)))

    return start


def _env_kwargs(case: StressCase) -> dict[str, Any]:
    form = {} if case.barrier_form is None else {"barrier_form": case.barrier_form}
    return {**case.env_kwargs, **form}


def _build(case: StressCase, compile: bool) -> tuple[Any, gym.Env]:
    return build(
        parse_method(case.method),
        case.task,
        env_kwargs=_env_kwargs(case),
        compile=compile,
        filter_overrides=case.filter_overrides,
    )


def run_case(
    case: StressCase,
    *,
    compile: bool = False,
    jsonl_path: str | Path | None = None,
    progress: bool | Callable[[Iterable[int]], Iterable[int]] = False,
    num_envs: int | None = None,
) -> tuple[StressSummary, list[EpisodeRecord]]:
    """Run ``case`` through the episode core and summarise it.

    Args:
        case: The case.
        compile: Planners: ``torch.compile`` the solver (see :func:`agents.harness.comparison.build`).
        jsonl_path: Stream the episodes to this JSON Lines file (resumable, as in ``evaluate``).
        progress: As in :func:`agents.harness.episodes.evaluate`.
        num_envs: Run a stress controller's or planner's case on ``gym.make_vec`` with this
            many envs behind ``wrappers.VectorCBFSafetyFilter``
            (:func:`agents.harness.episodes.evaluate` on a vector env: the same records to the batched
            filter's rounding, many times faster); ``None``, or a policy's case: one env
            after the other (:func:`~agents.harness.episodes.evaluate`).

    Returns:
        The summary and the episode records in order.
    """
    start = time.perf_counter()
    method = parse_method(case.method)
    if num_envs is not None and method.kind.batched:
        check_count("num_envs", num_envs, 1)
        n = min(num_envs, case.episodes)
        planner, venv = build_vector(
            method, case.task, n, _env_kwargs(case), compile=compile, filter_overrides=case.filter_overrides
        )
        try:
            task = venv.unwrapped.task  # type: ignore[attr-defined]
            initial = start_states(task, case.start_set, case.seed)
            options = RunOptions(jsonl_path=jsonl_path, progress=progress, initial_states=initial)
            result = evaluate(planner, venv, case.episodes, case.seed, options)
        finally:
            venv.close()
    else:
        agent, env = _build(case, compile)
        try:
            task = env.unwrapped.task  # type: ignore[attr-defined]
            initial = start_states(task, case.start_set, case.seed)
            result = evaluate(
                agent, env, case.episodes, case.seed, jsonl_path=jsonl_path, progress=progress, initial_states=initial
            )
        finally:
            env.close()
    return summarize_stress(case, result.records, task.barrier_form, time.perf_counter() - start), result.records


@dataclass(frozen=True)
class EpisodeTrace:
    """One episode of a case, step by step (:func:`replay`).

    Attributes:
        case: The case.
        episode: The episode index.
        reset_seed: ``episode_seed(case.seed, episode)``.
        start: The start state ``(nx,)``.
        states: Every visited state ``(length + 1, nx)``.
        actions_nominal: The agent's input per step ``(length, nu)``.
        actions_filtered: The input the env applied per step ``(length, nu)`` (the nominal one unfiltered).
        fallback: ``info["cbf_fallback"]`` per step (``"none"`` unfiltered).
        status: ``info["cbf_status"]`` per step (``""`` unfiltered).
        safety_margin: ``l(x)`` of every visited state ``(length + 1,)``.
        safe: No visited state was unsafe.
    """

    case: StressCase
    episode: int
    reset_seed: int
    start: list[float]
    states: list[list[float]]
    actions_nominal: list[list[float]]
    actions_filtered: list[list[float]]
    fallback: list[str]
    status: list[str]
    safety_margin: list[float]
    safe: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the case's fields under ``"case"``, the rest as lists."""
        return dataclasses.asdict(self)


def replay(case: StressCase, episode: int, *, compile: bool = False) -> EpisodeTrace:
    """Run episode ``episode`` of ``case`` alone, as :func:`run_case` runs it, and keep every step.

    Raises:
        ValueError: ``episode`` outside ``0 .. case.episodes - 1``.
    """
    if not 0 <= episode < case.episodes:
        raise ValueError(f"episode must lie in 0 .. {case.episodes - 1}, got {episode}")
    agent, env = _build(case, compile)
    nominal: list[list[float]] = []
    applied: list[list[float]] = []
    fallback: list[str] = []
    status: list[str] = []
    margins: list[float] = []

    def observe(_episode: int, info: Mapping[str, Any], action: Any) -> None:
        margins.append(float(info["safety_margin"]))
        if action is None:  # the reset's info
            return
        given = np.asarray(action, dtype=np.float64).reshape(-1)
        nominal.append([float(v) for v in info.get("action_nominal", given)])
        applied.append([float(v) for v in info.get("action_filtered", given)])
        fallback.append(str(info.get("cbf_fallback", "none")))
        status.append(str(info.get("cbf_status", "")))

    try:
        starts = start_states(env.unwrapped.task, case.start_set, case.seed)  # type: ignore[attr-defined]
        record = run_episode(
            agent, env, episode, case.seed, record_trajectory=True, initial_states=starts, observer=observe
        )
    finally:
        env.close()
    assert record.trajectory is not None and record.start is not None
    return EpisodeTrace(
        case=case,
        episode=episode,
        reset_seed=record.seed,
        start=record.start,
        states=record.trajectory,
        actions_nominal=nominal,
        actions_filtered=applied,
        fallback=fallback,
        status=status,
        safety_margin=margins,
        safe=record.safe,
    )


def _select(names: Iterable[str], wanted: Sequence[str]) -> list[str]:
    return [n for n in names if not wanted or n in wanted]


def controller_cases(
    episodes: int,
    seed: int = 0,
    *,
    tasks: Sequence[str] = (),
    controllers: Sequence[str] = (),
    start_sets: Sequence[str] = (),
    barrier_form: str | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
) -> list[StressCase]:
    """Every (task, stress controller, start set) behind the filter, from the task models' own lists.

    Args:
        episodes: Episodes per case.
        seed: Run seed.
        tasks: Short names or ids to keep (empty: every registered task).
        controllers: Stress controllers to keep (empty: each task's ``STRESS_CONTROLLERS``).
        start_sets: Start sets to keep (empty: each task's ``START_SETS``).
        barrier_form: The filter's form for every case (``None``: each task's default).
        env_kwargs: Further ``gym.make`` arguments for every case (:attr:`StressCase.env_kwargs`).
    """
    wanted = {get_profile(t).short for t in tasks}
    extra = dict(env_kwargs or {})
    cases = []
    for profile in profiles() if wanted else comparison_tasks():
        if wanted and profile.short not in wanted:
            continue
        cls = profile.task_class
        for controller in _select(cls.STRESS_CONTROLLERS, controllers):
            for start_set in _select(cls.START_SETS, start_sets):
                cases.append(
                    StressCase(profile.short, f"{controller}-CBF", start_set, episodes, seed, barrier_form, extra)
                )
    return cases


def nominal_cases(episodes: int, seed: int = 0, *, nominals: Sequence[str] = (), **kwargs: Any) -> list[StressCase]:
    """Deprecated: :func:`controller_cases` (``nominals`` is its ``controllers``), kept one release."""
    warnings.warn("nominal_cases is deprecated: use controller_cases(controllers=...)", DeprecationWarning, 2)
    return controller_cases(episodes, seed, controllers=nominals, **kwargs)


def agent_cases(
    episodes: int,
    seed: int = 0,
    *,
    methods: Sequence[str] = AGENT_METHODS,
    tasks: Sequence[str] = (),
    start_sets: Sequence[str] = ("env", "head_on"),
    barrier_form: str | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
) -> list[StressCase]:
    """The planner and policy rows: every method that exists for a task (policies if shipped) on its start sets.

    Start sets a task does not have are skipped (``"head_on"`` is the unicycle's); ``env_kwargs``
    as in :func:`controller_cases`.
    """
    wanted = {get_profile(t).short for t in tasks}
    extra = dict(env_kwargs or {})
    cases = []
    for profile in profiles() if wanted else comparison_tasks():
        if wanted and profile.short not in wanted:
            continue
        for method in methods_for(profile, methods):
            for start_set in _select(profile.task_class.START_SETS, start_sets):
                cases.append(StressCase(profile.short, method.name, start_set, episodes, seed, barrier_form, extra))
    return cases


#: The stress controllers of the scenario cases: the stress controllers behind the robust filter.
SCENARIO_METHODS: tuple[str, ...] = ("random-RCBF", "adversarial-RCBF")


def scenario_cases(
    episodes: int,
    seed: int = 0,
    *,
    tasks: Sequence[str] = (),
    scenarios: Sequence[str] = ("disturbed", "mismatch", "noisy"),
    methods: Sequence[str] = SCENARIO_METHODS,
    start_sets: Sequence[str] = ("env",),
) -> list[StressCase]:
    """The perturbation scenarios' cases: each task's scenario env options (``Experiment.scenarios``), every method.

    A scenario a task lacks is skipped, as is a robust method on a task without a robust filter.

    Args:
        episodes: Episodes per case.
        seed: Run seed.
        tasks: Short names or ids to keep (empty: the comparison's tasks).
        scenarios: Scenario names (``"disturbed"``, ``"mismatch"``, ``"noisy"``, ...).
        methods: Method names (default: the random and adversarial controllers behind the robust filter).
        start_sets: Start sets (those a task lacks are skipped).
    """
    wanted = {get_profile(t).short for t in tasks}
    cases = []
    for profile in profiles() if wanted else comparison_tasks():
        if wanted and profile.short not in wanted:
            continue
        for name in scenarios:
            scenario = experiment_for(profile).scenarios.get(name)
            if scenario is None:
                continue
            for method in methods:
                if parse_method(method).robust and experiment_for(profile).robust_bound <= 0:
                    continue
                for start_set in _select(profile.task_class.START_SETS, start_sets):
                    kwargs = dict(scenario.env_kwargs)
                    cases.append(StressCase(profile.short, method, start_set, episodes, seed, None, kwargs))
    return cases


def _fmt(value: float, digits: int) -> str:
    return "n/a" if math.isnan(value) else f"{value:.{digits}f}"


def _interval(estimate: float, low: float, high: float, digits: int, scale: float, otherwise: float) -> str:
    """``estimate [low, high]`` times ``scale``; ``otherwise`` alone (times ``scale``) when ``estimate`` is NaN."""
    if math.isnan(estimate):
        return _fmt(scale * otherwise, digits)
    return format_interval(estimate, low, high, digits, scale)


def table_markdown(summaries: Sequence[StressSummary]) -> str:
    """One row per case: unsafe episodes, infeasible and fallback steps, interventions, corrections, time.

    ``filter`` is the env's ``barrier_form`` (``none``: unfiltered), ``intervention share %``
    :attr:`StressSummary.intervention_share` with its 95 % interval (a case without one, a user
    system's: the pooled share of filtered steps the filter changed), ``mean correction``
    :attr:`StressSummary.correction_mean` with its interval (else
    :attr:`StressSummary.mean_action_change`), ``max correction`` :attr:`StressSummary.correction_max`.
    """
    kinds = list(FALLBACK_KINDS)
    for s in summaries:
        kinds += [k for k in s.fallback_steps if k not in kinds]
    head = (
        "| task | method | filter | start set | episodes | unsafe | steps | infeasible steps | "
        + " | ".join(f"fallback {k}" for k in kinds)
        + " | intervention share % | mean correction | max correction"
        + " | filter ms (median / p95) | min margin | wall s |"
    )
    rule = "|" + "---|" * (head.count("|") - 1)
    rows = [head, rule]
    for s in summaries:
        pooled = s.interventions / s.filtered_steps if s.filtered_steps else math.nan
        cells = [
            s.task + _kwargs_text(s.env_kwargs),
            s.method,
            ((s.barrier_form or "default") + _kwargs_text(s.filter_overrides)) if s.filtered_steps else "none",
            s.start_set,
            str(s.episodes),
            f"**{s.unsafe_episodes}**" if s.unsafe_episodes else "0",
            str(s.steps),
            str(s.infeasible_steps),
            *(str(s.fallback_steps.get(k, 0)) for k in kinds),
            _interval(s.intervention_share, s.intervention_share_low, s.intervention_share_high, 1, 100.0, pooled),
            _interval(s.correction_mean, s.correction_mean_low, s.correction_mean_high, 3, 1.0, s.mean_action_change),
            _fmt(s.correction_max, 3),
            f"{_fmt(s.filter_time_median_ms, 3)} / {_fmt(s.filter_time_p95_ms, 3)}",
            _fmt(s.min_safety_margin, 4),
            _fmt(s.wall_time_s, 1),
        ]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"
