"""Benchmark the CBF-QP safety filter on both SafeNav tasks.

Prints, per task (and quadrotor barrier form / filter mode):

- the filter's time per call (median and p95 over many random states from the
  task's start distribution and along closed-loop rollouts, several repeats),
  beside the env's nominal-action-only step loop and the wrapped env's step
  loop measured in the same run;
- closed-loop safety rate, intervention rate and infeasibility rate with random
  and adversarial nominal actions from the env's start distribution (and the
  unfiltered safety rate for reference). For the quadrotor also with a torque
  that holds the hover attitude and random or wall-seeking thrust: the walls'
  conditions act on the thrust only, so no filter of this kind can undo a
  nominal torque that tips the vehicle over.

Usage::

    python scripts/benchmark_filter.py                 # ~1 min on 2 cores
    python scripts/benchmark_filter.py --episodes 1000 # bigger safety run

The project's per-call targets: <= 0.3 ms for the unicycle, <= 0.5 ms for the
quadrotor with four walls. Timings use one torch thread and depend on the
machine's load. The numbers of the latest run are in ``results/DECISIONS.md``
(``filter-timing``, ``quadrotor-barrier-form``, ``quadrotor-torque-aware-walls``,
``unicycle-filter-safety``).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs
from agents.harness.episodes import evaluate
from agents.harness.records import episode_seed
from agents.nominal import NominalAgent, NominalConfig
from wrappers import Barrier, CBFSafetyFilter, SafetyFilter, SafetyFilterConfig

#: ``task -> barriers``: which barriers to filter with (default: the task's own).
BarrierSet = Callable[[Any], list[Barrier]]


def task_barriers(task: Any) -> list[Barrier]:
    """The task model's own barriers (its ``barrier_form``)."""
    return task.barriers()


def torque_aware_walls(task: Any) -> list[Barrier]:
    """Quadrotor: the task's barriers plus, per wall, one of relative degree 4 in the torque ``M``.

    Built from the public task model only (``task.constraints``), with the input
    held constant over the derivatives and the condition linearised at the
    nominal input (``frozen_input=True``): an example of the generic machinery on
    barriers the task does not ship.
    """

    def wall(i: int) -> Callable[[torch.Tensor], torch.Tensor]:
        return lambda x: task.constraints(x)[..., i]

    extra = [
        Barrier(wall(i), 4, 3.0, name=f"{name}_torque", frozen_input=True)
        for i, name in enumerate(task.constraint_names)
    ]
    return task.barriers() + extra


def _env(
    env_id: str, env_kwargs: dict[str, Any], config: SafetyFilterConfig | None, barrier_set: BarrierSet
) -> gym.Env:
    """The comparison's env (unsafe episodes run to the end), filtered with ``barrier_set`` unless ``config`` is None.
    """
    env = gym.make(env_id, terminate_on_collision=False, **env_kwargs)
    if config is None:
        return env
    task = env.unwrapped.task  # type: ignore[attr-defined]
    return CBFSafetyFilter(env, f=task.f, g=task.g, barriers=barrier_set(task), config=config, state_dim=task.nx)


def rollouts(
    env_id: str,
    controller: str,
    episodes: int,
    config: SafetyFilterConfig | None,
    env_kwargs: dict[str, Any],
    seed: int = 0,
    barrier_set: BarrierSet = task_barriers,
) -> dict[str, float]:
    """Closed-loop episodes of one nominal controller through the episode core.

    Returns:
        safety rate %, intervention and infeasibility rates % of steps, filter
        time per call (median, p95) in ms.
    """
    env = _env(env_id, env_kwargs, config, barrier_set)
    agent = NominalAgent.from_env(env, NominalConfig(controller))
    records = evaluate(agent, env, episodes, seed).records
    env.close()
    steps = max(sum(r.length for r in records), 1)
    times = np.asarray([t for r in records for t in r.filter_times]) * 1e3
    times = times if times.size else np.array([math.nan])
    return {
        "safe_pct": 100.0 * float(np.mean([r.safe for r in records])),
        "active_pct": 100.0 * sum(r.interventions for r in records) / steps,
        "infeasible_pct": 100.0 * sum(r.infeasible for r in records) / steps,
        "median_ms": float(np.median(times)),
        "p95_ms": float(np.percentile(times, 95)),
    }


