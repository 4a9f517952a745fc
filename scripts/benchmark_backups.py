"""Benchmark several backups against one: the default filter's time per call beside the primary backup alone.

For each task with a backup-set filter, the same start states (``episode_seed(1, i)``) and the same
random inputs go through, interleaved per repeat so that both see the same machine load:

- ``primary``: the filter of the task's primary backup alone (today's filter before several
  backups: ``CBFSafetyFilter(env, backup_set=task.make_backup_spec())``);
- ``backups``: the env's default filter (every backup of ``task.backups()``, certified by any);
- ``plan``: the default filter given a 20-step plan (the random input held, then the primary
  backup's input): the gatekeeper check (``SafetyFilter.filter(x, u, plan)``);
- ``no_blend``: the default filter without backup blends (``SafetyFilterConfig(backup_blend=())``,
  the filter before them).

and, where the blends cost something, at *fallback states*: the (state, adversarial input) pairs of
closed loops behind the default filter at which it did not apply the QP's input (status
``"uncertified"`` or ``"backup"``), timed for ``backups`` and ``no_blend`` alike.

Prints medians and p95 in ms per call, and with ``--json`` the same values as JSON. The project's
per-call targets: <= 0.3 ms (unicycle), <= 0.5 ms (quadrotor). Measurements: results/DECISIONS.md#multiple-backups.

Usage::

    python scripts/benchmark_backups.py                       # ~1 min
    python scripts/benchmark_backups.py --states 20 --repeats 1 --json   # smoke run
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
from agents.harness.config_cli import parse_config
from agents.harness.experiments import comparison_tasks
from agents.harness.records import episode_seed
from agents.planning import check_count
from agents.stress_agent import StressAgent, StressAgentConfig
from wrappers import CBFSafetyFilter, SafetyFilterConfig
from wrappers.cbf.filter import SafetyFilter

__all__ = ["BackupsBenchConfig", "main"]


def _filters(env_id: str) -> tuple[dict[str, SafetyFilter], Any]:
    """The primary-alone, the default and the blend-free default filter of ``env_id``, and its task model."""
    env = gym.make(env_id)
    task = env.unwrapped.task  # type: ignore[attr-defined]
    filters = {
        "primary": CBFSafetyFilter(env, backup_set=task.make_backup_spec(), state_dim=task.nx).filter,
        "backups": CBFSafetyFilter(env).filter,
        "no_blend": CBFSafetyFilter(env, config=SafetyFilterConfig(backup_blend=())).filter,
    }
    return filters, task


def _fallback_pairs(flt: SafetyFilter, task: Any, xs: np.ndarray, steps: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """The (state, adversarial input) pairs of ``steps``-step closed loops from ``xs`` behind ``flt`` where it
    did not apply the QP's input (status ``"uncertified"`` or ``"backup"``): ``(K, nx)``, ``(K, nu)``."""
    agent = StressAgent(task, StressAgentConfig("adversarial", seed=1))
    found_x, found_u = [], []
    for x0 in xs:
        x = np.asarray(x0, dtype=np.float64)
        flt.reset_episode()
        for _ in range(steps):
            u_nom = agent.plan(torch.as_tensor(x[None])).numpy()[0]
            u, res = flt.filter(x, u_nom)
            if res.status in ("uncertified", "backup"):
                found_x.append(x.copy())
                found_u.append(u_nom)
            x = task.step(torch.as_tensor(x), torch.as_tensor(u)).numpy()
    return np.array(found_x).reshape(-1, task.nx), np.array(found_u).reshape(-1, task.nu)


