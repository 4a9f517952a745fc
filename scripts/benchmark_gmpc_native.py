"""GMPC and MPPI on the generated C kernel (``backend="native"``) against the eager torch backend, in one run.

Per task (default: the unicycle and the quadrotor), the same episodes (``episode_seed(0, i)``)
through the episode core (:func:`agents.harness.episodes.evaluate`), both backends:

- the per-step wall time of ``act`` (median, p99; the first step of the run excluded) and its
  CPU time (``time.thread_time``: what the planner computes, without the preemption by other jobs
  on a shared machine);
- the closed-loop cost (the env's own, mean over the episodes), the safety and goal rates, and the
  episodes whose actions differ between the backends by more than ``1e-6``;
- the first use: building the native planner (trace, SymPy, C compile) with an empty kernel cache
  (a fresh ``$SAFE_NAV_CACHE``) and again from the cache;
- the kernel against torch autograd on random states and plans: the largest absolute and relative
  difference of the cost and of its gradient w.r.t. the tanh variables;
- with ``--filtered``: the library's ``GMPC-CBF`` (``build(parse_method("GMPC-CBF"), task)``: the
  filter-aware penalty on the unicycle, the backup-set filter) with ``agent_overrides={"backend": ...}``,
  the planner's ``act`` time (the filter's is apart) and the closed-loop cost of both backends.

Usage::

    python scripts/benchmark_gmpc_native.py                      # 20 episodes per task and backend
    python scripts/benchmark_gmpc_native.py --episodes 2 --quick # smoke run
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs
from agents.gmpc import GMPC, GMPCConfig
from agents.harness.comparison import build
from agents.harness.config_cli import parse_config, writable_file
from agents.harness.episodes import evaluate
from agents.harness.methods import parse_method
from agents.mppi import MPPI, MPPIConfig
from agents.native_planner import build_planner_kernel
from agents.planning import check_count

__all__ = ["NativeBenchConfig", "main"]


@dataclass(frozen=True)
class NativeBenchConfig:
    """One run.

    Attributes:
        episodes: Episodes per task and backend, from the starts ``episode_seed(0, i)``; ``>= 1``.
        tasks: Short names of the tasks (registered profiles).
        quick: Leave MPPI and the cold build out (a smoke run).
        filtered: Also the library's GMPC-CBF (planner and filter), both backends.
        json: Write every number as JSON to this file (``none``: only the printed lines).
    """

    episodes: int = 20
    tasks: tuple[str, ...] = ("unicycle", "quadrotor")
    quick: bool = False
    filtered: bool = False
    json: str | None = None

    def __post_init__(self) -> None:
        check_count("episodes", self.episodes, 1)
        shorts = [p.short for p in safe_nav_envs.profiles()]
        unknown = [t for t in self.tasks if t not in shorts]
        if unknown or not self.tasks:
            raise ValueError(f"tasks must be short names of {shorts}, got {self.tasks!r}")


class _Timed:
    """Passes ``reset``/``act`` through; keeps every ``act``'s CPU time (``time.thread_time``) and action."""

    def __init__(self, planner: GMPC | MPPI) -> None:
        self.planner = planner
        self.cpu: list[float] = []
        self.actions: list[np.ndarray] = []

    def reset(self, seed: int | None = None) -> None:
        self.planner.reset(seed)

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        t0 = time.thread_time()
        action = self.planner.act(obs, info)
        self.cpu.append(time.thread_time() - t0)
        self.actions.append(np.asarray(action))
        return action


def _run(
    env_id: str,
    make: Callable[[gym.Env], GMPC | MPPI] | None,
    episodes: int,
    built: tuple[Any, gym.Env] | None = None,
) -> dict[str, Any]:
    env = gym.make(env_id) if built is None else built[1]
    if built is None:
        assert make is not None, "_run needs make or built"
        agent = _Timed(make(env))
    else:
        agent = _Timed(built[0])
    result = evaluate(agent, env, episodes, seed=0)
    env.close()
    wall = np.asarray([t for r in result.records for t in r.agent_times][1:]) * 1e3
    cpu = np.asarray(agent.cpu[1:]) * 1e3
    s = result.summary
    lengths = [r.length for r in result.records]
    return {
        "backend": str(getattr(agent.planner, "backend", "?")),
        "median_ms": float(np.median(wall)),
        "p99_ms": float(np.percentile(wall, 99)),
        "cpu_median_ms": float(np.median(cpu)),
        "cpu_p99_ms": float(np.percentile(cpu, 99)),
        "steps": int(wall.size),
        "cost_mean": float(np.mean([r.cost for r in result.records])),
        "safety_rate": s.safety_rate,
        "goal_rate": s.goal_rate,
        "_costs": [r.cost for r in result.records],
        "_actions": np.split(np.asarray(agent.actions), np.cumsum(lengths)[:-1]),
    }


