#!/usr/bin/env python
"""Benchmark env steps per second: the vector env against ``SyncVectorEnv`` of single envs, same run.

For every task and batch size ``N`` it builds ``gym.make_vec(id, num_envs=N)`` both ways
(``vectorization_mode="vector_entry_point"``: :class:`safe_nav_envs.SafeNavVectorEnv`, one
task-model call per step; ``"sync"``: ``SyncVectorEnv`` of ``N`` ``gym.make`` envs, what a
user gets without it), resets both with the same seed, steps both with the same uniformly
random actions in the box (drawn before timing), with next-step autoresets, and reports env
steps per second (``N`` x steps / wall time): the median over ``repeats`` consecutive
windows of ``steps`` steps, after ``warmup`` untimed steps so that episodes end and restart
in the timed windows as they do in a long run (both envs follow the same trajectories, so
the windows hold the same work). ``all windows`` is the rate over every timed step together,
which counts the vector env's occasional batched start draws evenly. With ``--filter`` both
run behind the default CBF filter: the vector env in ``wrappers.VectorCBFSafetyFilter`` (one
batched call per step), each of ``SyncVectorEnv``'s envs in ``wrappers.CBFSafetyFilter``.
``SyncVectorEnv`` is timed up to ``sync_max_envs`` envs only (at ``N = 8192`` one of its
steps takes seconds, a reset minutes). ``--episodes 10000`` also times that many filtered
random-action episodes per task through the episode core on the vector env
(``agents.harness.episodes.evaluate`` on a vector env, ``episode_envs`` at a time).

Usage::

    python scripts/benchmark_vector_env.py                                # N = 1, 64, 1024, 8192; ~10 min
    python scripts/benchmark_vector_env.py --num-envs 1,64,1024           # the issue's comparison
    python scripts/benchmark_vector_env.py --num-envs 1,64,1024 --filter --episodes 10000
    python scripts/benchmark_vector_env.py --tasks unicycle --num-envs 1,4 --warmup 2 --steps 3 --repeats 2

One torch thread (``--threads``); the numbers depend on the machine's load, printed with them.
"""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs
from agents.harness.config_cli import parse_config, script_command
from agents.harness.episodes import evaluate
from agents.harness.experiments import comparison_tasks
from agents.planning import check_count
from agents.stress_agent import StressAgent, StressAgentConfig
from wrappers import CBFSafetyFilter, VectorCBFSafetyFilter

__all__ = ["VectorBenchConfig", "main", "measure", "run", "time_episodes"]

MODES = ("vector_entry_point", "sync")


@dataclass(frozen=True)
class VectorBenchConfig:
    """One run of the vector-env benchmark.

    Attributes:
        tasks: Task short names or ids to run (empty: every registered task).
        num_envs: The batch sizes ``N``.
        warmup: Untimed steps after the reset, before the timed windows.
        steps: Steps per timed window.
        repeats: Timed windows; the table reports their median rate.
        sync_max_envs: Largest ``N`` at which ``SyncVectorEnv`` is timed too.
        seed: Reset seed (env ``i`` gets ``seed + i``) and seed of the random actions.
        filter: Run both behind the default CBF filter (see the module docstring).
        episodes: Also time this many filtered random-action episodes per task on the vector
            env through ``evaluate`` (0: do not).
        episode_envs: ``num_envs`` of that run.
        threads: Torch threads.
        json: Also write the results to this file (empty: do not).
    """

    tasks: tuple[str, ...] = ()
    num_envs: tuple[int, ...] = (1, 64, 1024, 8192)
    warmup: int = 60
    steps: int = 20
    repeats: int = 5
    sync_max_envs: int = 1024
    seed: int = 0
    filter: bool = False
    episodes: int = 0
    episode_envs: int = 1000
    threads: int = 1
    json: str = ""

    def __post_init__(self) -> None:
        for name in ("warmup", "seed", "episodes"):
            check_count(name, getattr(self, name), 0)
        for name in ("steps", "repeats", "threads", "episode_envs"):
            check_count(name, getattr(self, name), 1)
        check_count("sync_max_envs", self.sync_max_envs, 0)
        if not self.num_envs:
            raise ValueError("num_envs must name at least one batch size")
        for n in self.num_envs:
            check_count("num_envs", n, 1)
        for task in self.tasks:
            safe_nav_envs.get_profile(task)  # raises ValueError naming the registered tasks

    def profiles(self) -> list[safe_nav_envs.TaskProfile]:
        """The selected tasks' profiles, in registration order."""
        chosen = {safe_nav_envs.get_profile(t).id for t in self.tasks}
        if not self.tasks:
            return list(comparison_tasks())
        return [p for p in safe_nav_envs.profiles() if p.id in chosen]


