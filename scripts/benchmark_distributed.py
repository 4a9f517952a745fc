#!/usr/bin/env python
"""Benchmark the Ray engine: wall time of the same episodes serially and on K local workers, same run.

For every task and method it builds the comparison's picklable factory
(``functools.partial(agents.harness.comparison.build, method, task id, compile=...)``, the one
``safe-nav compare`` hands to :func:`agents.harness.distributed.run`) and times
``run(factory, episodes, seed, execution=Execution(workers=K))`` for ``K = 0`` (serial, no Ray)
and every ``K`` of ``workers``: the wall time a user waits for, driver build and record
collection included. Before the timed runs each mode runs once untimed (``warmup_episodes``
episodes per method: the local Ray instance starts, the workers start and compile or load
their planners; the torch compile cache on disk is warm), reported as the one-off start; the
timed runs then reuse the workers, as the methods of a comparison and the values of a sweep
do. ``repeats`` timed runs per mode, median reported, the speed-up against the serial median
of the same run. Every parallel run's records are checked against the serial run's (every
field but the timing ones): a mismatch stops the benchmark.

The work is CPU-bound and each worker runs one torch thread (``threads``), so on a machine
with ``C`` idle cores the speed-up is at most ``min(K, C)``, less Ray's start and the last
chunk's tail (``results/DECISIONS.md#ray-speed-up``).

Usage::

    python scripts/benchmark_distributed.py                                   # the default workload
    python scripts/benchmark_distributed.py --episodes 60 --workers 1,2 --repeats 3
    python scripts/benchmark_distributed.py --tasks unicycle --methods random-CBF --episodes 4 --repeats 1

The numbers depend on the machine's load, printed with them.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

import safe_nav_envs
from agents.harness import distributed
from agents.harness.comparison import build, parse_method
from agents.harness.config_cli import parse_config, script_command
from agents.harness.distributed import Execution
from agents.harness.experiments import comparison_tasks
from agents.harness.records import EpisodeRecord
from agents.planning import check_count

__all__ = ["DistributedBenchConfig", "main", "run", "table"]

_TIMING = frozenset({"agent_times", "step_times", "filter_times"})


@dataclass(frozen=True)
class DistributedBenchConfig:
    """One run of the Ray-engine benchmark.

    Attributes:
        tasks: Task short names or ids (empty: the comparison's tasks).
        methods: Comparison method names run on every task (one factory each).
        episodes: Episodes per method and task in every timed run.
        warmup_episodes: Episodes per method and task in each mode's untimed first run.
        workers: Worker counts ``K`` timed beside the serial run.
        repeats: Timed runs per mode; the table reports their median.
        chunk_size: Episodes per Ray task (``None``: the engine's rule, ``ceil(to run / 4 K)``).
        threads: Torch threads in the serial run and in each worker.
        compile: ``torch.compile`` the planners, as ``safe-nav compare`` does.
        seed: Run seed.
        json: Also write the results to this file (empty: do not).
    """

    tasks: tuple[str, ...] = ()
    methods: tuple[str, ...] = ("GMPC-CBF", "MPPI-CBF", "SAC-CBF")
    episodes: int = 60
    warmup_episodes: int = 2
    workers: tuple[int, ...] = (1, 2)
    repeats: int = 3
    chunk_size: int | None = None
    threads: int = 1
    compile: bool = True
    seed: int = 0
    json: str = ""

    def __post_init__(self) -> None:
        for name in ("episodes", "warmup_episodes", "repeats", "threads"):
            check_count(name, getattr(self, name), 1)
        check_count("seed", self.seed, 0)
        if not self.workers or not self.methods:
            raise ValueError("workers and methods must each name at least one value")
        for k in self.workers:
            check_count("workers", k, 1)
        for name in self.methods:
            parse_method(name)  # raises ValueError listing the methods
        for task in self.tasks:
            safe_nav_envs.get_profile(task)  # raises ValueError naming the registered tasks

    def profiles(self) -> list[safe_nav_envs.TaskProfile]:
        """The selected tasks' profiles (default: the comparison's)."""
        if not self.tasks:
            return list(comparison_tasks())
        return [safe_nav_envs.get_profile(t) for t in self.tasks]


def _untimed(records: Sequence[EpisodeRecord]) -> list[dict[str, Any]]:
    return [{k: v for k, v in dataclasses.asdict(r).items() if k not in _TIMING} for r in records]


def _workload(cfg: DistributedBenchConfig) -> list[tuple[str, distributed.Factory]]:
    return [
        (f"{p.short} {m}", functools.partial(build, parse_method(m), p.id, compile=cfg.compile))
        for p in cfg.profiles()
        for m in cfg.methods
    ]


def _run_all(
    work: list[tuple[str, distributed.Factory]], episodes: int, execution: Execution, seed: int
) -> tuple[float, dict[str, list[dict[str, Any]]]]:
    """Wall time of running every factory of ``work`` for ``episodes`` episodes, and the untimed records."""
    t0 = time.perf_counter()
    records = {label: _untimed(distributed.run(f, episodes, seed, execution=execution).records) for label, f in work}
    return time.perf_counter() - t0, records


def run(cfg: DistributedBenchConfig, command: str = "") -> dict[str, Any]:
    """Time every mode of ``cfg``; prints progress and the table, writes ``cfg.json`` if set.

    Raises:
        RuntimeError: a parallel run's records differ from the serial run's (a determinism bug).
    """
    torch.set_num_threads(cfg.threads)
    work = _workload(cfg)
    modes: list[dict[str, Any]] = []
    reference: dict[str, list[dict[str, Any]]] | None = None
    for k in (0, *cfg.workers):
        execution = Execution(workers=k, chunk_size=cfg.chunk_size, threads_per_worker=cfg.threads)
        start_s, _ = _run_all(work, cfg.warmup_episodes, execution, cfg.seed)
        walls = []
        for r in range(cfg.repeats):
            wall, records = _run_all(work, cfg.episodes, execution, cfg.seed)
            walls.append(wall)
            if reference is None:
                reference = records
            elif records != reference:
                bad = [label for label in records if records[label] != reference[label]]
                raise RuntimeError(f"workers={k}: records differ from the serial run's for {', '.join(bad)}")
            print(f"workers={k} run {r + 1}/{cfg.repeats}: {wall:.1f} s", flush=True)
        modes.append({"workers": k, "start_s": start_s, "walls_s": walls, "median_s": statistics.median(walls)})
    distributed.shutdown()
    result = {
        "config": asdict(cfg),
        "command": command,
        "cpus": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "runs": [label for label, _ in work],
        "modes": modes,
    }
    print()
    print(table(result), end="")
    if cfg.json:
        Path(cfg.json).write_text(json.dumps(result, indent=1) + "\n")
    return result


def table(result: dict[str, Any]) -> str:
    """The markdown table of ``result`` (one row per mode), speed-ups against the serial median."""
    cfg, modes = result["config"], result["modes"]
    serial = modes[0]["median_s"]
    lines = [
        f"{len(result['runs'])} (task, method) runs of {cfg['episodes']} episodes ({', '.join(cfg['methods'])}), "
        f"median wall time of {cfg['repeats']} runs, {cfg['threads']} torch thread(s) per process, "
        f"{result['cpus']} CPUs, load average after {', '.join(f'{v:.2f}' for v in result['load_average'])}; "
        "records of every parallel run equal the serial run's.",
        "",
        "| workers | one-off start (s) | wall (s) | runs (s) | speed-up | per worker |",
        "|---|---|---|---|---|---|",
    ]
    for m in modes:
        k, wall = m["workers"], m["median_s"]
        runs = ", ".join(f"{w:.1f}" for w in m["walls_s"])
        name = "serial (no Ray)" if k == 0 else str(k)
        per = "—" if k == 0 else f"{serial / wall / k:.2f}"
        lines.append(f"| {name} | {m['start_s']:.1f} | {wall:.1f} | {runs} | {serial / wall:.2f}x | {per} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (2, naming the option, on a bad argument)."""
    cfg = parse_config(DistributedBenchConfig, argv, doc=__doc__)
    run(cfg, script_command("scripts/benchmark_distributed.py", argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
