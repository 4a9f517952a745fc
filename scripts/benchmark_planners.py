"""Per-step solve time of GMPC and MPPI against the paper-style baseline, and batched throughput.

Per registered task, in one run:

- GMPC as configured (batched L-BFGS, warm start, ``torch.compile`` unless
  ``--no-compile``): median / p95 wall time of ``act`` per control step over
  closed-loop episodes, and value-and-gradient evaluations per step;
- the paper-style baseline measured beside it: eager torch,
  ``torch.optim.LBFGS`` (strong Wolfe line search, history 100, torch's default
  tolerances), cold start every step, 20 iterations; and the speed-up ratio of
  the medians;
- MPPI with 1024 samples (compiled like GMPC, and eager);
- batched throughput: 100 episodes of the first task planned as one batch (GMPC
  and MPPI) through the episode core's batched loop, wall time of the whole closed loop.

Every loop is the episode core's (:mod:`agents.harness.episodes`): the same
starts (``episode_seed(0, i)``) and costs as ``safe-nav compare``.

The first solve of each compiled shape pays the compile; it is reported
separately and excluded from the per-step statistics.

Usage::

    python scripts/benchmark_planners.py            # full run, a few minutes on 2 cores
    python scripts/benchmark_planners.py --quick    # smoke run, eager, a few seconds
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs
from agents.gmpc import GMPC, GMPCConfig
from agents.harness.episodes import evaluate
from agents.harness.experiments import comparison_tasks
from agents.harness.records import episode_seed
from agents.mppi import MPPI, MPPIConfig

__all__ = ["BASELINE", "StepTiming", "batched_episodes", "main", "time_agent"]

#: The paper-style baseline: eager torch.optim.LBFGS, cold start, 20 iterations.
BASELINE = GMPCConfig(
    optimizer="torch", warm_start=False, max_iterations=20, history=100, tol_grad=1e-7, tol_change=1e-9
)


@dataclass
class StepTiming:
    """Per-step statistics of one planner on one task.

    Attributes:
        median_ms: Median wall time of ``act`` in ms.
        p95_ms: 95th percentile in ms.
        evaluations: Mean value(-and-gradient) evaluations per step.
        steps: Number of timed steps.
        first_ms: Wall time of the first (untimed) step, which includes any compile.
    """

    median_ms: float
    p95_ms: float
    evaluations: float
    steps: int
    first_ms: float


class _CountingPlanner:
    """Passes ``act`` through and keeps each call's ``stats.last_evaluations`` (the stats reset every episode)."""

    def __init__(self, planner: GMPC | MPPI) -> None:
        self.planner = planner
        self.config = planner.config
        self.evaluations: list[int] = []

    def reset(self, seed: int | None = None) -> None:
        self.planner.reset(seed)

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        action = self.planner.act(obs, info)
        self.evaluations.append(self.planner.stats.last_evaluations)
        return action


def _make_env(env_id: str, max_steps: int | None) -> gym.Env:
    return gym.make(env_id) if max_steps is None else gym.make(env_id, max_episode_steps=max_steps)


def time_agent(
    env_id: str, make_agent: Callable[[gym.Env], GMPC | MPPI], episodes: int, max_steps: int | None = None
) -> StepTiming:
    """Time ``agent.act`` in closed loop over the episode core's first ``episodes`` episodes (seed 0).

    The very first call (compile, caches) is reported as ``first_ms`` and not
    counted in the statistics. ``max_steps`` shortens the episodes (smoke runs).
    """
    env = _make_env(env_id, max_steps)
    agent = _CountingPlanner(make_agent(env))
    records = evaluate(agent, env, episodes, seed=0).records
    env.close()
    times = [t for r in records for t in r.agent_times]
    arr = np.asarray(times[1:]) * 1e3
    evals = agent.evaluations[1:]
    return StepTiming(
        float(np.median(arr)), float(np.percentile(arr, 95)), float(np.mean(evals)), arr.size, times[0] * 1e3
    )


def batched_episodes(
    env_id: str, planner: GMPC | MPPI, n: int, max_steps: int | None = None
) -> tuple[float, float, float]:
    """Run ``n`` episodes of ``env_id`` as one batch through the episode core's batched loop.

    Returns ``(wall seconds, safety rate, mean cost over all episodes)``; the env
    runs unsafe episodes to the end (``terminate_on_collision=False``).
    """

    def make_env() -> gym.Env:
        return gym.make(
            env_id, terminate_on_collision=False, **({} if max_steps is None else {"max_episode_steps": max_steps})
        )

    t0 = time.perf_counter()
    result = evaluate(planner, make_env, n, seed=0, batch_size=n)
    wall = time.perf_counter() - t0
    s = result.summary
    return wall, s.safety_rate / 100.0, s.cost_all


def _warm_up(env_id: str, planner: GMPC | MPPI, n: int) -> float:
    """Wall time of a first batched solve at the batch size of :func:`batched_episodes` (compiles it)."""
    env = gym.make(env_id)
    x = torch.as_tensor(np.stack([env.reset(seed=episode_seed(0, i))[1]["state"] for i in range(n)]))
    env.close()
    t0 = time.perf_counter()
    planner.plan(x)
    return time.perf_counter() - t0