def _first_use(task: Any) -> dict[str, float]:
    """Seconds to build a native GMPC with an empty kernel cache, then with the cache filled."""
    saved = os.environ.get("SAFE_NAV_CACHE")
    with tempfile.TemporaryDirectory() as cache:
        os.environ["SAFE_NAV_CACHE"] = str(Path(cache) / "kernels")
        try:
            from wrappers.cbf import compiler

            compiler._LOADED.clear()  # this process's loaded libraries: the cold build must not find them
            t0 = time.perf_counter()
            GMPC(task, GMPCConfig(backend="native"))
            cold = time.perf_counter() - t0
            compiler._LOADED.clear()
            t0 = time.perf_counter()
            GMPC(task, GMPCConfig(backend="native"))
            warm = time.perf_counter() - t0
        finally:
            if saved is None:
                os.environ.pop("SAFE_NAV_CACHE", None)
            else:
                os.environ["SAFE_NAV_CACHE"] = saved
    return {"cold_s": cold, "cached_s": warm}


def _equality(task: Any, n: int = 64) -> dict[str, float]:
    """The kernel's cost and tanh-variable gradient against torch autograd on ``n`` random states and plans."""
    agent = GMPC(task)
    kernel = build_planner_kernel(agent.cost)
    rng = np.random.default_rng(0)
    x = torch.as_tensor(np.stack([task.sample_initial_state(rng) for _ in range(n)]))
    z = 1.5 * torch.randn(n, 20 * task.nu, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    f_ref, g_ref = agent._value_and_grad(z, x)
    f, g = kernel.value_gradient(x, z, 20, "tanh")
    fa, ga = np.abs(f - f_ref.numpy()), np.abs(g - g_ref.numpy())
    return {
        "value_abs": float(fa.max()),
        "value_rel": float((fa / np.abs(f_ref.numpy())).max()),
        "grad_abs": float(ga.max()),
        "grad_rel": float(ga.max() / np.abs(g_ref.numpy()).max()),
    }


def _line(name: str, r: dict[str, Any]) -> str:
    return (
        f"  {name:<16} median {r['median_ms']:7.3f} ms  p99 {r['p99_ms']:7.3f} ms  (cpu {r['cpu_median_ms']:.3f} / "
        f"{r['cpu_p99_ms']:.3f} ms)  cost {r['cost_mean']:.4f}  safe {r['safety_rate']:.0f} %  "
        f"goal {r['goal_rate']:.0f} %  n={r['steps']}"
    )


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the comparison and print it; returns the numbers (also written to ``--json``)."""
    args = parse_config(NativeBenchConfig, argv, doc=__doc__, parsers={"json": writable_file})
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average {os.getloadavg()}")
    out: dict[str, Any] = {"episodes": args.episodes}
    for name in args.tasks:
        env_id = safe_nav_envs.get_profile(name).id
        task = gym.make(env_id).unwrapped.task  # type: ignore[attr-defined]
        print(f"{name} ({env_id})")
        res: dict[str, Any] = {"equality": _equality(task)}
        print("  kernel vs autograd: " + ", ".join(f"{k} {v:.1e}" for k, v in res["equality"].items()))
        if not args.quick:
            res["first_use"] = _first_use(task)
            print(f"  first use: {res['first_use']['cold_s']:.2f} s cold, {res['first_use']['cached_s']:.2f} s cached")
        runs: dict[str, Callable[[gym.Env], GMPC | MPPI]] = {
            "gmpc_torch": lambda e: GMPC.from_env(e, GMPCConfig(backend="torch")),
            "gmpc_native": lambda e: GMPC.from_env(e, GMPCConfig(backend="native")),
        }
        if not args.quick:
            runs["mppi_torch"] = lambda e: MPPI.from_env(e, MPPIConfig(backend="torch"))
            runs["mppi_native"] = lambda e: MPPI.from_env(e, MPPIConfig(backend="native"))
        for key, make in runs.items():
            res[key] = _run(env_id, make, args.episodes)
            print(_line(key, res[key]))
        if args.filtered:
            for backend in ("torch", "native"):
                built = build(parse_method("GMPC-CBF"), env_id, agent_overrides={"backend": backend})
                res[f"gmpc-cbf_{backend}"] = _run(env_id, None, args.episodes, built)
                print(_line(f"gmpc-cbf_{backend}", res[f"gmpc-cbf_{backend}"]))
        planners = ["gmpc"] + ([] if args.quick else ["mppi"]) + (["gmpc-cbf"] if args.filtered else [])
        for planner in planners:
            a, b = res[f"{planner}_torch"], res[f"{planner}_native"]
            differ = sum(
                x.shape != y.shape or float(np.abs(x - y).max()) > 1e-6
                for x, y in zip(a["_actions"], b["_actions"], strict=True)
            )
            paired = np.asarray(b["_costs"]) - np.asarray(a["_costs"])
            res[f"{planner}_paired"] = {
                "episodes_differing": differ,
                "cost_diff_mean": float(paired.mean()),
                "cost_diff_rel_pct": float(100 * paired.mean() / np.mean(a["_costs"])),
                "speedup_median": a["median_ms"] / b["median_ms"],
            }
            p = res[f"{planner}_paired"]
            print(
                f"  {planner}: native - torch cost {p['cost_diff_mean']:+.4f} ({p['cost_diff_rel_pct']:+.2f} %), "
                f"{differ}/{args.episodes} episodes with actions differing > 1e-6, speed-up {p['speedup_median']:.0f}x"
            )
        for r in res.values():
            if isinstance(r, dict):
                r.pop("_costs", None)
                r.pop("_actions", None)
        out[name] = res
    out["load_average_end"] = os.getloadavg()
    print(f"load average at the end {out['load_average_end']}")
    if args.json is not None:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
