#!/usr/bin/env python
"""How much of a task's start distribution each certificate keeps: the nominal backup, the robust one per parameter.

For one task, draws ``--candidates`` candidate starts (``task.initial_candidate``, before the cut,
seeded) and reports the share certified by the default filter's backup (the nominal model), by the
robust backup at every point of a grid over the robust filter's parameter box
(``Experiment.robust_parameters``, each point a one-point box), and by the box itself (every vertex
at once: what the ``-RCBF`` filter certifies), each also as a share of the nominally certified ones.
DECISIONS.md#parameter-box quotes it.

Usage::

    python scripts/certified_fraction.py --task quadrotor
    python scripts/certified_fraction.py --task unicycle --grid 5
"""

from __future__ import annotations

import itertools
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

import safe_nav_envs
from agents.harness.config_cli import parse_config
from agents.harness.experiments import experiment_for
from agents.planning import check_count

__all__ = ["CertifiedFractionConfig", "main", "run"]


@dataclass(frozen=True)
class CertifiedFractionConfig:
    """One measurement.

    Attributes:
        task: A registered task's short name or id (it needs a robust parameter box).
        candidates: Candidate starts drawn.
        grid: Points per parameter of the grid of one-point boxes (2: the vertices; 3 adds the middles).
        seed: Seed of the candidates' generator.
        robust_gains: Replace the task's robust backup gains (``_ROBUST_BACKUP_GAINS``, the quadrotor's
            ``k_v, k_z, k_p, k_d``) for this measurement: the tuning sweep of DECISIONS.md#parameter-box;
            empty: the task's own.
        robust_steps: Replace its robust rollout length (``ROBUST_BACKUP_STEPS``); 0: the task's own.
    """

    task: str = "quadrotor"
    candidates: int = 2000
    grid: int = 3
    seed: int = 0
    robust_gains: tuple[float, ...] = ()
    robust_steps: int = 0

    def __post_init__(self) -> None:
        check_count("candidates", self.candidates, 1)
        check_count("grid", self.grid, 2)
        check_count("robust_steps", self.robust_steps, 0)
        if experiment_for(self.task).robust_parameters is None:
            raise ValueError(f"task {self.task!r} has no robust parameter box (Experiment.robust_parameters)")


def run(cfg: CertifiedFractionConfig) -> list[tuple[str, float, float]]:
    """The rows ``(certificate, share of candidates, share of the nominally certified)``, printed as a table."""
    profile = safe_nav_envs.get_profile(cfg.task)
    task: Any = profile.task_class()  # type: ignore[call-arg]  # a shipped task: every argument has a default
    if cfg.robust_gains:
        if len(cfg.robust_gains) != len(getattr(task, "_ROBUST_BACKUP_GAINS", ())):
            raise ValueError(f"robust_gains: {profile.short} takes {len(getattr(task, '_ROBUST_BACKUP_GAINS', ()))}")
        task._ROBUST_BACKUP_GAINS = tuple(cfg.robust_gains)  # type: ignore[attr-defined]
    if cfg.robust_steps:
        task.ROBUST_BACKUP_STEPS = cfg.robust_steps  # type: ignore[misc]
    box = experiment_for(profile).robust_parameters
    assert box is not None
    rng = np.random.default_rng(cfg.seed)
    x = np.stack([task.initial_candidate(rng) for _ in range(cfg.candidates)])
    nominal = task.certifier().certified(x)
    rows = [("nominal backup (the default filter)", float(nominal.mean()), 1.0)]
    axes = [np.linspace(low, high, cfg.grid) for _, low, high in box]
    for values in itertools.product(*axes):
        point = tuple((name, float(v), float(v)) for (name, _, _), v in zip(box, values, strict=True))
        ok = task.certifier(parameter_box=point).certified(x)
        label = "robust backup at " + ", ".join(f"{name} x{v:g}" for (name, _, _), v in zip(box, values, strict=True))
        rows.append((label, float(ok.mean()), float(ok[nominal].mean())))
    ok = task.certifier(parameter_box=box).certified(x)
    rows.append(("the box (every vertex: the -RCBF filter)", float(ok.mean()), float(ok[nominal].mean())))
    gains = getattr(task, "_ROBUST_BACKUP_GAINS", None)
    print(f"{profile.short}: {cfg.candidates} candidate starts (seed {cfg.seed}), box {box}, robust gains {gains}, "
          f"robust steps {task.ROBUST_BACKUP_STEPS}\n")  # fmt: skip
    print("| certificate | certified % of candidates | % of the nominally certified |")
    print("|---|---|---|")
    for label, share, of_nominal in rows:
        print(f"| {label} | {100 * share:.1f} | {100 * of_nominal:.1f} |")
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    run(parse_config(CertifiedFractionConfig, argv, doc=__doc__))
    return 0


if __name__ == "__main__":
    sys.exit(main())