def _row(name: str, t: StepTiming) -> str:
    return (
        f"  {name:<28} median {t.median_ms:8.2f} ms   p95 {t.p95_ms:8.2f} ms   evals/step {t.evaluations:5.1f}"
        f"   (n={t.steps}, first {t.first_ms:.0f} ms)"
    )


def main(argv: list[str] | None = None) -> dict[str, object]:
    """Run the benchmark and print it; returns the numbers (also written to ``--json``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: eager, few steps, small batch")
    parser.add_argument(
        "--compile",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="compile GMPC (default: on; off with --quick)",
    )
    parser.add_argument("--episodes", type=int, default=None, help="timed episodes per planner and task")
    parser.add_argument("--batch", type=int, default=None, help="episodes in the batched throughput run (default 100)")
    shorts = [p.short for p in safe_nav_envs.profiles()]
    default = [p.short for p in comparison_tasks()]
    parser.add_argument(
        "--tasks", nargs="+", choices=shorts, default=default, help="short task names (default: the comparison's)"
    )
    parser.add_argument("--json", type=Path, default=None, help="write the numbers here")
    args = parser.parse_args(argv)
    compile_ = (not args.quick) if args.compile is None else args.compile
    episodes = args.episodes or (1 if args.quick else 5)
    steps = 4 if args.quick else None
    baseline_steps = 2 if args.quick else 20
    batch = args.batch or (4 if args.quick else 100)
    batch_steps = 5 if args.quick else None

    gmpc_cfg = GMPCConfig(compile=compile_)
    mppi_eager = MPPIConfig(samples=64) if args.quick else MPPIConfig()
    mppi_cfg = replace(mppi_eager, compile=compile_)
    threads = torch.get_num_threads()
    print(f"torch {torch.__version__}, {threads} threads, GMPC compile={compile_}, MPPI K={mppi_cfg.samples}")
    results: dict[str, object] = {"compile": compile_, "quick": args.quick}
    for name in args.tasks:
        env_id = safe_nav_envs.get_profile(name).id
        print(f"{name} ({env_id})")
        g = time_agent(env_id, lambda e: GMPC.from_env(e, gmpc_cfg), episodes, steps)
        print(_row("GMPC", g))
        b = time_agent(env_id, lambda e: GMPC.from_env(e, BASELINE), 1, baseline_steps + 1)
        print(_row("baseline (paper-style)", b))
        speedup = b.median_ms / g.median_ms
        print(f"  speed-up GMPC vs baseline    {speedup:.1f}x")
        m = time_agent(env_id, lambda e: MPPI.from_env(e, mppi_cfg), episodes, steps)
        print(_row(f"MPPI K={mppi_cfg.samples}" + (" compiled" if compile_ else ""), m))
        task_results: dict[str, object] = {
            "gmpc": asdict(g),
            "baseline": asdict(b),
            "speedup": speedup,
            "mppi": asdict(m),
        }
        if compile_:
            me = time_agent(env_id, lambda e: MPPI.from_env(e, mppi_eager), episodes, steps)
            print(_row(f"MPPI K={mppi_eager.samples} eager", me))
            task_results["mppi_eager"] = asdict(me)
        results[name] = task_results

    env_id = safe_nav_envs.get_profile(args.tasks[0]).id
    gmpc = GMPC.from_env(gym.make(env_id), gmpc_cfg)
    warmup = _warm_up(env_id, gmpc, batch)
    wall, safe, cost = batched_episodes(env_id, gmpc, batch, batch_steps)
    what = f"{batch} episodes" + (f", {batch_steps} steps only" if batch_steps else "")
    print(f"batched {args.tasks[0]}, {what} (first batched GMPC solve incl. compile: {warmup:.1f} s, not counted)")
    print(f"  GMPC  {wall:6.2f} s  ({batch / wall:6.1f} episodes/s)  safe {safe:.0%}  cost {cost:.3f}")
    mppi = MPPI.from_env(gym.make(env_id), mppi_cfg)
    mwarmup = _warm_up(env_id, mppi, batch)
    mwall, msafe, mcost = batched_episodes(env_id, mppi, batch, batch_steps)
    print(f"  MPPI  {mwall:6.2f} s  ({batch / mwall:6.1f} episodes/s)  safe {msafe:.0%}  cost {mcost:.3f}")
    results["batched"] = {
        "episodes": batch,
        "gmpc_s": wall,
        "gmpc_safe": safe,
        "gmpc_cost": cost,
        "gmpc_warmup_s": warmup,
        "mppi_s": mwall,
        "mppi_warmup_s": mwarmup,
        "mppi_safe": msafe,
        "mppi_cost": mcost,
    }
    results["configs"] = {"gmpc": _cfg(gmpc_cfg), "baseline": _cfg(BASELINE), "mppi": _cfg(mppi_cfg)}
    results["load_average"] = os.getloadavg()
    print(f"load average (1, 5, 15 min): {results['load_average']}")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return results


def _cfg(cfg: GMPCConfig | MPPIConfig) -> dict[str, object]:
    return {k: str(v) if isinstance(v, torch.dtype) else v for k, v in asdict(replace(cfg)).items()}


if __name__ == "__main__":
    main()
