"""GMPC's closed-loop optimality gap against the IPOPT anchor: single start against multi-start, paired.

Per task, in one process: the reference method (``IPOPT``, the NLP anchor,
DECISIONS.md#ipopt-baseline, or ``IPOPT-CBF``) and GMPC variants (overrides of
:class:`agents.gmpc.GMPCConfig` named in :data:`MULTI_START_VARIANTS`, plus
:attr:`GapConfig.gmpc_overrides` on every variant) over the same starts
(``episode_seed(seed, i)``, one episode after the other through
:func:`agents.harness.episodes.run_episode`, the comparison's loop and costs;
agents from :func:`agents.harness.comparison.build`). Each run is a
:class:`GapRun`, cached as JSON in :attr:`GapConfig.out` (a file already there
is read instead of rerun, so a second call reuses the IPOPT runs).

:func:`gap_report` pairs them: per run the mean cost over safe episodes, the
safe count, the median / p95 agent time per step; per GMPC variant the relative
cost change against the reference and against the single start, on the starts
both kept safe (95 % paired BCa bootstrap,
:func:`agents.harness.statistics.paired_relative_difference`), and the share of
the single start's gap to the reference the variant closes. The measurement is
DECISIONS.md#gmpc-multi-start.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.gmpc import GMPC
from agents.harness.comparison import build, parse_method
from agents.harness.episodes import run_episode
from agents.harness.experiments import experiment_for
from agents.harness.statistics import paired_relative_difference
from agents.planning import check_count

__all__ = ["MULTI_START_VARIANTS", "GapConfig", "GapRun", "gap_report", "run_gap", "run_method"]

#: The GMPC variants by name: overrides of ``GMPCConfig`` (``"single"``: the default single start).
MULTI_START_VARIANTS: dict[str, dict[str, Any]] = {
    "single": {},
    "centre": {"initial_plans": ("shifted", "centre")},
    "backup": {"initial_plans": ("shifted", "centre", "backup")},
    "backup+p2": {"initial_plans": ("shifted", "centre", "backup"), "perturbed_starts": 2},
    "p4": {"perturbed_starts": 4},
}


@dataclass(frozen=True)
class GapConfig:
    """One gap measurement.

    Attributes:
        tasks: Registered tasks' short names or ids.
        episodes: Comparison starts per task (``episode_seed(seed, i)``, ``i < episodes``).
        seed: The run's seed.
        variants: GMPC variants, names of :data:`MULTI_START_VARIANTS`; ``"single"`` is the
            baseline of the paired comparison and is always run (first).
        method: The GMPC method, ``"GMPC"`` or ``"GMPC-CBF"`` (its tuned overrides apply).
        reference: The anchor method, ``"IPOPT"`` or ``"IPOPT-CBF"`` (needs CasADi, the ``nlp``
            extra).
        gmpc_overrides: ``GMPCConfig`` fields set on every variant, ``FIELD=VALUE`` pairs
            (Python literals), e.g. ``max_iterations=40``.
        compile: ``torch.compile`` GMPC (the first solve of each batch shape compiles; its time
            counts in the per-step times).
        out: Folder of the runs' JSON files (reused: a run already there is not rerun).
    """

    tasks: tuple[str, ...] = ("unicycle", "quadrotor")
    episodes: int = 20
    seed: int = 0
    variants: tuple[str, ...] = ("single", "backup+p2")
    method: str = "GMPC"
    reference: str = "IPOPT"
    gmpc_overrides: tuple[str, ...] = ()
    compile: bool = False
    out: str = "results/gmpc_gap"

    def __post_init__(self) -> None:
        check_count("episodes", self.episodes, 1)
        check_count("seed", self.seed, 0)
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        for task in self.tasks:
            experiment_for(task)  # an unknown task: a ValueError naming it
        unknown = [v for v in self.variants if v not in MULTI_START_VARIANTS]
        if unknown or not self.variants:
            raise ValueError(f"variants must be names of {tuple(MULTI_START_VARIANTS)}, got {self.variants!r}")
        if parse_method(self.method).agent != "gmpc":
            raise ValueError(f"method must be a GMPC method, got {self.method!r}")
        if parse_method(self.reference).agent != "ipopt":
            raise ValueError(f"reference must be an IPOPT method, got {self.reference!r}")
        self.extra_overrides()  # a malformed pair: a ValueError naming it

    def extra_overrides(self) -> dict[str, Any]:
        """:attr:`gmpc_overrides` as config fields.

        Raises:
            ValueError: a pair without ``=`` or whose value is no Python literal.
        """
        import ast

        fields: dict[str, Any] = {}
        for item in self.gmpc_overrides:
            name, sep, text = item.partition("=")
            try:
                if not sep:
                    raise ValueError
                fields[name.strip()] = ast.literal_eval(text.strip())
            except (ValueError, SyntaxError):
                raise ValueError(f"gmpc_overrides: {item!r} is not FIELD=VALUE with a Python literal") from None
        return fields

    def ordered_variants(self) -> tuple[str, ...]:
        """``"single"`` first, then the other :attr:`variants` in their order."""
        return ("single", *(v for v in self.variants if v != "single"))


@dataclass(frozen=True)
class GapRun:
    """One method's closed loop on one task's starts.

    Attributes:
        task: The task's short name as given.
        method: The method's name (``"IPOPT"``, ``"GMPC"``, ...).
        variant: The GMPC variant's name (``""`` for the reference).
        overrides: The agent's config overrides (tuples as lists).
        cost: Per episode, the env's cumulative cost.
        safe: Per episode, whether it stayed safe.
        agent_ms: Per step of every episode, the agent's wall time in ms.
        start_wins: GMPC: per start name, the problems it won over all episodes; else empty.
        evaluations_per_step: GMPC: mean value-and-gradient calls per step (each one batched
            call over every start and line-search step); else NaN (and in files written before
            this field).
        goal: Per episode, whether it came within the task's goal radius at some step (empty in
            files written before this field).
    """

    task: str
    method: str
    variant: str
    overrides: dict[str, Any]
    cost: list[float]
    safe: list[bool]
    agent_ms: list[float]
    start_wins: dict[str, int]
    evaluations_per_step: float = float("nan")
    goal: list[bool] = dataclasses.field(default_factory=list)

    @property
    def mean_safe_cost(self) -> float:
        """Mean cost over the safe episodes (NaN if none)."""
        cost = np.asarray(self.cost)[np.asarray(self.safe, dtype=bool)]
        return float(cost.mean()) if cost.size else float("nan")


def run_method(
    task: str,
    method: str,
    overrides: Mapping[str, Any],
    episodes: int,
    seed: int,
    compile: bool = False,
    variant: str = "",
) -> GapRun:
    """Run ``method`` with the agent ``overrides`` on ``task``'s first ``episodes`` starts of ``seed``.

    ``variant`` only labels the run. ``GapRun.start_wins`` sums ``GMPCStats.start_wins`` over the
    episodes (the stats reset with every episode).
    """
    agent, env = build(parse_method(method), task, agent_overrides=dict(overrides), compile=compile)
    try:
        wins: dict[str, int] = {}
        evaluations = solves = 0
        cost: list[float] = []
        safe: list[bool] = []
        goal: list[bool] = []
        times: list[float] = []
        for i in range(episodes):
            record = run_episode(agent, env, i, seed)
            cost.append(float(record.cost))
            safe.append(bool(record.safe))
            goal.append(bool(record.goal_reached))
            times.extend(1e3 * t for t in record.agent_times)
            if isinstance(agent, GMPC):
                for name, n in zip(agent.start_names, agent.stats.start_wins, strict=True):
                    wins[name] = wins.get(name, 0) + n
                evaluations += agent.stats.evaluations
                solves += agent.stats.solves
    finally:
        env.close()
    plain = {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()}
    per_step = evaluations / solves if solves else float("nan")
    return GapRun(task, method, variant, plain, cost, safe, times, wins, per_step, goal)


def _cached(path: Path, make: Callable[[], GapRun]) -> GapRun:
    """The run stored at ``path``, or ``make()`` stored there."""
    if path.exists():
        return GapRun(**json.loads(path.read_text()))
    run = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(dataclasses.asdict(run)))
    return run


def run_gap(cfg: GapConfig, progress: Callable[[str], None] | None = None) -> dict[str, list[GapRun]]:
    """Every run of ``cfg``: per task, the reference first, then the GMPC variants (``"single"`` first).

    Args:
        cfg: The measurement.
        progress: Called with a line per finished run (e.g. ``print``).

    Returns:
        ``{task: [reference, single, other variants ...]}``.
    """
    out = Path(cfg.out)
    extra = cfg.extra_overrides()
    suffix = "".join(f"_{k}={v}" for k, v in sorted(extra.items()))
    runs: dict[str, list[GapRun]] = {}
    for task in cfg.tasks:
        tag = f"{task}-n{cfg.episodes}-s{cfg.seed}"
        make_ref = functools.partial(run_method, task, cfg.reference, {}, cfg.episodes, cfg.seed)
        ref = _cached(out / f"{tag}-{cfg.reference}.json", make_ref)
        runs[task] = [ref]
        if progress:
            progress(f"{task} {cfg.reference}: {_summary(ref)}")
        compiled = "-compiled" if cfg.compile else ""
        for name in cfg.ordered_variants():
            overrides = {**MULTI_START_VARIANTS[name], **extra}
            make = functools.partial(run_method, task, cfg.method, overrides, cfg.episodes, cfg.seed, cfg.compile, name)
            run = _cached(out / f"{tag}-{cfg.method}-{name}{suffix}{compiled}.json", make)
            runs[task].append(run)
            if progress:
                progress(f"{task} {cfg.method} {name}{suffix}: {_summary(run)}")
    return runs


def _summary(run: GapRun) -> str:
    safe = np.asarray(run.safe, dtype=bool)
    t = np.asarray(run.agent_ms)
    goal = f", goal {sum(run.goal)}/{len(run.goal)}" if run.goal else ""
    return (
        f"cost {run.mean_safe_cost:.4f}, safe {int(safe.sum())}/{safe.size}{goal}, "
        f"median {np.median(t):.2f} ms, p95 {np.percentile(t, 95):.2f} ms, p99 {np.percentile(t, 99):.2f} ms per step"
    )


def _paired(a: GapRun, b: GapRun) -> str:
    """``a`` against ``b`` on the starts both kept safe: relative change %, interval, count ``b`` cheaper."""
    both = np.asarray(a.safe, dtype=bool) & np.asarray(b.safe, dtype=bool)
    ca, cb = np.asarray(a.cost)[both], np.asarray(b.cost)[both]
    ci = paired_relative_difference(ca, cb)
    counts = f"{int(both.sum())} both safe, {int((cb < ca).sum())} b cheaper"
    return f"{ci.estimate:+.2f} [{ci.low:+.2f}, {ci.high:+.2f}] ({counts})"


def gap_report(runs: Mapping[str, list[GapRun]]) -> str:
    """A Markdown report of :func:`run_gap`'s runs: one table of the runs, one of the paired comparisons.

    The gap closed is ``(single - variant) / (single - reference)`` of the mean costs over the
    starts all three kept safe (in %; NaN where the single start is not dearer than the reference).
    """
    lines = [
        "| task | method | variant | cost (safe) | safe | goal | median ms | p95 ms | p99 ms | evaluations/step "
        "| start wins |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task, (ref, *variants) in runs.items():
        for run in (ref, *variants):
            t = np.asarray(run.agent_ms)
            wins = ", ".join(f"{k} {v}" for k, v in run.start_wins.items()) if len(run.start_wins) > 1 else ""
            goal = f"{sum(run.goal)}/{len(run.goal)}" if run.goal else "-"
            lines.append(
                f"| {task} | {run.method} | {run.variant or '-'} | {run.mean_safe_cost:.4f} | "
                f"{sum(run.safe)}/{len(run.safe)} | {goal} | {np.median(t):.2f} | {np.percentile(t, 95):.2f} | "
                f"{np.percentile(t, 99):.2f} | {run.evaluations_per_step:.1f} | {wins} |"
            )
    lines += [
        "",
        "| task | variant | vs reference % (b cheaper) | vs single % (b cheaper) | gap closed % (all safe) |",
        "|---|---|---|---|---|",
    ]
    for task, (ref, single, *others) in runs.items():
        for run in (single, *others):
            all_safe = np.asarray(ref.safe, bool) & np.asarray(single.safe, bool) & np.asarray(run.safe, bool)
            c_ref, c_single, c_run = (float(np.asarray(r.cost)[all_safe].mean()) for r in (ref, single, run))
            closed = 100 * (c_single - c_run) / (c_single - c_ref) if c_single > c_ref else float("nan")
            vs_single = "-" if run is single else _paired(run, single)
            lines.append(
                f"| {task} | {run.variant} | {_paired(run, ref)} | {vs_single} | {closed:.0f} ({int(all_safe.sum())}) |"
            )
    return "\n".join(lines)
