"""Benchmark the batched CBF filter (``wrappers.BatchSafetyFilter``) against the single one, and its episode loop.

Three measurements per task (``SafeNav/Unicycle-v0``, ``SafeNav/QuadrotorRoom-v0``), each with the
env's default filter (the backup-set CBF) and, for part 1, also the task's HOCBF form
(unicycle ``"paper"``, quadrotor ``"exact"``):

1. **One filter call**: a batched call on ``N`` states against ``N`` single
   ``SafetyFilter.filter`` calls on the same states, ``N`` in ``--sizes`` (median of
   ``--repeats``). The states and nominal inputs are drawn from closed-loop rollouts of random
   nominal actions (so the mix of inactive, active, infeasible and uncertified steps is the
   loop's).
2. **A vector-env step**: a ``SyncVectorEnv`` of ``--sync-envs`` single ``CBFSafetyFilter`` envs
   (per env-step, which is linear in the number of envs) against one step of ``--num-envs``
   envs of the batched loop below, and against ``VectorCBFSafetyFilter`` around a minimal
   batched vector env on the task model (:class:`ModelVectorEnv`: the wrapper's own cost
   included), per env-step, and their ratios.
3. **Episodes**: ``--episodes`` filtered random-action episodes (40 unicycle / 60 quadrotor
   steps), ``--num-envs`` at a time, stepping the task model's batched Euler ``step`` on
   ``(N, nx)`` tensors (no Gymnasium: the SafeNav vector env is built elsewhere) with the batched
   filter: wall time, where it goes (filter: conditions, QPs, verification, report; the model
   step), unsafe episodes, infeasible and backup steps. Starts: the ``"certified"`` start set
   (uniform in the task's certified box, cut to the set the filter certifies), drawn in
   batches; the env's own start sampler draws one candidate at a time in eager torch and its
   cost per start is printed separately.

Usage::

    python scripts/benchmark_batch_filter.py                      # ~3-4 min on 2 loaded cores
    python scripts/benchmark_batch_filter.py --quick              # smoke run, seconds
    python scripts/benchmark_batch_filter.py --proxsuite          # also ProxSuite's parallel solve (if installed)
    python scripts/benchmark_batch_filter.py --json out.json      # also write the numbers

One torch thread. Numbers of the last run: ``results/DECISIONS.md#batch-filter``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs  # noqa: F401 - registers the env ids
from wrappers import BatchSafetyFilter, CBFSafetyFilter, VectorCBFSafetyFilter

TASKS = {"unicycle": ("SafeNav/Unicycle-v0", 40, "paper"), "quadrotor": ("SafeNav/QuadrotorRoom-v0", 60, "exact")}


def certified_starts(task: Any, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` states uniform in ``task.certified_box()`` cut to the set the filter certifies, in batches."""
    low, high = task.certified_box()
    found: list[np.ndarray] = []
    count = 0
    while count < n:
        cand = rng.uniform(low, high, (4096, task.nx))
        ok = task.filter_certifies(torch.as_tensor(cand)).numpy()
        found.append(cand[ok])
        count += int(ok.sum())
    return np.concatenate(found)[:n]