def measure(env_id: str, num_envs: int, mode: str, cfg: VectorBenchConfig) -> dict[str, Any]:
    """Time one vector env: steps per second per window (median, all windows), reset time, episodes ended."""
    with warnings.catch_warnings():
        # SyncVectorEnv's sub-envs come with the passive env checker, which warns about the physical action box.
        warnings.simplefilter("ignore")
        if not cfg.filter:
            env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode)
        elif mode == "sync":
            env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode, wrappers=[CBFSafetyFilter])
        else:
            env = VectorCBFSafetyFilter(gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode))
        space = env.single_action_space
        assert isinstance(space, gym.spaces.Box), f"{env_id}: a Box action space is needed, got {space}"
        rng = np.random.default_rng(cfg.seed)
        total = cfg.warmup + cfg.steps * cfg.repeats
        actions = rng.uniform(space.low, space.high, size=(total, num_envs, *space.shape)).astype(np.float32)
        t0 = time.perf_counter()
        env.reset(seed=cfg.seed)
        reset_s = time.perf_counter() - t0
        ended = 0
        for k in range(cfg.warmup):
            env.step(actions[k])
        windows = []
        for r in range(cfg.repeats):
            first = cfg.warmup + r * cfg.steps
            t0 = time.perf_counter()
            for k in range(first, first + cfg.steps):
                _, _, terminated, truncated, _ = env.step(actions[k])
                ended += int(np.sum(terminated | truncated))
            windows.append(time.perf_counter() - t0)
        env.close()
    rates = [num_envs * cfg.steps / w for w in windows]
    return {
        "steps_per_s": float(np.median(rates)),
        "steps_per_s_all": num_envs * cfg.steps * cfg.repeats / sum(windows),
        "window_rates": rates,
        "reset_s": reset_s,
        "episodes_ended": ended,
    }


def time_episodes(env_id: str, cfg: VectorBenchConfig) -> dict[str, Any]:
    """Wall time of ``cfg.episodes`` filtered random-action episodes on the vector env, and their unsafe count."""
    env = VectorCBFSafetyFilter(
        gym.make_vec(env_id, num_envs=min(cfg.episode_envs, cfg.episodes), terminate_on_collision=False)
    )
    agent = StressAgent.from_env(env, StressAgentConfig("random"))
    t0 = time.perf_counter()
    records = evaluate(agent, env, cfg.episodes, seed=cfg.seed).records
    wall = time.perf_counter() - t0
    env.close()
    return {"episodes": cfg.episodes, "wall_s": wall, "unsafe": sum(not r.safe for r in records)}


def _fmt(rate: float | None) -> str:
    return "—" if rate is None else f"{rate:,.0f}"


def _ratio(x: float) -> str:
    return f"{x:.1f}x" if x < 10 else f"{x:.0f}x"


def table(results: list[dict[str, Any]], cfg: VectorBenchConfig) -> str:
    """The markdown table of ``results`` (one row per task and ``N``)."""
    lines = [
        f"Env steps per second, median of {cfg.repeats} windows of {cfg.steps} steps after {cfg.warmup} "
        f"(all windows in brackets); random actions, next-step autoresets, "
        f"{'the default CBF filter' if cfg.filter else 'no filter'}, {cfg.threads} torch "
        f"thread(s), load average {', '.join(f'{v:.2f}' for v in os.getloadavg())}.",
        "",
        "| task | N | vector env | SyncVectorEnv | speed-up |",
        "|---|---|---|---|---|",
    ]
    for row in results:
        vec, sync = row["vector_entry_point"], row.get("sync")
        vec_cell = f"{_fmt(vec['steps_per_s'])} ({_fmt(vec['steps_per_s_all'])})"
        if sync is None:
            sync_cell, speedup = f"— (not timed above N = {cfg.sync_max_envs})", "—"
        else:
            sync_cell = f"{_fmt(sync['steps_per_s'])} ({_fmt(sync['steps_per_s_all'])})"
            speedup = (
                f"{_ratio(vec['steps_per_s'] / sync['steps_per_s'])} "
                f"({_ratio(vec['steps_per_s_all'] / sync['steps_per_s_all'])})"
            )
        lines.append(f"| {row['task']} | {row['num_envs']} | {vec_cell} | {sync_cell} | {speedup} |")
    return "\n".join(lines) + "\n"


def run(cfg: VectorBenchConfig, command: str = "") -> list[dict[str, Any]]:
    """Measure every (task, N) of ``cfg``; prints progress and the table, writes ``cfg.json`` if set."""
    torch.set_num_threads(cfg.threads)
    results = []
    for profile in cfg.profiles():
        for n in cfg.num_envs:
            row: dict[str, Any] = {"task": profile.short, "id": profile.id, "num_envs": n}
            for mode in MODES:
                if mode == "sync" and n > cfg.sync_max_envs:
                    continue
                row[mode] = measure(profile.id, n, mode, cfg)
                print(
                    f"{profile.short} N={n} {mode}: {_fmt(row[mode]['steps_per_s'])} steps/s "
                    f"(reset {row[mode]['reset_s']:.2f} s, {row[mode]['episodes_ended']} episodes ended)",
                    flush=True,
                )
            results.append(row)
    episodes = {}
    if cfg.episodes:
        for profile in cfg.profiles():
            done = episodes[profile.short] = time_episodes(profile.id, cfg)
            wall, unsafe = done["wall_s"], done["unsafe"]
            print(f"{profile.short}: {cfg.episodes} filtered random episodes in {wall:.1f} s, {unsafe} unsafe")
    text = table(results, cfg)
    print()
    print(text, end="")
    if cfg.json:
        data = {
            "config": asdict(cfg),
            "command": command,
            "load_average": list(os.getloadavg()),
            "results": results,
            "episodes": episodes,
        }
        Path(cfg.json).write_text(json.dumps(data, indent=1) + "\n")
    return results


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (2, naming the option, on a bad argument)."""
    cfg = parse_config(VectorBenchConfig, argv, doc=__doc__)
    run(cfg, script_command("scripts/benchmark_vector_env.py", argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
