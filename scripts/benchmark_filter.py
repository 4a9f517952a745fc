"""Benchmark the CBF-QP safety filter on both SafeNav tasks.

Prints, per task (and, for a task with several, per ``barrier_form`` in
``task_class.barrier_forms``, the quadrotor's ``exact``, ``paper`` and
``torque_aware``) and filter mode:

- the filter's time per call (median and p95 over many random states from the
  task's start distribution and along closed-loop rollouts, several repeats),
  beside the env's nominal-action-only step loop and the wrapped env's step
  loop measured in the same run;
- closed-loop safety rate, intervention rate and infeasibility rate with random
  and adversarial nominal actions from the env's start distribution (and the
  unfiltered safety rate for reference). For the quadrotor also with a torque
  that holds the hover attitude and random or wall-seeking thrust: the
  ``exact`` and ``paper`` walls' conditions act on the thrust only, so they
  cannot undo a nominal torque that tips the vehicle over; the
  ``torque_aware`` form adds conditions on the torque.

Every filter is the env's own (``CBFSafetyFilter(env)``: the task's barriers
and input box), as in the comparison.

Usage::

    python scripts/benchmark_filter.py                 # ~1 min on 2 cores
    python scripts/benchmark_filter.py --episodes 1000 # bigger safety run
    python scripts/benchmark_filter.py --episodes 2 --states 5 --repeats 1   # smoke run
    python scripts/benchmark_filter.py --sweep "multirobot n_robots=1,2,4,8,16" --episodes 20   # per task size
    python scripts/benchmark_filter.py --json bench.json   # also write the numbers to a JSON file

``--sweep "TASK ARG=V1,V2,..."`` times instead one task's default filter over the values of one env
argument (random nominal actions from the env's starts, ``--episodes`` per value): the build time
and the filter call's median and p95, a Markdown table. In code, the filter time of any env
arguments is ``agents.harness.stress.run_case(StressCase(task, "random-CBF", env_kwargs=...))``'s
``filter_time_median_ms`` (the one-env loop: per call).

The project's per-call targets: <= 0.3 ms for the unicycle, <= 0.5 ms for the
quadrotor with four walls. Timings use one torch thread and depend on the
machine's load. The numbers of the latest run are in ``results/DECISIONS.md``
(``filter-timing``, ``quadrotor-barrier-form``, ``quadrotor-torque-aware-walls``,
``unicycle-filter-safety``).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs
from agents.harness.episodes import evaluate
from agents.harness.experiments import comparison_tasks
from agents.harness.records import episode_seed
from agents.stress_agent import StressAgent, StressAgentConfig
from wrappers import CBFSafetyFilter, SafetyFilterConfig


def _env(env_id: str, env_kwargs: dict[str, Any], config: SafetyFilterConfig | None) -> gym.Env:
    """The comparison's env (unsafe episodes run to the end), filtered by its own task unless ``config`` is None."""
    env = gym.make(env_id, terminate_on_collision=False, **env_kwargs)
    return env if config is None else CBFSafetyFilter(env, config=config)


def rollouts(
    env_id: str,
    controller: str,
    episodes: int,
    config: SafetyFilterConfig | None,
    env_kwargs: dict[str, Any],
    seed: int = 0,
    env: gym.Env | None = None,
) -> dict[str, float]:
    """Closed-loop episodes of one stress controller through the episode core (on ``env`` if given, closed after).

    Returns:
        safety rate %, intervention and infeasibility rates % of steps, filter
        time per call (median, p95) in ms.
    """
    env = _env(env_id, env_kwargs, config) if env is None else env
    agent = StressAgent.from_env(env, StressAgentConfig(controller))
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
) -> dict[str, Any]:
    """Filter time per call at ``n`` start states (``episode_seed(1, i)``) with random inputs, beside env.step.

    Prints them and returns them: ``median_ms``, ``p95_ms``, ``repeat_medians_ms``, ``backend`` and, per
    step loop (the plain env, the filtered env), its ``median_ms`` and ``p95_ms`` per ``env.step``.
    """
    wrapped = CBFSafetyFilter(gym.make(env_id, **env_kwargs), config=config)  # the env's own filter (its barrier_form)
    env, flt = wrapped.env, wrapped.filter
    task = env.unwrapped.task  # type: ignore[attr-defined]
    xs = [env.reset(seed=episode_seed(1, i))[1]["state"] for i in range(n)]
    env.close()
    random = StressAgent(task, StressAgentConfig("random", seed=1))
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
    out: dict[str, Any] = {
        "median_ms": float(np.median(all_t)),
        "p95_ms": float(np.percentile(all_t, 95)),
        "repeat_medians_ms": [float(np.median(r)) for r in per_repeat],
        "backend": flt.backend,
        "steps": {},
    }
    # The same random controller through the plain and the filtered env (the episode core times env.step).
    episodes = max(1, n // 40)
    for name, cfg in (("env.step (nominal only)", None), ("CBFSafetyFilter env.step", config)):
        e = _env(env_id, env_kwargs, cfg)
        records = evaluate(StressAgent.from_env(e, StressAgentConfig("random", seed=1)), e, episodes, seed=1).records
        e.close()
        t = np.asarray([s for r in records for s in r.step_times]) * 1e3
        print(f"  {name}: median {np.median(t):.3f} ms, p95 {np.percentile(t, 95):.3f} ms")
        out["steps"][name] = {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95))}
    return out


