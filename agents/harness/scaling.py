"""The scaling study (``safe-nav scaling``): does sampling-based MPC degrade with the state dimension?

The paper claims that the cost of sampling-based MPC "scales superlinearly" with the
state dimension, so that GMPC's advantage grows with it. The study measures that on
every task whose experiment has a :class:`~agents.harness.experiments.ScalingStudy` (the shipped one
sweeps a robot count, so that ``nx`` grows linearly with the value): for each value of the study's env argument
it runs GMPC, MPPI with ``K = ScalingStudy.samples`` and their ``-CBF`` twins on the same
starts (:func:`agents.harness.episodes.evaluate`, episode ``i`` from ``episode_seed(seed,
i)``), then the *ladder*: MPPI (unfiltered) with ``K * ladder_factor^k`` samples until its
mean cost over safe episodes is within ``match_tolerance`` of GMPC's, the value's
``max_samples`` is reached or its ``ladder_budget`` is spent.

Contracts:

- Every planner is built by :func:`agents.harness.comparison.build` with the experiment's
  ``method_overrides``, then the study's per-value ``overrides`` (its tuning,
  DECISIONS.md#scaling-tuning), then :attr:`ScalingConfig.overrides`; eager (no
  ``torch.compile``) unless :attr:`ScalingConfig.compile`, one intra-op thread each (the
  planners' default), so both planners pay the same Python overhead.
- Records stream to ``OUT/records/SHORT/ENV_KWARG=VALUE/METHOD.jsonl`` (MPPI rows
  ``mppi-kK.jsonl``, vector-env rows ``...-vector.jsonl``); a rerun resumes and adds
  nothing that is done. The ladder decides from recorded numbers only (costs, and the
  recorded agent + env time of a rung), so a resumed run takes the decisions the
  interrupted one took.
- ``OUT/table.md`` (what is printed), ``OUT/table.csv`` (every row's summary) and
  ``OUT/scaling.png|pdf`` (cost gap and time per step against the value, MPPI's required
  samples) are rewritten from the rows of the run (a run of fewer values or methods
  rewrites them with fewer rows: give it its own ``--out``). ``--quick`` writes to ``OUT/quick/``.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

from agents.harness import distributed
from agents.harness.comparison import SERIAL, Method, build, build_vector, parse_method
from agents.harness.config_cli import add_config_arguments, config_from_args, writable_folder
from agents.harness.distributed import Execution, add_execution_arguments, execution_from_args
from agents.harness.episodes import evaluate
from agents.harness.experiments import Experiment, ScalingStudy, experiment_for
from agents.harness.records import check_seed
from agents.harness.scaling_report import scaling_figure, scaling_markdown, write_scaling_csv
from agents.harness.summary import Summary
from safe_nav_envs import TaskProfile, get_profile, profiles

__all__ = [
    "DEFAULT_METHODS",
    "ScalingConfig",
    "ScalingRow",
    "ScalingValue",
    "add_arguments",
    "main",
    "run_scaling",
]

#: The study's rows at every value, the ladder's reference first.
DEFAULT_METHODS: tuple[str, ...] = ("GMPC", "MPPI", "GMPC-CBF", "MPPI-CBF")

#: ``--quick``: the first two values, one episode of this many steps, MPPI with these samples and ladder top.
_QUICK_STEPS, _QUICK_SAMPLES, _QUICK_MAX_SAMPLES = 10, 32, 64


@dataclass(frozen=True)
class ScalingConfig:
    """Settings of ``safe-nav scaling`` (the study's values and budgets come from the task's experiment).

    Attributes:
        env: The task (id or short name) whose ``Experiment.scaling`` runs; empty: every
            registered task that has one.
        values: Values of the study's env argument to run (e.g. ``1,2,4``); empty: the
            experiment's. A value outside the experiment's needs ``episodes``.
        methods: The rows at every value, planners only (``GMPC``, ``MPPI`` and their ``-CBF``
            / ``-HOCBF`` / ``-RCBF`` twins); the ladder needs ``GMPC`` and ``MPPI`` among them.
        episodes: Episodes per value; 0: the experiment's per-value counts (``ScalingStudy.episodes``).
            ``--episodes 100 --methods GMPC-CBF,MPPI-CBF --no-ladder`` is the filter's 100-episode bar.
        ladder: Run MPPI's sample ladder after the rows (needs ``GMPC`` and ``MPPI`` in ``methods``).
        max_samples: The ladder's largest ``K`` at every value; 0: the experiment's per-value ``max_samples``.
        overrides: Planner config fields on top of the experiment's, at every value, each
            ``METHOD.field=value`` (the value read as JSON, else as a string), e.g.
            ``GMPC.horizon=40``: how the tuning sweeps run (DECISIONS.md#scaling-tuning).
        seed: Run seed, an int >= 0; episode ``i`` starts from ``episode_seed(seed, i)`` for every method.
        num_envs: Episodes stepped at once through a vector env (``evaluate`` on a vector env: one batched
            plan and one batched filter call per step, records in ``METHOD-vector.jsonl``); 0: one
            episode at a time (``evaluate``, the study's default). Its times are amortised over
            the batch, not one problem's: for many episodes of cheap rows (the 100-episode bar).
        compile: ``torch.compile`` the planners (one compile per value, planner and ``K``,
            minutes each from a cold cache); default eager, the study's footing.
        out: Output folder: records, ``table.md``, ``table.csv``, ``scaling.png|pdf``.
        quick: Smoke run into ``OUT/quick/``: the first two values (or ``values``), one
            episode of 10 steps, MPPI with 32 samples, a ladder up to 64.
    """

    env: str = ""
    values: tuple[int, ...] = ()
    methods: tuple[str, ...] = DEFAULT_METHODS
    episodes: int = 0
    ladder: bool = True
    max_samples: int = 0
    overrides: tuple[str, ...] = ()
    seed: int = 0
    num_envs: int = 0
    compile: bool = False
    out: str = "results/scaling"
    quick: bool = False

    def __post_init__(self) -> None:
        if self.env:
            get_profile(self.env)  # raises ValueError naming the registered tasks
        if any(v < 1 for v in self.values):
            raise ValueError(f"values must be >= 1, got {self.values}")
        if not self.methods:
            raise ValueError("methods must name at least one planner")
        for name in self.methods:
            if parse_method(name).agent not in ("gmpc", "mppi"):
                raise ValueError(f"methods: {name!r} is not a planner (GMPC or MPPI, filtered or not)")
        check_seed(self.seed)  # ValueError naming seed
        if self.episodes < 0 or self.max_samples < 0 or self.num_envs < 0:
            raise ValueError(
                f"episodes, max_samples and num_envs must be >= 0, got {self.episodes}, {self.max_samples}, "
                f"{self.num_envs}"
            )
        for text in self.overrides:
            _parse_override(text)

    def override_map(self) -> dict[str, dict[str, Any]]:
        """:attr:`overrides` as ``{method display name: {field: value}}``."""
        out: dict[str, dict[str, Any]] = {}
        for text in self.overrides:
            method, name, value = _parse_override(text)
            out.setdefault(method, {})[name] = value
        return out


def _parse_override(text: str) -> tuple[str, str, Any]:
    """``"GMPC.horizon=40"`` -> ``("GMPC", "horizon", 40)``; ``ValueError`` naming ``overrides`` if malformed."""
    head, sep, raw = text.partition("=")
    method, dot, name = head.rpartition(".")
    if not (sep and dot and method and name.isidentifier()):
        raise ValueError(f"overrides: expected METHOD.field=value, got {text!r}")
    try:
        value: Any = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return parse_method(method).name, name, value


@dataclass(frozen=True)
class ScalingRow:
    """One (value, method, samples) run of the study.

    Attributes:
        value: The env argument's value (e.g. ``n_robots``).
        nx: The task's state dimension at that value.
        method: The method's display name (``"MPPI"`` for every rung of the ladder).
        samples: MPPI's ``K``; ``None`` for GMPC rows.
        ladder: Whether the row is a ladder rung above the base ``K``.
        summary: The run's :class:`~agents.harness.summary.Summary`.
        wall: Recorded agent + env time of all its episodes, in s (the ladder's budget reads it).
    """

    value: int
    nx: int
    method: str
    samples: int | None
    ladder: bool
    summary: Summary
    wall: float


@dataclass(frozen=True)
class ScalingValue:
    """The ladder's outcome at one value.

    Attributes:
        value: The env argument's value.
        required: The smallest ladder ``K`` whose MPPI matched GMPC, or ``None``.
        reached: The largest ``K`` run.
        reason: ``"matched"``, ``"max_samples"`` (the next ``K`` exceeds the value's top),
            ``"budget"`` (the next rung would overrun ``ladder_budget``), ``"no reference"``
            (GMPC had no safe episode) or ``"off"`` (no ladder ran).
    """

    value: int
    required: int | None
    reached: int
    reason: str


@dataclass(frozen=True)
class _Plan:
    """What one run does at each value, resolved from the experiment and the config."""

    values: tuple[int, ...]
    episodes: tuple[int, ...]
    max_samples: tuple[int, ...]
    samples: int
    steps: int | None
    out: Path


def _plan(study: ScalingStudy, config: ScalingConfig) -> _Plan:
    values = config.values or (study.values[:2] if config.quick else study.values)
    per_value = dict(zip(study.values, study.episodes, strict=True))
    tops = dict(zip(study.values, study.max_samples, strict=True))
    missing = [v for v in values if v not in per_value and not (config.episodes or config.quick)]
    if missing:
        raise ValueError(f"values {missing} are not in the experiment's {study.values}: pass episodes")
    if config.quick:
        return _Plan(
            tuple(values),
            (1,) * len(values),
            (_QUICK_MAX_SAMPLES,) * len(values),
            _QUICK_SAMPLES,
            _QUICK_STEPS,
            Path(config.out) / "quick",
        )
    episodes = tuple(config.episodes or per_value[v] for v in values)
    top = tuple(config.max_samples or tops.get(v, study.samples) for v in values)
    return _Plan(tuple(values), episodes, top, study.samples, None, Path(config.out))


def _slug(method: Method, samples: int | None) -> str:
    return method.slug if samples is None else f"{method.slug}-k{samples}"


def _run_row(
    experiment: Experiment,
    config: ScalingConfig,
    plan: _Plan,
    index: int,
    method: Method,
    samples: int | None,
    ladder: bool,
    progress: Callable[[str], Callable[[Iterable[int]], Iterable[int]]] | None,
    execution: Execution,
) -> ScalingRow:
    """Evaluate one (value, method, samples) into its records file and summarise it."""
    profile, study = experiment.profile, experiment.scaling
    assert study is not None
    value = plan.values[index]
    env_kwargs: dict[str, Any] = {study.env_kwarg: value}
    if plan.steps is not None:
        env_kwargs["max_episode_steps"] = plan.steps
    overrides = {**study.overrides_for(value, method.name), **config.override_map().get(method.name, {})}
    if samples is not None:
        overrides["samples"] = samples
    label = f"{study.env_kwarg}={value} {method.name}" + ("" if samples is None else f" K={samples}")
    name = _slug(method, samples) + ("-vector" if config.num_envs else "")
    path = plan.out / "records" / profile.short / f"{study.env_kwarg}={value}" / f"{name}.jsonl"
    bar = False if progress is None else progress(label)
    n = plan.episodes[index]
    if config.num_envs:
        agent, env = build_vector(method, experiment, min(config.num_envs, n), env_kwargs, overrides, config.compile)
        try:
            result = evaluate(agent, env, n, config.seed, jsonl_path=path, progress=bar)
        finally:
            env.close()
    else:
        # The registered experiment by id and plain dicts: a picklable factory, so Ray workers build the same
        # planner and env (another experiment, e.g. a test's, goes as itself: serial runs only).
        task = profile.id if experiment == experiment_for(profile) else experiment
        factory = functools.partial(
            build, method, task, env_kwargs=env_kwargs, agent_overrides=overrides, compile=config.compile
        )
        result = distributed.run(factory, n, config.seed, execution=execution, jsonl_path=path, progress=bar)
    nx = _state_dim(profile, env_kwargs, result.records[0].start)
    wall = float(sum(sum(r.agent_times) + sum(r.step_times) for r in result.records))
    return ScalingRow(value, nx, method.name, samples, ladder, result.summary, wall)


def _state_dim(profile: TaskProfile, env_kwargs: dict[str, Any], start: list[float] | None) -> int:
    """``nx`` at this value: the recorded start's length, else (records of an older version) the env's."""
    if start is not None:
        return len(start)
    env = gym.make(profile.id, **env_kwargs)
    try:
        return int(env.unwrapped.task.nx)  # type: ignore[attr-defined]
    finally:
        env.close()


def _matches(row: ScalingRow, reference: float, tolerance: float) -> bool:
    cost = row.summary.cost_safe
    return math.isfinite(cost) and cost <= (1.0 + tolerance) * reference


def _ladder(
    experiment: Experiment,
    config: ScalingConfig,
    plan: _Plan,
    index: int,
    rows: Sequence[ScalingRow],
    progress: Callable[[str], Callable[[Iterable[int]], Iterable[int]]] | None,
    execution: Execution,
) -> tuple[list[ScalingRow], ScalingValue]:
    """MPPI with ``K * factor^k`` samples from the base row until it matches GMPC or a limit stops it."""
    study = experiment.scaling
    assert study is not None
    value = plan.values[index]
    by_name = {r.method: r for r in rows}
    base = by_name["MPPI"]
    reference = by_name["GMPC"].summary.cost_safe
    k = plan.samples
    if not math.isfinite(reference):
        return [], ScalingValue(value, None, k, "no reference")
    rung, spent = base, base.wall
    new: list[ScalingRow] = []
    while not _matches(rung, reference, study.match_tolerance):
        nxt = k * study.ladder_factor
        if nxt > plan.max_samples[index]:
            return new, ScalingValue(value, None, k, "max_samples")
        if spent + rung.wall * study.ladder_factor > study.ladder_budget:
            return new, ScalingValue(value, None, k, "budget")
        rung = _run_row(experiment, config, plan, index, parse_method("MPPI"), nxt, True, progress, execution)
        new.append(rung)
        spent += rung.wall
        k = nxt
    return new, ScalingValue(value, k, k, "matched")


def run_scaling(
    task: TaskProfile | Experiment,
    config: ScalingConfig,
    progress: Callable[[str], Callable[[Iterable[int]], Iterable[int]]] | None = None,
    log: Callable[[str], None] = print,
    execution: Execution = SERIAL,
) -> tuple[list[ScalingRow], list[ScalingValue]]:
    """Run the scaling study of ``task`` as ``config`` says (see the module docstring for the contracts).

    ``task``: a registered task (its registered experiment's study) or an
    :class:`~agents.harness.experiments.Experiment` whose study to run.

    ``execution``: the one-episode-at-a-time rows serially (the default) or on Ray workers
    (:mod:`agents.harness.distributed`: the same records but for their timing fields, which
    are then measured in workers running beside each other). Not with ``config.num_envs``.

    Returns:
        ``(rows, ladders)``: every row in run order (per value: the methods, then the ladder's
        rungs) and the ladder's outcome per value.

    Raises:
        ValueError: the experiment has no scaling study, a value outside it without ``episodes``,
            an override the planner's config lacks, or ``num_envs`` with Ray workers.
        RecordsMismatchError: a records file holds another run's episodes.
    """
    experiment = task if isinstance(task, Experiment) else experiment_for(task)
    study = experiment.scaling
    if study is None:
        raise ValueError(f"task {experiment.task} has no scaling study (Experiment.scaling)")
    if config.num_envs and execution.workers:
        raise ValueError("num_envs (the vector env) and Ray workers cannot be combined: choose one")
    plan = _plan(study, config)
    methods = [parse_method(m) for m in config.methods]
    names = {m.name for m in methods}
    rows: list[ScalingRow] = []
    ladders: list[ScalingValue] = []
    for index, value in enumerate(plan.values):
        here = []
        for method in methods:
            samples = plan.samples if method.agent == "mppi" else None
            here.append(_run_row(experiment, config, plan, index, method, samples, False, progress, execution))
            log(_row_line(here[-1]))
        if config.ladder and {"GMPC", "MPPI"} <= names:
            rungs, outcome = _ladder(experiment, config, plan, index, here, progress, execution)
            for rung in rungs:
                log(_row_line(rung))
            here += rungs
        else:
            outcome = ScalingValue(value, None, plan.samples, "off")
        rows += here
        ladders.append(outcome)
    return rows, ladders


def _row_line(row: ScalingRow) -> str:
    s = row.summary
    k = "" if row.samples is None else f" K={row.samples}"
    return (
        f"{row.value:>3} {row.method}{k}: cost(safe) {s.cost_safe:.3f}, safe {s.safety_rate:.0f} %, "
        f"agent {1e3 * s.step_time_median:.1f} ms/step ({s.n_episodes} episodes, {row.wall:.0f} s)"
    )


def _progress(label: str) -> Callable[[Iterable[int]], Iterable[int]]:
    from tqdm.auto import tqdm

    def wrap(it: Iterable[int]) -> Iterable[int]:
        items = list(it)
        return tqdm(items, desc=label, total=len(items), leave=False, file=sys.stderr)

    return wrap


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The sub-command's options, one per :class:`ScalingConfig` field."""
    add_config_arguments(parser, ScalingConfig, parsers={"out": writable_folder})
    add_execution_arguments(parser)


def main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Run the study of every task ``args`` selects; write and print its tables and figure. Returns the exit status."""
    from agents.harness.figures import save

    config: ScalingConfig = config_from_args(ScalingConfig, args, parser=parser)
    execution = execution_from_args(args)
    studied = [p for p in profiles() if experiment_for(p).scaling is not None]
    tasks = [get_profile(config.env)] if config.env else studied
    if not tasks or any(experiment_for(p).scaling is None for p in tasks):
        print(
            f"error: no scaling study (Experiment.scaling) for {config.env or 'any registered task'}", file=sys.stderr
        )
        return 2
    for profile in tasks:
        study = experiment_for(profile).scaling
        assert study is not None
        try:
            rows, ladders = run_scaling(profile, config, progress=_progress, execution=execution)
        except ValueError as exc:
            if type(exc) is not ValueError:
                raise
            print(f"error: {exc}", file=sys.stderr)
            return 2
        plan = _plan(study, config)
        folder = plan.out if len(tasks) == 1 else plan.out / profile.short
        episodes = ", ".join(f"{v}: {e}" for v, e in zip(plan.values, plan.episodes, strict=True))
        steps = f"{plan.steps} steps" if plan.steps else "full length"
        where = f", on {execution.workers} Ray workers side by side" if execution.workers else ""
        header = (
            f"{profile.title}: {study.env_kwarg} swept; episodes per value ({episodes}), {steps}, seed {config.seed}, "
            f"the same starts for every method. Cost: mean over safe episodes (safe % in brackets); time: median "
            f"agent time per step ({'compiled' if config.compile else 'eager'}, 1 thread{where}), the filter's "
            "separately; "
            f"MPPI K = {plan.samples}; ladder: K x{study.ladder_factor} until within "
            f"{100 * study.match_tolerance:g} % of GMPC's cost, max K per value "
            f"({', '.join(f'{v}: {k}' for v, k in zip(plan.values, plan.max_samples, strict=True))}), "
            f"budget {study.ladder_budget:g} s per value.\n"
        )
        text = scaling_markdown(rows, ladders, study, header)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "table.md").write_text(text)
        write_scaling_csv(folder / "table.csv", rows, study)
        paths = save(scaling_figure(rows, ladders, study, plan.samples), folder / "scaling")
        print(text)
        print(f"wrote {folder / 'table.md'}, {folder / 'table.csv'}, {', '.join(map(str, paths))}")
    return 0