def time_calls(
    env_id: str,
    env_kwargs: dict[str, Any],
    config: SafetyFilterConfig,
    n: int,
    repeats: int,
    barrier_set: BarrierSet = task_barriers,
) -> None:
    """Filter time per call at ``n`` start states (``episode_seed(1, i)``) with random inputs, beside env.step."""
    env = gym.make(env_id, **env_kwargs)
    task = env.unwrapped.task  # type: ignore[attr-defined]
    flt = SafetyFilter(
        task.f, task.g, barrier_set(task), task.u_low.numpy(), task.u_high.numpy(), config, state_dim=task.nx
    )
    xs = [env.reset(seed=episode_seed(1, i))[1]["state"] for i in range(n)]
    env.close()
    random = NominalAgent(task, NominalConfig("random", seed=1))
    us = random.plan(torch.as_tensor(np.stack(xs))).numpy()
    per_repeat = []
    for _ in range(repeats):
        ts = []
        for x, u in zip(xs, us, strict=True):
            t0 = time.perf_counter()
            flt.filter(x, u)
            ts.append(time.perf_counter() - t0)
        per_repeat.append(np.asarray(ts) * 1e3)
    all_t = np.concatenate(per_repeat)
    print(
        f"  filter.filter per call: median {np.median(all_t):.3f} ms, p95 {np.percentile(all_t, 95):.3f} ms "
        f"({n} start states x {repeats} repeats; repeat medians "
        f"{', '.join(f'{np.median(r):.3f}' for r in per_repeat)}) [backend {flt.backend}]"
    )
    # The same random controller through the plain and the filtered env (the episode core times env.step).
    episodes = max(1, n // 40)
    for name, cfg in (("env.step (nominal only)", None), ("CBFSafetyFilter env.step", config)):
        e = _env(env_id, env_kwargs, cfg, barrier_set)
        records = evaluate(NominalAgent.from_env(e, NominalConfig("random", seed=1)), e, episodes, seed=1).records
        e.close()
        t = np.asarray([s for r in records for s in r.step_times]) * 1e3
        print(f"  {name}: median {np.median(t):.3f} ms, p95 {np.percentile(t, 95):.3f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200, help="closed-loop episodes per configuration")
    parser.add_argument("--states", type=int, default=500, help="random states per timing repeat")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cases: list[tuple[str, dict[str, Any], SafetyFilterConfig, BarrierSet]] = []
    for profile in safe_nav_envs.profiles():
        forms: tuple[str | None, ...] = profile.task_class.barrier_forms or (None,)
        for form in forms:
            kwargs = {} if form is None else {"barrier_form": form}
            cases.append((profile.id, kwargs, SafetyFilterConfig(), task_barriers))
            if form is not None:
                cases.append((profile.id, kwargs, SafetyFilterConfig(mode="sequential"), task_barriers))
            if form == "paper":
                order = SafetyFilterConfig(mode="sequential", sequential_order="nearest_first")
                cases.append((profile.id, kwargs, order, task_barriers))
            if form == "exact":
                cases.append((profile.id, kwargs, SafetyFilterConfig(), torque_aware_walls))
    for env_id, kwargs, cfg, barrier_set in cases:
        label = f"{env_id} {kwargs or ''} mode={cfg.mode}" + (
            f" order={cfg.sequential_order}" if cfg.mode == "sequential" else ""
        )
        if barrier_set is torque_aware_walls:
            label += " + torque-aware walls (relative degree 4 in M, user-built)"
        print(label)
        time_calls(env_id, kwargs, cfg, args.states, args.repeats, barrier_set)
        for controller in _controllers(env_id):
            r = rollouts(env_id, controller, args.episodes, cfg, kwargs, barrier_set=barrier_set)
            print(
                f"  {controller:16s} filtered: safe {r['safe_pct']:6.2f} %  active {r['active_pct']:5.1f} % of steps  "
                f"infeasible {r['infeasible_pct']:5.2f} % of steps  time/call median {r['median_ms']:.3f} ms "
                f"p95 {r['p95_ms']:.3f} ms  ({args.episodes} episodes)"
            )
    print("Unfiltered reference (same starts and controllers):")
    for profile in safe_nav_envs.profiles():
        for controller in _controllers(profile.id):
            r = rollouts(profile.id, controller, args.episodes, None, {})
            print(f"  {profile.id} {controller:16s}: safe {r['safe_pct']:6.2f} %")


def _controllers(env_id: str) -> list[str]:
    env = gym.make(env_id)
    names = list(env.unwrapped.task.nominal_inputs())  # type: ignore[attr-defined]
    env.close()
    return names


if __name__ == "__main__":
    main()