def parse_sweep(text: str) -> tuple[str, str, list[Any]]:
    """``"TASK ARG=V1,V2,..."`` -> (env id, argument, JSON values); raises ``ValueError`` naming the format."""
    try:
        task, assignment = text.split()
        arg, values = assignment.split("=", 1)
        parsed = [json.loads(v) for v in values.split(",")]
    except ValueError as err:  # json.JSONDecodeError is one
        raise ValueError(f'--sweep must look like "TASK ARG=V1,V2,..." (values JSON), got {text!r}') from err
    return safe_nav_envs.get_profile(task).id, arg, parsed


def sweep(env_id: str, arg: str, values: list[Any], episodes: int) -> list[dict[str, Any]]:
    """The default filter of ``env_id`` at ``arg=value`` for each value: build s, call median / p95 ms, rates %.

    Random nominal actions from the env's starts, ``episodes`` per value (seeds ``episode_seed(0, i)``); printed as a
    Markdown table row by row and returned.
    """
    print(f"| {arg} | build s | filter call median ms | p95 ms | safe % | active % | infeasible % | episodes |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for value in values:
        start = time.perf_counter()
        env = _env(env_id, {arg: value}, SafetyFilterConfig())
        build = time.perf_counter() - start
        r = rollouts(env_id, "random", episodes, SafetyFilterConfig(), {arg: value}, env=env)
        rows.append({"value": value, "build_s": build, **r})
        print(
            f"| {value} | {build:.1f} | {r['median_ms']:.3f} | {r['p95_ms']:.3f} | {r['safe_pct']:.1f} | "
            f"{r['active_pct']:.1f} | {r['infeasible_pct']:.2f} | {episodes} |",
            flush=True,
        )
    return rows


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the benchmark ``argv`` asks for; print it, write it to ``--json`` if given, and return its numbers.

    The JSON file: ``{"config": {...}, "sweep": {"task", "arg", "episodes", "rows": [{"value", "build_s",
    "safe_pct", "active_pct", "infeasible_pct", "median_ms", "p95_ms"}, ...]}}`` with ``--sweep``, else
    ``{"config": {...}, "cases": [{"task", "env_kwargs", "mode", "sequential_order", "calls": time per call,
    "rollouts": {controller: rates and times}}, ...], "unfiltered": {task: {controller: rates}}}``.
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200, help="closed-loop episodes per configuration")
    parser.add_argument("--states", type=int, default=500, help="random states per timing repeat")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats")
    parser.add_argument("--sweep", default="", help='only time one task over one env argument: "TASK ARG=V1,V2,..."')
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results: dict[str, Any] = {"config": {"episodes": args.episodes, "states": args.states, "repeats": args.repeats}}
    if args.sweep:
        try:
            env_id, arg, values = parse_sweep(args.sweep)
        except ValueError as err:
            parser.error(str(err))
        rows = sweep(env_id, arg, values, args.episodes)
        results["sweep"] = {"task": env_id, "arg": arg, "episodes": args.episodes, "rows": rows}
        _write(args.json, results)
        return results
    cases: list[tuple[str, dict[str, Any], SafetyFilterConfig]] = []
    for profile in comparison_tasks():
        forms: tuple[str | None, ...] = profile.task_class.barrier_forms or (None,)
        for form in forms:
            kwargs = {} if form is None else {"barrier_form": form}
            cases.append((profile.id, kwargs, SafetyFilterConfig()))
            if form is not None:
                cases.append((profile.id, kwargs, SafetyFilterConfig(mode="sequential")))
            if form == "paper":
                order = SafetyFilterConfig(mode="sequential", sequential_order="nearest_first")
                cases.append((profile.id, kwargs, order))
    results["cases"], results["unfiltered"] = [], {}
    for env_id, kwargs, cfg in cases:
        label = f"{env_id} {kwargs or ''} mode={cfg.mode}" + (
            f" order={cfg.sequential_order}" if cfg.mode == "sequential" else ""
        )
        print(label)
        case: dict[str, Any] = {"task": env_id, "env_kwargs": kwargs, "mode": cfg.mode, "rollouts": {}}
        case["sequential_order"] = cfg.sequential_order if cfg.mode == "sequential" else None
        case["calls"] = time_calls(env_id, kwargs, cfg, args.states, args.repeats)
        results["cases"].append(case)
        for controller in _controllers(env_id):
            r = rollouts(env_id, controller, args.episodes, cfg, kwargs)
            case["rollouts"][controller] = r
            print(
                f"  {controller:16s} filtered: safe {r['safe_pct']:6.2f} %  active {r['active_pct']:5.1f} % of steps  "
                f"infeasible {r['infeasible_pct']:5.2f} % of steps  time/call median {r['median_ms']:.3f} ms "
                f"p95 {r['p95_ms']:.3f} ms  ({args.episodes} episodes)"
            )
    print("Unfiltered reference (same starts and controllers):")
    for profile in comparison_tasks():
        for controller in _controllers(profile.id):
            r = rollouts(profile.id, controller, args.episodes, None, {})
            results["unfiltered"].setdefault(profile.id, {})[controller] = r
            print(f"  {profile.id} {controller:16s}: safe {r['safe_pct']:6.2f} %")
    _write(args.json, results)
    return results


def _write(path: Path | None, results: dict[str, Any]) -> None:
    if path is not None:
        path.write_text(json.dumps(results, indent=1, allow_nan=True) + "\n")


def _controllers(env_id: str) -> list[str]:
    env = gym.make(env_id)
    names = list(env.unwrapped.task.stress_controllers())  # type: ignore[attr-defined]
    env.close()
    return names


if __name__ == "__main__":
    main()
