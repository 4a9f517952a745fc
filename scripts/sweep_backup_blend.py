#!/usr/bin/env python
"""Sweep the filter's backup blends (``SafetyFilterConfig.backup_blend``) over the comparison's filtered rows.

For every task and filtered method, one run per ladder on the same starts (``episode_seed(seed, i)``,
the comparison's loop, :func:`agents.harness.comparison.build` with ``filter_overrides``): the cost
over safe episodes, safety and goal counts, the mean correction ``||u - u_nom||`` per step, the
fallback steps by kind (blend, backup), the filter's median time per call, and the cost change
against the ladder ``""`` (no blends: the filter before them) paired on the episodes both kept safe
(95 % BCa bootstrap, :func:`agents.harness.statistics.paired_relative_difference`). The default
ladder was chosen on ``--seed 1000``, starts the comparison does not use (DECISIONS.md#backup-blend).

Usage::

    python scripts/sweep_backup_blend.py --seed 1000                      # ~5 min per task on 2 cores
    python scripts/sweep_backup_blend.py --tasks unicycle --methods SAC-CBF --episodes 2 --ladders ,0.5
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.harness.comparison import build
from agents.harness.config_cli import parse_config
from agents.harness.episodes import evaluate
from agents.harness.experiments import experiment_for
from agents.harness.methods import parse_method
from agents.harness.statistics import paired_relative_difference
from agents.planning import check_count
from wrappers import SafetyFilterConfig

__all__ = ["BlendSweepConfig", "ladder", "main", "run"]


def ladder(text: str) -> tuple[float, ...]:
    """A ladder written ``"0.5/0.25"`` as ``(0.5, 0.25)``; ``""`` is ``()`` (no blends).

    Raises:
        ValueError: an entry that is no number, or a ladder ``SafetyFilterConfig`` refuses (naming it).
    """
    try:
        values = tuple(float(t) for t in text.split("/")) if text.strip() else ()
    except ValueError:
        raise ValueError(f"ladders: {text!r} is not numbers separated by '/'") from None
    return SafetyFilterConfig(backup_blend=values).backup_blend


@dataclass(frozen=True)
class BlendSweepConfig:
    """One sweep.

    Attributes:
        tasks: Registered tasks' short names or ids.
        methods: Filtered methods (``-CBF`` rows) to run on each task.
        ladders: The ladders, each written ``t1/t2/...`` (:func:`ladder`); ``""`` (no blends) is the
            baseline of the paired cost change and is always run first.
        episodes: Starts per run, ``>= 1``.
        seed: The run's seed (``episode_seed(seed, i)``).
        json: Write every row to this JSON file; empty: none.
    """

    tasks: tuple[str, ...] = ("unicycle", "quadrotor")
    methods: tuple[str, ...] = ("SAC-CBF", "SAC-shielded-CBF", "PPO-CBF", "PPO-shielded-CBF", "MPPI-CBF", "GMPC-CBF")
    ladders: tuple[str, ...] = ("", "0.5", "0.5/0.25", "0.75/0.5/0.25", "0.5/0.25/0.125")
    episodes: int = 100
    seed: int = 1000
    json: str = ""

    def __post_init__(self) -> None:
        check_count("episodes", self.episodes, 1)
        check_count("seed", self.seed, 0)
        for task in self.tasks:
            experiment_for(task)  # an unknown task: a ValueError naming it
        for name in self.methods:
            if not parse_method(name).filtered:
                raise ValueError(f"methods must be filtered methods, got {name!r}")
        for text in self.ladders:
            ladder(text)

    def ordered_ladders(self) -> tuple[str, ...]:
        """``""`` first, then the other :attr:`ladders` in their order."""
        return ("", *(t for t in self.ladders if t.strip()))


def run(cfg: BlendSweepConfig) -> list[dict[str, Any]]:
    """Every (task, method, ladder) run of ``cfg``: one row each (module docstring), printed as it finishes."""
    rows: list[dict[str, Any]] = []
    for task in cfg.tasks:
        for name in cfg.methods:
            base: np.ndarray | None = None
            base_safe: np.ndarray | None = None
            for text in cfg.ordered_ladders():
                agent, env = build(parse_method(name), task, filter_overrides={"backup_blend": ladder(text)})
                try:
                    records = evaluate(agent, env, cfg.episodes, cfg.seed).records
                finally:
                    env.close()
                cost = np.array([r.cost for r in records])
                safe = np.array([r.safe for r in records], dtype=bool)
                if base is None:
                    base, base_safe = cost, safe
                both = safe & base_safe  # type: ignore[operator]
                change = paired_relative_difference(cost[both], base[both]) if both.sum() > 1 else None
                row = {
                    "task": task,
                    "method": name,
                    "ladder": text,
                    "cost_safe": float(cost[safe].mean()) if safe.any() else float("nan"),
                    "safe": int(safe.sum()),
                    "goal": int(sum(r.goal_reached for r in records)),
                    "mean_correction": float(np.mean([r.action_change / max(r.length, 1) for r in records])),
                    "blend_steps": int(sum(r.fallbacks.get("blend", 0) for r in records)),
                    "backup_steps": int(sum(r.fallbacks.get("backup", 0) for r in records)),
                    "filter_median_ms": float(np.median(np.concatenate([r.filter_times for r in records])) * 1e3),
                    "cost_change_pct": None if change is None else [change.estimate, change.low, change.high],
                }
                rows.append(row)
                print(_line(row), flush=True)
    return rows


def _line(row: dict[str, Any]) -> str:
    change = row["cost_change_pct"]
    cell = "-" if change is None else f"{change[0]:+.2f} [{change[1]:+.2f}, {change[2]:+.2f}]"
    return (
        f"| {row['task']} | {row['method']} | {row['ladder'] or '()'} | {row['cost_safe']:.4f} | {cell} | "
        f"{row['safe']} | {row['goal']} | {row['mean_correction']:.3f} | {row['blend_steps']} | "
        f"{row['backup_steps']} | {row['filter_median_ms']:.3f} |"
    )


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Run the sweep ``argv`` asks for (options from :class:`BlendSweepConfig`); print and return its rows."""
    cfg = parse_config(BlendSweepConfig, argv, doc=__doc__)
    print(
        "| task | method | ladder | cost (safe) | vs no blends % | safe | goal | mean correction | blend steps "
        "| backup steps | filter ms (median) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = run(cfg)
    if cfg.json:
        Path(cfg.json).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
