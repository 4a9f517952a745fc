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

import safe_nav_envs  # noqa: F401 - registers the env ids
from wrappers import Barrier, CBFSafetyFilter, SafetyFilter, SafetyFilterConfig

Policy = Callable[[Any, np.ndarray, np.random.Generator], np.ndarray]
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


def random_policy(task: Any, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Uniform in the input box."""
    del x
    return rng.uniform(task.u_low.numpy(), task.u_high.numpy())


def _attitude_torque(task: Any, x: np.ndarray, target: float) -> float:
    """A saturated PD torque that turns the thrust direction ``theta`` to ``target``."""
    err = math.remainder(target - x[2], 2 * math.pi)
    # J theta_dd = -M: a positive angular acceleration needs a negative torque.
    lo, hi = task.u_low.tolist(), task.u_high.tolist()
    return min(max(-task.inertia * (40.0 * err - 10.0 * x[5]), lo[1]), hi[1])


def adversarial_policy(task: Any, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Drive straight at the nearest obstacle/wall with full authority.

    Unicycle: full turn rate towards the obstacle centre. Quadrotor: full thrust
    with the thrust direction turned at the nearest wall.
    """
    del rng
    lo, hi = task.u_low.tolist(), task.u_high.tolist()
    if task.nu == 1:
        c = task.obstacle_center.tolist()
        err = math.remainder(math.atan2(c[1] - x[1], c[0] - x[0]) - x[2], 2 * math.pi)
        return np.array([hi[0] if err > 0 else lo[0]])
    walls = task.constraints(torch.as_tensor(x)).numpy()  # ceiling, floor, right, left
    target = (math.pi / 2, -math.pi / 2, 0.0, math.pi)[int(np.argmin(walls))]
    return np.array([hi[0], _attitude_torque(task, x, target)])


def hold_random_thrust_policy(task: Any, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Quadrotor only: uniformly random thrust, torque holding the hover attitude ``theta = pi/2``."""
    return np.array([rng.uniform(0.0, task.u_high.tolist()[0]), _attitude_torque(task, x, math.pi / 2)])


def hold_adversarial_thrust_policy(task: Any, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Quadrotor only: thrust that pushes at the nearest wall (0 above the floor, full otherwise), tilted 0.3 rad
    towards a side wall when that is the nearest."""
    del rng
    nearest = int(np.argmin(task.constraints(torch.as_tensor(x)).numpy()))
    target = math.pi / 2 + {2: -0.3, 3: 0.3}.get(nearest, 0.0)
    thrust = 0.0 if nearest == 1 else task.u_high.tolist()[0]
    return np.array([thrust, _attitude_torque(task, x, target)])


POLICIES: dict[str, Policy] = {"random": random_policy, "adversarial": adversarial_policy}
QUAD_POLICIES: dict[str, Policy] = {
    **POLICIES,
    "hold+random F": hold_random_thrust_policy,
    "hold+advers. F": hold_adversarial_thrust_policy,
}


def rollouts(
    env_id: str,
    policy: Policy,
    episodes: int,
    config: SafetyFilterConfig | None,
    env_kwargs: dict[str, Any],
    seed: int = 0,
    barrier_set: BarrierSet = task_barriers,
) -> dict[str, float]:
    """Closed-loop episodes through the task model (batched dynamics, per-state filter).

    Returns:
        safety rate %, intervention and infeasibility rates % of steps, filter
        time per call (median, p95) in ms.
    """
    env = gym.make(env_id, **env_kwargs)
    task = env.unwrapped.task
    steps = env.spec.max_episode_steps
    env.close()
    rng = np.random.default_rng(seed)
    x = np.stack([task.sample_initial_state(rng) for _ in range(episodes)])
    flt = (
        None
        if config is None
        else SafetyFilter(
            task.f, task.g, barrier_set(task), task.u_low.numpy(), task.u_high.numpy(), config, state_dim=task.nx
        )
    )
    alive = np.ones(episodes, dtype=bool)
    safe = np.ones(episodes, dtype=bool)
    active = infeasible = calls = 0
    times: list[float] = []
    for _ in range(steps):
        u = np.empty((episodes, task.nu))
        for i in np.flatnonzero(alive):
            u_nom = policy(task, x[i], rng)
            if flt is None:
                u[i] = np.clip(u_nom, task.u_low.numpy(), task.u_high.numpy())
                continue
            u[i], res = flt.filter(x[i], u_nom)
            times.append(res.solve_time)
            active += res.active
            infeasible += res.infeasible
            calls += 1
        with torch.no_grad():
            xt = task.step(torch.as_tensor(x), torch.as_tensor(np.where(alive[:, None], u, 0.0)))
            x = np.where(alive[:, None], task.wrap_angles(xt).numpy(), x)
            hit = (task.safety(torch.as_tensor(x)) <= 0).numpy()
        safe &= ~(hit & alive)
        alive &= ~hit
    t = np.asarray(times) * 1e3 if times else np.array([math.nan])
    return {
        "safe_pct": 100.0 * safe.mean(),
        "active_pct": 100.0 * active / max(calls, 1),
        "infeasible_pct": 100.0 * infeasible / max(calls, 1),
        "median_ms": float(np.median(t)),
        "p95_ms": float(np.percentile(t, 95)),
    }


def time_calls(
    env_id: str,
    env_kwargs: dict[str, Any],
    config: SafetyFilterConfig,
    n: int,
    repeats: int,
    barrier_set: BarrierSet = task_barriers,
) -> None:
    """Filter time per call at random start states, beside the env step loops."""
    env = gym.make(env_id, **env_kwargs)
    task = env.unwrapped.task
    rng = np.random.default_rng(1)
    flt = SafetyFilter(
        task.f, task.g, barrier_set(task), task.u_low.numpy(), task.u_high.numpy(), config, state_dim=task.nx
    )
    xs = [task.sample_initial_state(rng) for _ in range(n)]
    us = [random_policy(task, x, rng) for x in xs]
    per_repeat = []
    for _ in range(repeats):
        ts = []
        for x, u in zip(xs, us, strict=True):
            t0 = time.perf_counter()
            flt.filter(x, u)
            ts.append(time.perf_counter() - t0)
        per_repeat.append(np.asarray(ts) * 1e3)
    all_t = np.concatenate(per_repeat)
    # The same random actions through the plain env and through the wrapper.
    inner = gym.make(env_id, **env_kwargs)
    t2 = inner.unwrapped.task
    wrapped = CBFSafetyFilter(inner, f=t2.f, g=t2.g, barriers=barrier_set(t2), config=config, state_dim=t2.nx)
    loops = {}
    for name, e in (("env.step (nominal only)", env), ("CBFSafetyFilter env.step", wrapped)):
        e.reset(seed=0)
        ts = []
        for i in range(n):
            t0 = time.perf_counter()
            _, _, term, trunc, _ = e.step(us[i].astype(np.float32))
            ts.append(time.perf_counter() - t0)
            if term or trunc:
                e.reset()
        loops[name] = np.asarray(ts) * 1e3
    print(
        f"  filter.filter per call: median {np.median(all_t):.3f} ms, p95 {np.percentile(all_t, 95):.3f} ms "
        f"({n} random start states x {repeats} repeats; repeat medians "
        f"{', '.join(f'{np.median(r):.3f}' for r in per_repeat)}) [backend {flt.backend}]"
    )
    for name, t in loops.items():
        print(f"  {name}: median {np.median(t):.3f} ms, p95 {np.percentile(t, 95):.3f} ms")
    wrapped.close()
    env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200, help="closed-loop episodes per configuration")
    parser.add_argument("--states", type=int, default=500, help="random states per timing repeat")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats")
    args = parser.parse_args()
    torch.set_num_threads(1)
    quad = "SafeNav/QuadrotorRoom-v0"
    paper, exact = {"barrier_form": "paper"}, {"barrier_form": "exact"}
    cases: list[tuple[str, dict[str, Any], SafetyFilterConfig, BarrierSet]] = [
        ("SafeNav/Unicycle-v0", {}, SafetyFilterConfig(), task_barriers),
        (quad, paper, SafetyFilterConfig(), task_barriers),
        (quad, paper, SafetyFilterConfig(mode="sequential"), task_barriers),
        (quad, paper, SafetyFilterConfig(mode="sequential", sequential_order="nearest_first"), task_barriers),
        (quad, exact, SafetyFilterConfig(), task_barriers),
        (quad, exact, SafetyFilterConfig(mode="sequential"), task_barriers),
        (quad, exact, SafetyFilterConfig(), torque_aware_walls),
    ]
    for env_id, kwargs, cfg, barrier_set in cases:
        label = f"{env_id} {kwargs or ''} mode={cfg.mode}" + (
            f" order={cfg.sequential_order}" if cfg.mode == "sequential" else ""
        )
        if barrier_set is torque_aware_walls:
            label += " + torque-aware walls (relative degree 4 in M, user-built)"
        print(label)
        time_calls(env_id, kwargs, cfg, args.states, args.repeats, barrier_set)
        for pname, policy in (QUAD_POLICIES if "Quadrotor" in env_id else POLICIES).items():
            r = rollouts(env_id, policy, args.episodes, cfg, kwargs, barrier_set=barrier_set)
            print(
                f"  {pname:14s} filtered: safe {r['safe_pct']:6.2f} %  active {r['active_pct']:5.1f} % of steps  "
                f"infeasible {r['infeasible_pct']:5.2f} % of steps  time/call median {r['median_ms']:.3f} ms "
                f"p95 {r['p95_ms']:.3f} ms  ({args.episodes} episodes)"
            )
    print("Unfiltered reference (same starts and policies):")
    for env_id, kwargs in (("SafeNav/Unicycle-v0", {}), ("SafeNav/QuadrotorRoom-v0", {})):
        for pname, policy in (QUAD_POLICIES if "Quadrotor" in env_id else POLICIES).items():
            r = rollouts(env_id, policy, args.episodes, None, kwargs)
            print(f"  {env_id} {pname:14s}: safe {r['safe_pct']:6.2f} %")


if __name__ == "__main__":
    main()
