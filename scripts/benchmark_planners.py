"""Per-step solve time and closed-loop cost of the planners side by side: GMPC, GMPC-CBF, MPPI, IPOPT, pytorch_mppi.

Per task (default: the comparison's, unicycle and quadrotor), in one run, each planner drives
the episode core's closed loop (:func:`agents.harness.episodes.evaluate`) over the same starts,
``episode_seed(0, i)`` for ``i < episodes``, and the run reports per planner the median and p99
wall time of ``act`` per step (the first call, which pays any compile or cache, is reported
apart and not counted), the closed-loop cost, safety and goal rates, and the speed ratio of its
median to pytorch_mppi's and to IPOPT's (``reference median / planner median``: above 1 is faster):

- ``gmpc``, ``gmpc_cbf``, ``mppi``, ``ipopt``: the comparison's methods ``GMPC``, ``GMPC-CBF``,
  ``MPPI``, ``IPOPT``, built as ``safe-nav compare`` builds them
  (:func:`agents.harness.comparison.build`: the experiment's method overrides; ``GMPC-CBF`` runs
  behind the task's default CBF filter, whose time per step is reported beside ``act``'s); the
  planners on their default backend (the generated C kernel, DECISIONS.md#gmpc-native), with
  their torch-backend twins eager (``*_torch``, ``--no-torch`` leaves them out) and, with
  ``--compile``, ``torch.compile``'d (``*_compiled``);
- ``pytorch_mppi``: the public ``pytorch_mppi`` package on the same task model, cost, samples,
  horizon, temperature and noise as the ``mppi`` row
  (:class:`agents.harness.pytorch_mppi_baseline.PytorchMPPI`); skipped with a message when the
  package is missing (``pip install -e ".[bench]"``); ``ipopt`` likewise without CasADi;
- the paper-style baseline (eager ``torch.optim.LBFGS``, cold start, 20 iterations) on the
  first ``baseline_steps`` steps of the first start, and GMPC's speed-up over it;
- batched throughput: ``batch`` episodes of the first task planned as one batch by GMPC and
  MPPI through the episode core's batched loop.

Prints one Markdown table per task and, with ``--json FILE``, writes every number (the
tests read that file). Measurements: results/DECISIONS.md#planner-benchmark.

Usage::

    python scripts/benchmark_planners.py                        # full run, 30 starts per task
    python scripts/benchmark_planners.py --compile              # plus the torch.compile rows: 22 min at load 4-5
    python scripts/benchmark_planners.py --quick --json b.json  # smoke run, ~15 s
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs
from agents.base import Agent
from agents.gmpc import GMPC, GMPCConfig
from agents.harness.comparison import build
from agents.harness.config_cli import parse_config, script_command, writable_file
from agents.harness.episodes import evaluate
from agents.harness.experiments import comparison_tasks
from agents.harness.methods import parse_method
from agents.harness.pytorch_mppi_baseline import MISSING_MESSAGE, PytorchMPPI, pytorch_mppi_available
from agents.harness.records import episode_seed
from agents.harness.summary import summarize
from agents.mppi import MPPI
from agents.planning import check_count

__all__ = ["BASELINE", "PLANNERS", "PlannerBenchConfig", "PlannerRow", "main", "time_planner"]

#: The paper-style baseline: eager torch.optim.LBFGS, cold start, 20 iterations.
BASELINE = GMPCConfig(
    optimizer="torch", warm_start=False, max_iterations=20, history=100, tol_grad=1e-7, tol_change=1e-9
)

#: The rows a run can have, in table order; ``*_torch`` rows exist with ``--torch`` (default), ``*_compiled``
#: rows only with ``--compile``.
PLANNERS: tuple[str, ...] = ("gmpc", "gmpc_cbf", "mppi", "ipopt", "pytorch_mppi")

#: Row name -> the comparison's method it is built as (``pytorch_mppi``: the ``MPPI`` row's settings).
_METHODS: dict[str, str] = {
    "gmpc": "GMPC",
    "gmpc_cbf": "GMPC-CBF",
    "mppi": "MPPI",
    "ipopt": "IPOPT",
    "pytorch_mppi": "MPPI",
}
#: The rows ``--torch`` and ``--compile`` add torch-backend twins of.
_COMPILABLE: tuple[str, ...] = ("gmpc", "gmpc_cbf", "mppi")
#: ``--quick``: MPPI's (and so pytorch_mppi's) samples.
_QUICK_SAMPLES = 64


@dataclass(frozen=True)
class PlannerBenchConfig:
    """One benchmark run.

    Attributes:
        episodes: Closed-loop episodes per planner and task, from the starts ``episode_seed(0, i)``,
            ``i < episodes``; ``>= 1``.
        tasks: Short names of the tasks to run (empty: the comparison's tasks, unicycle and quadrotor).
        planners: The rows to run, a subset of ``gmpc, gmpc_cbf, mppi, ipopt, pytorch_mppi``; the
            speed ratios need the ``pytorch_mppi`` and ``ipopt`` rows.
        torch: Also run the torch-backend twins of the GMPC, GMPC-CBF and MPPI rows, eager
            (``gmpc_torch``, ...; the rows themselves are built as ``safe-nav compare`` builds them:
            the default backend, the generated C kernel, DECISIONS.md#gmpc-native).
        compile: Also run ``torch.compile``'d torch-backend twins of the GMPC, GMPC-CBF and MPPI rows
            (``gmpc_compiled``, ...); the first solve of each pays the compile (minutes cold).
        max_steps: Cap on every episode's steps (``none``: the task's episode length).
        baseline_steps: Steps of the paper-style baseline (eager ``torch.optim.LBFGS``, cold start, 20
            iterations) on the first start; 0 skips it.
        batch: Episodes of the first task planned as one batch by GMPC and MPPI (throughput); 0 skips it.
        quick: Smoke mode of seconds: at most 1 episode of 4 steps per planner, 64 MPPI samples, 2
            baseline steps, a batch of at most 4 episodes of 5 steps, nothing compiled.
        json: Write every number as JSON to this file (``none``: only the printed tables).
    """

    episodes: int = 30
    tasks: tuple[str, ...] = ()
    planners: tuple[str, ...] = PLANNERS
    torch: bool = True
    compile: bool = False
    max_steps: int | None = None
    baseline_steps: int = 20
    batch: int = 100
    quick: bool = False
    json: str | None = None

    def __post_init__(self) -> None:
        check_count("episodes", self.episodes, 1)
        check_count("baseline_steps", self.baseline_steps, 0)
        check_count("batch", self.batch, 0)
        if self.max_steps is not None:
            check_count("max_steps", self.max_steps, 1)
        shorts = [p.short for p in safe_nav_envs.profiles()]
        unknown = [t for t in self.tasks if t not in shorts]
        if unknown:
            raise ValueError(f"tasks must be short task names ({', '.join(shorts)}), got {', '.join(unknown)}")
        bad = [p for p in self.planners if p not in PLANNERS]
        if bad or not self.planners or len(set(self.planners)) != len(self.planners):
            raise ValueError(f"planners must be distinct names of {', '.join(PLANNERS)}, got {self.planners!r}")

    def effective(self) -> PlannerBenchConfig:
        """The settings a run uses: ``quick``'s caps applied (``torch`` and ``compile`` off), else ``self``."""
        if not self.quick:
            return self
        return replace(
            self,
            episodes=1,
            max_steps=min(self.max_steps or 4, 4),
            baseline_steps=min(self.baseline_steps, 2),
            batch=min(self.batch, 4),
            torch=False,
            compile=False,
        )


@dataclass(frozen=True)
class PlannerRow:
    """One planner on one task: its per-step times and closed-loop outcome.

    Attributes:
        name: The row name (``"gmpc"``, ``"gmpc_torch"``, ``"gmpc_cbf_compiled"``, ``"pytorch_mppi"``, ...).
        method: The comparison method it is built as (``"GMPC-CBF"``; ``pytorch_mppi``: ``"MPPI"``, whose
            settings it copies).
        compiled: Whether its solver is ``torch.compile``'d.
        backend: The planner's backend in use (``"native"``, ``"torch"``; ``None`` for IPOPT and pytorch_mppi).
        median_ms: Median wall time of ``act`` per step in ms, the first call left out.
        p99_ms: 99th percentile of the same, in ms.
        first_ms: Wall time of the first ``act`` call (compile, caches), in ms.
        steps: Number of timed steps.
        filter_median_ms: Median time of the CBF filter per step in ms (filtered rows; else ``None``).
        filter_p99_ms: Its 99th percentile in ms (``None`` unfiltered).
        cost_all: Mean closed-loop cost over all episodes.
        cost_safe: Mean cost over the safe episodes (NaN if none was).
        safety_rate: Percentage of safe episodes.
        goal_rate: Percentage of episodes that reached the goal.
        costs: Every episode's cost, in episode order (paired across rows: the same starts).
        safe: Every episode's safety.
        interventions: Filter interventions over all episodes (0 unfiltered).
        ratio_to_pytorch_mppi: ``pytorch_mppi median / this median`` (above 1: faster), ``None`` without that row.
        ratio_to_ipopt: ``IPOPT median / this median``, ``None`` without that row.
    """

    name: str
    method: str
    compiled: bool
    median_ms: float
    p99_ms: float
    first_ms: float
    steps: int
    filter_median_ms: float | None
    filter_p99_ms: float | None
    cost_all: float
    cost_safe: float
    safety_rate: float
    goal_rate: float
    costs: list[float]
    safe: list[bool]
    interventions: int
    ratio_to_pytorch_mppi: float | None = None
    ratio_to_ipopt: float | None = None
    backend: str | None = None


def time_planner(
    name: str, method: str, agent: Agent, env: gym.Env, episodes: int, compiled: bool = False
) -> PlannerRow:
    """Run ``agent`` in closed loop on ``env`` over the episodes ``0 .. episodes - 1`` (run seed 0) and time it.

    The first ``act`` call of the run is ``first_ms`` and left out of the statistics (with a single
    step, it is the only sample). The env is closed afterwards.
    """
    records = evaluate(agent, env, episodes, seed=0).records
    env.close()
    times = np.asarray([t for r in records for t in r.agent_times]) * 1e3
    timed = times[1:] if times.size > 1 else times
    filters = np.asarray([t for r in records for t in r.filter_times]) * 1e3
    s = summarize(records)
    backend = getattr(agent, "backend", None)
    return PlannerRow(
        backend=backend if isinstance(backend, str) else None,
        name=name,
        method=method,
        compiled=compiled,
        median_ms=float(np.median(timed)),
        p99_ms=float(np.percentile(timed, 99)),
        first_ms=float(times[0]),
        steps=int(timed.size),
        filter_median_ms=float(np.median(filters)) if filters.size else None,
        filter_p99_ms=float(np.percentile(filters, 99)) if filters.size else None,
        cost_all=s.cost_all,
        cost_safe=s.cost_safe,
        safety_rate=s.safety_rate,
        goal_rate=s.goal_rate,
        costs=[r.cost for r in records],
        safe=[r.safe for r in records],
        interventions=sum(r.interventions for r in records),
    )


def _with_ratios(rows: Mapping[str, PlannerRow]) -> dict[str, PlannerRow]:
    """``rows`` with each speed ratio filled from the same run's ``pytorch_mppi`` and ``ipopt`` rows."""
    ref = {key: rows[key].median_ms if key in rows else None for key in ("pytorch_mppi", "ipopt")}

    def ratio(key: str, row: PlannerRow) -> float | None:
        median = ref[key]
        return None if median is None else median / row.median_ms

    return {
        n: replace(r, ratio_to_pytorch_mppi=ratio("pytorch_mppi", r), ratio_to_ipopt=ratio("ipopt", r))
        for n, r in rows.items()
    }


def _build_row(
    row: str, task: str, cfg: PlannerBenchConfig, variant: str
) -> tuple[str, Callable[[], tuple[Agent, gym.Env]]]:
    """The method of ``row`` and a maker of its agent and env on ``task`` (the comparison's build).

    ``variant``: ``""`` (as the comparison builds it), ``"torch"`` (the torch backend, eager) or
    ``"compiled"`` (the torch backend, ``torch.compile``'d).
    """
    method = parse_method(_METHODS[row])
    env_kwargs = {} if cfg.max_steps is None else {"max_episode_steps": cfg.max_steps}
    overrides: dict[str, Any] = {"samples": _QUICK_SAMPLES} if cfg.quick and method.agent == "mppi" else {}
    if variant:
        overrides["backend"] = "torch"
    compiled = variant == "compiled"

    def make() -> tuple[Agent, gym.Env]:
        agent, env = build(method, task, env_kwargs=env_kwargs, agent_overrides=overrides, compile=compiled)
        if row != "pytorch_mppi":
            return agent, env
        assert isinstance(agent, MPPI)
        return PytorchMPPI(env.unwrapped.task, agent.config, agent.cost), env  # type: ignore[attr-defined]

    return method.name, make


def _skip_reason(row: str) -> str | None:
    """Why ``row`` cannot run in this environment (a missing optional package), else ``None``."""
    if row == "pytorch_mppi" and not pytorch_mppi_available():
        return MISSING_MESSAGE
    if row == "ipopt":
        try:
            import casadi  # noqa: F401
        except ImportError:
            return "casadi is not installed (pip install -e '.[nlp]'): the IPOPT row is skipped"
    return None


def _task_rows(task: str, cfg: PlannerBenchConfig) -> tuple[dict[str, PlannerRow], dict[str, str]]:
    """Every requested row of ``task``: ``(rows by name, skipped row -> reason)``."""
    rows: dict[str, PlannerRow] = {}
    skipped: dict[str, str] = {}
    wanted = [(p, "") for p in cfg.planners]
    for flag, variant in ((cfg.torch, "torch"), (cfg.compile, "compiled")):
        if flag:
            wanted += [(p, variant) for p in cfg.planners if p in _COMPILABLE]
    for row, variant in wanted:
        name = row + (f"_{variant}" if variant else "")
        reason = _skip_reason(row)
        if reason is not None:
            skipped[name] = reason
            print(f"  {name}: skipped, {reason}", flush=True)
            continue
        method, make = _build_row(row, task, cfg, variant)
        agent, env = make()
        rows[name] = time_planner(name, method, agent, env, cfg.episodes, variant == "compiled")
        print(f"  {name}: {rows[name].median_ms:.2f} ms median, cost {rows[name].cost_all:.4f}", flush=True)
    return _with_ratios(rows), skipped


def _baseline(task: str, cfg: PlannerBenchConfig, gmpc: PlannerRow | None) -> dict[str, Any] | None:
    """The paper-style baseline on ``cfg.baseline_steps`` steps of the first start, and GMPC's speed-up over it."""
    if cfg.baseline_steps == 0:
        return None
    env = gym.make(safe_nav_envs.get_profile(task).id, max_episode_steps=cfg.baseline_steps + 1)
    row = time_planner("baseline", "GMPC", GMPC.from_env(env, BASELINE), env, 1)
    out: dict[str, Any] = asdict(row)
    out["gmpc_speedup"] = None if gmpc is None else row.median_ms / gmpc.median_ms
    return out


def _batched(task: str, cfg: PlannerBenchConfig) -> dict[str, Any] | None:
    """``cfg.batch`` episodes of ``task`` as one batch, GMPC and MPPI: wall time, safety, cost (warm-up solve apart)."""
    if cfg.batch == 0:
        return None
    env_id = safe_nav_envs.get_profile(task).id
    steps = 5 if cfg.quick else None
    env = gym.make(env_id)
    x = torch.as_tensor(np.stack([env.reset(seed=episode_seed(0, i))[1]["state"] for i in range(cfg.batch)]))
    task_model = env.unwrapped.task  # type: ignore[attr-defined]
    env.close()
    mppi = MPPI(task_model).config
    mppi = replace(mppi, compile=cfg.compile, samples=_QUICK_SAMPLES if cfg.quick else mppi.samples)

    def make_env() -> gym.Env:
        if steps is None:
            return gym.make(env_id, terminate_on_collision=False)
        return gym.make(env_id, terminate_on_collision=False, max_episode_steps=steps)

    out: dict[str, Any] = {"task": task, "episodes": cfg.batch, "steps": steps}
    planners: dict[str, GMPC | MPPI] = {
        "gmpc": GMPC(task_model, GMPCConfig(compile=cfg.compile)),
        "mppi": MPPI(task_model, mppi),
    }
    for name, planner in planners.items():
        t0 = time.perf_counter()
        planner.plan(x)  # the first batched solve (compiles it when compiled)
        warmup = time.perf_counter() - t0
        t0 = time.perf_counter()
        s = evaluate(planner, make_env, cfg.batch, seed=0, batch_size=cfg.batch).summary
        wall = time.perf_counter() - t0
        out[name] = {"wall_s": wall, "warmup_s": warmup, "safety_rate": s.safety_rate, "cost_all": s.cost_all}
    return out


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None or not np.isfinite(value) else format(value, spec)


def _table(task: str, rows: Mapping[str, PlannerRow], skipped: Mapping[str, str]) -> str:
    """The Markdown table of one task's rows."""
    lines = [
        f"### {task}",
        "",
        "| planner | backend | act median ms | act p99 ms | filter median ms | cost (all) | cost (safe) | safe % "
        "| goal % | speed vs pytorch_mppi | speed vs IPOPT | steps |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows.values():
        cells = [
            r.name,
            (r.backend or "-") + (", compiled" if r.compiled else ""),
            _fmt(r.median_ms, ".2f"),
            _fmt(r.p99_ms, ".2f"),
            _fmt(r.filter_median_ms, ".2f"),
            _fmt(r.cost_all, ".4f"),
            _fmt(r.cost_safe, ".4f"),
            _fmt(r.safety_rate, ".0f"),
            _fmt(r.goal_rate, ".0f"),
            _fmt(r.ratio_to_pytorch_mppi, ".2f") + ("x" if r.ratio_to_pytorch_mppi is not None else ""),
            _fmt(r.ratio_to_ipopt, ".2f") + ("x" if r.ratio_to_ipopt is not None else ""),
            str(r.steps),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [f"| {name} | skipped: {reason} |" + " |" * 10 for name, reason in skipped.items()]
    return "\n".join(lines)


def _versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"torch": torch.__version__}
    for package in ("pytorch_mppi", "casadi"):
        try:
            out[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            out[package] = None
    return out


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the benchmark ``argv`` asks for (options from :class:`PlannerBenchConfig`); print and return its numbers.

    Returns:
        ``{"config", "command", "versions", "threads", "load_average": {"start", "end"}, "tasks":
        {task: {"rows": {name: PlannerRow fields}, "skipped": {name: reason}, "baseline": ... | None}},
        "batched": ... | None}``, also written to ``--json`` if given.
    """
    asked = parse_config(PlannerBenchConfig, argv, doc=__doc__, parsers={"json": writable_file})
    cfg = asked.effective()
    tasks = list(cfg.tasks) or [p.short for p in comparison_tasks()]
    out: dict[str, Any] = {
        "config": asdict(cfg),
        "command": script_command("scripts/benchmark_planners.py", argv),
        "versions": _versions(),
        "threads": torch.get_num_threads(),
        "load_average": {"start": list(os.getloadavg())},
        "tasks": {},
    }
    print(f"{out['command']}\nversions {out['versions']}, load average {out['load_average']['start']}", flush=True)
    for task in tasks:
        print(f"{task}:", flush=True)
        rows, skipped = _task_rows(task, cfg)
        baseline = _baseline(task, cfg, rows.get("gmpc"))
        out["tasks"][task] = {
            "rows": {n: asdict(r) for n, r in rows.items()},
            "skipped": dict(skipped),
            "baseline": baseline,
        }
        print(_table(task, rows, skipped), flush=True)
        if baseline is not None:
            speedup = _fmt(baseline["gmpc_speedup"], ".1f")
            print(f"paper-style baseline: {baseline['median_ms']:.2f} ms median, GMPC speed-up {speedup}x\n")
    out["batched"] = _batched(tasks[0], cfg)
    if out["batched"] is not None:
        b = out["batched"]
        for name in ("gmpc", "mppi"):
            print(
                f"batched {b['task']}, {b['episodes']} episodes: {name} {b[name]['wall_s']:.2f} s "
                f"(first batched solve {b[name]['warmup_s']:.2f} s apart), safe {b[name]['safety_rate']:.0f} %, "
                f"cost {b[name]['cost_all']:.4f}"
            )
    out["load_average"]["end"] = list(os.getloadavg())
    print(f"load average at the end: {out['load_average']['end']}")
    if cfg.json is not None:
        Path(cfg.json).write_text(json.dumps(out, indent=2, default=_json_default))
    return out


def _json_default(value: object) -> str:
    """A value JSON has no type for (a dtype) as its ``str``."""
    return str(value)


if __name__ == "__main__":
    main()