def _step(task: Any, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the env does with a filtered action: float32 (its action space), Euler step, wrap, margin, cost."""
    ut = torch.as_tensor(u.astype(np.float32).astype(np.float64))
    xt = torch.as_tensor(x)
    task.running_cost(xt, ut)  # the reward the env computes (discarded here)
    nxt = task.wrap_angles(task.step(xt, ut))
    return nxt.numpy(), task.safety(nxt).numpy()


class ModelVectorEnv(gym.vector.VectorEnv):
    """A minimal batched vector env on the task model (a stand-in for the SafeNav vector env, for timing only).

    ``N`` states stepped by the model's batched Euler step; ``infos["state"]`` ``(N, nx)`` with its
    ``_state`` mask; episodes truncated after ``length`` steps and reset (``NEXT_STEP``: at the next
    step, the action ignored) to ``"certified"`` starts drawn in batches.
    """

    def __init__(self, env_id: str, num_envs: int, length: int) -> None:
        single = gym.make(env_id)
        self.task = single.unwrapped.task  # type: ignore[attr-defined]
        self.num_envs, self.length = num_envs, length
        self.single_action_space = single.action_space
        self.action_space = gym.vector.utils.batch_space(single.action_space, num_envs)
        self.single_observation_space = single.observation_space
        self.observation_space = gym.vector.utils.batch_space(single.observation_space, num_envs)
        self.metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}
        self._rng = np.random.default_rng(0)
        self._x = np.zeros((num_envs, self.task.nx))
        self._t = np.zeros(num_envs, dtype=int)
        self._done = np.zeros(num_envs, dtype=bool)

    def _infos(self, margin: np.ndarray) -> dict[str, Any]:
        ones = np.ones(self.num_envs, dtype=bool)
        return {"state": self._x.copy(), "_state": ones, "safety_margin": margin, "_safety_margin": ones}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._x = certified_starts(self.task, self._rng, self.num_envs)
        self._t[:], self._done[:] = 0, False
        return self._x.astype(np.float32), self._infos(self.task.safety(torch.as_tensor(self._x)).numpy())

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        nxt, margin = _step(self.task, self._x, np.asarray(actions, dtype=np.float64))
        reset = self._done
        if reset.any():
            nxt[reset] = certified_starts(self.task, self._rng, int(reset.sum()))
        self._x = nxt
        self._t = np.where(reset, 0, self._t + 1)
        truncated = self._t >= self.length
        self._done = truncated
        rewards = np.zeros(self.num_envs)
        return self._x.astype(np.float32), rewards, np.zeros(self.num_envs, dtype=bool), truncated, self._infos(margin)


def episodes(task: Any, batch: BatchSafetyFilter, n_episodes: int, n_envs: int, steps: int, seed: int) -> dict:
    """``n_episodes`` filtered random-action episodes, ``n_envs`` at a time; wall time, its split, safety counts."""
    rng = np.random.default_rng(seed)
    lo, hi = task.u_low.numpy(), task.u_high.numpy()
    starts = certified_starts(task, rng, n_episodes)
    split = {"conditions": 0.0, "solve": 0.0, "verify": 0.0, "report": 0.0, "model step": 0.0}
    unsafe = infeasible = backup = active = 0
    lowest = math.inf
    start = time.perf_counter()
    for first in range(0, n_episodes, n_envs):
        x = starts[first : first + n_envs]
        bad = np.zeros(x.shape[0], dtype=bool)
        for _ in range(steps):
            u, res = batch.filter(x, rng.uniform(lo, hi, (x.shape[0], task.nu)))
            for key, value in res.timings.items():
                split[key] += value
            t = time.perf_counter()
            x, margin = _step(task, x, u)
            split["model step"] += time.perf_counter() - t
            bad |= margin <= 0
            lowest = min(lowest, float(margin.min()))
            infeasible += int(res.infeasible.sum())
            backup += int((res.fallback == "backup").sum())
            active += int(res.active.sum())
        unsafe += int(bad.sum())
    wall = time.perf_counter() - start
    total = n_episodes * steps
    return {
        "wall_s": wall,
        "us_per_env_step": wall / total * 1e6,
        "split_s": split,
        "unsafe_episodes": unsafe,
        "infeasible_pct": 100 * infeasible / total,
        "backup_pct": 100 * backup / total,
        "active_pct": 100 * active / total,
        "lowest_margin": lowest,
    }


def pool(task: Any, batch: BatchSafetyFilter, n: int, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop (state, nominal) pairs of random nominal actions: ``n`` envs, every step."""
    rng = np.random.default_rng(seed)
    lo, hi = task.u_low.numpy(), task.u_high.numpy()
    x = certified_starts(task, rng, n)
    xs, us = [], []
    for _ in range(steps):
        u_nom = rng.uniform(lo, hi, (n, task.nu))
        xs.append(x)
        us.append(u_nom)
        u, _ = batch.filter(x, u_nom)
        x, _ = _step(task, x, u)
    return np.concatenate(xs), np.concatenate(us)


def _median_time(fn: Any, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def filter_calls(env_id: str, form: str | None, sizes: list[int], repeats: int, steps: int) -> list[dict]:
    """Part 1: one batched call on N states against N single calls (median seconds), per N."""
    env = CBFSafetyFilter(gym.make(env_id) if form is None else gym.make(env_id, barrier_form=form))
    single, task = env.filter, env.unwrapped.task  # type: ignore[attr-defined]
    batch = BatchSafetyFilter(single)
    xs, us = pool(task, batch, max(sizes), steps, seed=1)
    rng = np.random.default_rng(2)
    rows = []
    for n in sizes:
        pick = rng.choice(xs.shape[0], n, replace=False)
        x, u = xs[pick], us[pick]
        batch.filter(x, u)  # warm
        t_batch = _median_time(lambda x=x, u=u: batch.filter(x, u), repeats)
        t_single = _median_time(lambda x=x, u=u: [single.filter(xi, ui) for xi, ui in zip(x, u, strict=True)], repeats)
        _, res = batch.filter(x, u)
        rows.append(
            {
                "N": n,
                "batch_ms": t_batch * 1e3,
                "singles_ms": t_single * 1e3,
                "speedup": t_single / t_batch,
                "split_ms": {k: v * 1e3 for k, v in res.timings.items()},
                "active_pct": 100 * float(res.active.mean()),
            }
        )
    return rows


def _median_us(call: Callable[[Any], object], make_input: Callable[[], Any], calls: int) -> float:
    """Median wall time in microseconds of ``call(make_input())`` over ``calls`` calls (the input drawn untimed)."""
    times = []
    for _ in range(calls):
        arg = make_input()
        t = time.perf_counter()
        call(arg)
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e6


def vector_step(env_id: str, sync_envs: int, n_envs: int, repeats: int, steps: int) -> dict:
    """Part 2: a SyncVectorEnv of single filtered envs against the batched loop's step, per env-step."""
    envs = gym.vector.SyncVectorEnv([lambda: CBFSafetyFilter(gym.make(env_id)) for _ in range(sync_envs)])
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    space = envs.single_action_space
    assert isinstance(space, gym.spaces.Box), f"{env_id}: a Box action space is needed, got {space}"
    lo, hi = space.low, space.high
    calls = max(repeats, steps)
    sync_us = _median_us(envs.step, lambda: rng.uniform(lo, hi, (sync_envs, lo.shape[0])).astype(np.float32), calls)
    envs.close()
    sync_us /= sync_envs
    env = CBFSafetyFilter(gym.make(env_id))
    task, batch = env.unwrapped.task, BatchSafetyFilter(env.filter)  # type: ignore[attr-defined]
    x = certified_starts(task, rng, n_envs)
    lo64, hi64 = task.u_low.numpy(), task.u_high.numpy()

    def batched_step(u_nom: np.ndarray) -> None:
        nonlocal x
        u, _ = batch.filter(x, u_nom)
        x, _ = _step(task, x, u)

    batch_us = _median_us(batched_step, lambda: rng.uniform(lo64, hi64, (n_envs, task.nu)), calls) / n_envs
    # The same through the wrapper on a minimal batched vector env: the wrapper's own cost included.
    length = next(v[1] for v in TASKS.values() if v[0] == env_id)
    venv = VectorCBFSafetyFilter(ModelVectorEnv(env_id, n_envs, length))
    venv.reset(seed=0)
    wrapped_us = _median_us(venv.step, lambda: rng.uniform(lo, hi, (n_envs, lo.shape[0])).astype(np.float32), calls)
    wrapped_us /= n_envs
    return {
        "sync_us_per_env_step": sync_us,
        "batched_us_per_env_step": batch_us,
        "ratio": sync_us / batch_us,
        "wrapper_us_per_env_step": wrapped_us,
        "wrapper_ratio": sync_us / wrapped_us,
    }


def proxsuite_compare(env_id: str, n: int, repeats: int, steps: int) -> dict | None:
    """The active QPs of ``n`` closed-loop states: the exact enumeration vs ProxSuite's parallel dense solve vs OSQP."""
    try:
        import proxsuite
    except ImportError:
        print("  proxsuite is not installed: skipped")
        return None
    from wrappers.cbf.qp import BoxQP, project_2d_batch

    env = CBFSafetyFilter(gym.make(env_id))
    single, task = env.filter, env.unwrapped.task  # type: ignore[attr-defined]
    batch = BatchSafetyFilter(single)
    xs, us = pool(task, batch, n, steps, seed=3)
    pick = np.random.default_rng(4).choice(xs.shape[0], n, replace=False)
    x, u = xs[pick], us[pick]
    _, a, b = batch.conditions(x)
    lo, hi, w = single.u_low, single.u_high, np.ones(single.nu)
    c = single.config.qp_margin - a
    u0 = np.clip(u, lo, hi)
    act = np.any(np.einsum("nkj,nj->nk", b, u0) < c, axis=1)
    b, c, u = b[act], c[act], u[act]
    k, nu = b.shape[1], b.shape[2]
    t_enum = _median_time(lambda: project_2d_batch(w, u, b, c, lo, hi), repeats)
    u_enum, ok = project_2d_batch(w, u, b, c, lo, hi)

    def prox(sel: np.ndarray, max_iter: int = 10_000) -> np.ndarray:
        qps = proxsuite.proxqp.dense.BatchQP()
        eye = np.eye(nu)
        for i in sel:
            qp = qps.init_qp_in_place(nu, 0, k + nu)  # the box as rows: BatchQP's QPs have no box constraints
            qp.settings.eps_abs = 1e-9
            qp.settings.eps_rel = 0.0
            qp.settings.max_iter = max_iter
            rows, low, high = np.vstack((b[i], eye)), np.r_[c[i], lo], np.r_[np.full(k, 1e20), hi]
            qp.init(np.diag(w), -w * u[i], None, None, rows, low, high)
        proxsuite.proxqp.dense.solve_in_parallel(qps=qps, num_threads=2)
        return np.stack([qps.get(j).results.x for j in range(len(sel))])

    # ProxSuite only on the feasible QPs: on an infeasible one it runs to its iteration limit
    # (timed separately on a few, with max_iter = 1000).
    feas, infeas = np.flatnonzero(ok), np.flatnonzero(~ok)[:10]
    t_prox = _median_time(lambda: prox(feas), repeats)
    u_prox = prox(feas)
    t_inf = _median_time(lambda: prox(infeas, 1000), 1) / max(len(infeas), 1)
    osqp = BoxQP(k, w, lo, hi, single.config)
    t_osqp = _median_time(lambda: [osqp.solve(b[i], c[i], u[i], slack=False) for i in feas], repeats)
    t_enum_feas = _median_time(lambda: project_2d_batch(w, u[feas], b[feas], c[feas], lo, hi), repeats)
    return {
        "active_qps": int(act.sum()),
        "feasible": len(feas),
        "enumeration_all_active_ms": t_enum * 1e3,
        "enumeration_feasible_ms": t_enum_feas * 1e3,
        "proxsuite_2threads_feasible_ms": t_prox * 1e3,
        "osqp_loop_feasible_ms": t_osqp * 1e3,
        "proxsuite_per_infeasible_qp_ms": t_inf * 1e3,
        "max_diff_proxsuite_vs_enumeration": float(np.abs(u_prox - u_enum[feas]).max()) if len(feas) else math.nan,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default="unicycle,quadrotor")
    parser.add_argument("--sizes", default="1,64,1024")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--episodes", type=int, default=10_000)
    parser.add_argument("--num-envs", type=int, default=1024)
    parser.add_argument("--sync-envs", type=int, default=32)
    parser.add_argument("--proxsuite", action="store_true", help="also time ProxSuite's parallel batch solve")
    parser.add_argument("--quick", action="store_true", help="a smoke run: tiny sizes and episode counts")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    sizes = [int(s) for s in args.sizes.split(",")]
    if args.quick:
        sizes, args.repeats, args.episodes, args.num_envs, args.sync_envs = [1, 8], 2, 16, 8, 2
    steps = 3 if args.quick else 20
    out: dict[str, Any] = {}
    for name in args.tasks.split(","):
        env_id, length, form = TASKS[name]
        print(f"== {name}")
        report: dict[str, Any] = {}
        for label, f in (("backup (default)", None), (f"HOCBF {form}", form)):
            rows = filter_calls(env_id, f, sizes, args.repeats, steps)
            report[f"filter call, {label}"] = rows
            for r in rows:
                split = ", ".join(f"{k} {v:.2f}" for k, v in r["split_ms"].items())
                print(
                    f"  filter call {label:18s} N={r['N']:5d}: batched {r['batch_ms']:8.2f} ms, "
                    f"{r['N']} single calls {r['singles_ms']:8.2f} ms, x{r['speedup']:.1f} "
                    f"(active {r['active_pct']:.0f} %; batched split ms: {split})"
                )
        vec = vector_step(env_id, args.sync_envs, args.num_envs, args.repeats, steps)
        report["vector step"] = vec
        print(
            f"  vector-env step per env-step: SyncVectorEnv of {args.sync_envs} filtered envs "
            f"{vec['sync_us_per_env_step']:.0f} us, batched loop at N={args.num_envs} "
            f"{vec['batched_us_per_env_step']:.1f} us: x{vec['ratio']:.1f}; VectorCBFSafetyFilter on a minimal "
            f"batched vector env {vec['wrapper_us_per_env_step']:.1f} us: x{vec['wrapper_ratio']:.1f}"
        )
        env = gym.make(env_id)
        task = env.unwrapped.task  # type: ignore[attr-defined]
        rng = np.random.default_rng(0)
        t_start = _median_time(lambda task=task, rng=rng: task.sample_initial_state(rng), 3 if args.quick else 20)
        print(f"  the env's own start sampler: {t_start * 1e3:.1f} ms per start (not in the loop below)")
        batch = BatchSafetyFilter(CBFSafetyFilter(env).filter)
        ep = episodes(task, batch, args.episodes, args.num_envs, length, seed=0)
        report["episodes"] = ep
        split = ", ".join(f"{k} {v:.1f}" for k, v in ep["split_s"].items())
        print(
            f"  {args.episodes} episodes x {length} steps, N={args.num_envs}: {ep['wall_s']:.1f} s "
            f"({ep['us_per_env_step']:.1f} us per env-step; split s: {split}); unsafe episodes "
            f"{ep['unsafe_episodes']}, lowest margin {ep['lowest_margin']:.4f} m, infeasible "
            f"{ep['infeasible_pct']:.1f} %, backup {ep['backup_pct']:.1f} %, active {ep['active_pct']:.1f} %"
        )
        if args.proxsuite and name == "quadrotor":
            prox = proxsuite_compare(env_id, max(sizes), args.repeats, steps)
            report["proxsuite"] = prox
            if prox is not None:
                print(f"  two-input QP solvers on the active QPs of {max(sizes)} states: {prox}")
        out[name] = report
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