def time_task(env_id: str, n: int, repeats: int) -> dict[str, dict[str, float]]:
    """Per-call times in ms (median, p95) of each filter at ``n`` start states, ``repeats`` interleaved repeats."""
    filters, task = _filters(env_id)
    env = gym.make(env_id)
    xs = np.stack([env.reset(seed=episode_seed(1, i))[1]["state"] for i in range(n)])
    env.close()
    us = StressAgent(task, StressAgentConfig("random", seed=1)).plan(torch.as_tensor(xs)).numpy()
    with torch.no_grad():
        tail = task.backup_input(torch.as_tensor(xs)).numpy()
    plans = np.concatenate([np.repeat(us[:, None], 10, 1), np.repeat(tail[:, None], 10, 1)], 1)
    times: dict[str, list[float]] = {"primary": [], "backups": [], "plan": [], "no_blend": []}
    for _ in range(repeats):
        for i in range(n):
            for name in ("primary", "backups", "plan", "no_blend"):
                flt = filters["backups" if name == "plan" else name]
                flt.reset_episode()
                t0 = time.perf_counter()
                flt.filter(xs[i], us[i], plans[i] if name == "plan" else None)
                times[name].append(time.perf_counter() - t0)
    fx, fu = _fallback_pairs(filters["backups"], task, xs[: max(1, n // 10)])
    at_fallback: dict[str, list[float]] = {"backups": [], "no_blend": []}
    for _ in range(repeats):
        for i in range(len(fx)):
            for name in ("backups", "no_blend"):
                flt = filters[name]
                flt.reset_episode()
                t0 = time.perf_counter()
                flt.filter(fx[i], fu[i])
                at_fallback[name].append(time.perf_counter() - t0)
    out = {name: _stats(t) for name, t in times.items()}
    out.update({f"{name}_at_fallback": _stats(t) for name, t in at_fallback.items()})
    out["fallback_states"] = {"count": float(len(fx))}
    return out


def _stats(t: list[float]) -> dict[str, float]:
    """Median and p95 of the times ``t`` (s) in ms (NaN for none)."""
    if not t:
        return {"median_ms": float("nan"), "p95_ms": float("nan")}
    return {"median_ms": float(np.median(t) * 1e3), "p95_ms": float(np.percentile(t, 95) * 1e3)}


@dataclass(frozen=True)
class BackupsBenchConfig:
    """One benchmark run.

    Attributes:
        states: Start states per task, ``>= 1``.
        repeats: Interleaved repeats over them, ``>= 1``.
        json: Print the results as JSON instead of the Markdown table.
    """

    states: int = 200
    repeats: int = 5
    json: bool = False

    def __post_init__(self) -> None:
        check_count("states", self.states, 1)
        check_count("repeats", self.repeats, 1)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the benchmark ``argv`` asks for (options from :class:`BackupsBenchConfig`); print and return its numbers."""
    args = parse_config(BackupsBenchConfig, argv, doc=__doc__)
    torch.set_num_threads(1)
    out: dict[str, Any] = {}
    for profile in comparison_tasks():
        task = gym.make(profile.id).unwrapped.task  # type: ignore[attr-defined]
        if task.backup_spec() is None:
            continue
        names = [b.name for b in task.backups()]
        out[profile.short] = {"backup_names": names, **time_task(profile.id, args.states, args.repeats)}
    if args.json:
        print(json.dumps(out, indent=2))
        return out
    print(
        "| task | backups | primary alone ms (median / p95) | every backup ms | with a plan ms | no blends ms "
        "| fallback states | there: every backup ms | there: no blends ms |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for short, row in out.items():
        paths = ("primary", "backups", "plan", "no_blend")
        cells = [f"{row[k]['median_ms']:.3f} / {row[k]['p95_ms']:.3f}" for k in paths]
        cells.append(str(int(row["fallback_states"]["count"])))
        at = ("backups_at_fallback", "no_blend_at_fallback")
        cells += [f"{row[k]['median_ms']:.3f} / {row[k]['p95_ms']:.3f}" for k in at]
        print(f"| {short} | {', '.join(row['backup_names'])} | " + " | ".join(cells) + " |")
    return out


if __name__ == "__main__":
    main()
