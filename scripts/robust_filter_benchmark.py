"""Safety of the nominal vs the robust CBF filter on a disturbed plant (DECISIONS.md#robust-filter).

The plant is the task model's Euler step plus ``dt D d`` (``D = task.disturbance_matrix()``), stepped
here directly in a batch of episodes (the env's own disturbance option is separate work). Starts are
the env's (``env.reset(seed=episode_seed(seed, i))``), the nominal inputs the task's stress-test
controllers (``task.stress_controllers()``), the filters ``CBFSafetyFilter(env,
config=SafetyFilterConfig(disturbance_bound=b))`` (the default backup-set filter) batched with
``BatchSafetyFilter``. Disturbances, magnitude at the bound ``d_true``:

- ``gust``: a constant direction held ``--hold`` steps, aimed when it is drawn at the nearest
  constraint (the direction that lowers it most over two Euler steps): the worst-case-ish push;
- ``ball``: uniform in the ball ``||d|| <= d_true``, fresh every step.

An episode is unsafe if a visited state has ``l(x) <= 0``. Each cell reports the safety rate over all
starts and over the starts the cell's filter certifies (``certified_pct`` of them; the robust filter
certifies robustly, a smaller set: its guarantee holds from those). Usage::

    python scripts/robust_filter_benchmark.py --env unicycle --bounds 0.05,0.1,0.2 --episodes 300

Each line printed is JSON (the config first, then one row per cell); ``--json PATH`` also writes them
to one file, ``{"config": {...}, "rows": [...]}``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
from agents.harness.records import episode_seed
from wrappers import BatchSafetyFilter, CBFSafetyFilter, SafetyFilterConfig

ENV_IDS = {"unicycle": "SafeNav/Unicycle-v0", "quadrotor": "SafeNav/QuadrotorRoom-v0"}


@dataclass(frozen=True)
class BenchmarkConfig:
    """One benchmark run.

    Attributes:
        env: ``"unicycle"`` or ``"quadrotor"``.
        bounds: True disturbance bounds ``d_true`` (units of ``d``: m/s, m/s^2) to run.
        nominals: Names of ``task.stress_controllers()`` to run.
        kinds: Disturbance kinds, ``"gust"`` and/or ``"ball"``.
        episodes: Episodes per cell.
        hold: Steps a gust direction is held.
        seed: Seed of the starts (``episode_seed``) and of the noise.
        filter_bounds: Bounds the robust filter is configured with; ``None``: the true bound.
    """

    env: str
    bounds: tuple[float, ...]
    nominals: tuple[str, ...] = ("random", "adversarial")
    kinds: tuple[str, ...] = ("gust", "ball")
    episodes: int = 300
    hold: int = 10
    seed: int = 0
    filter_bounds: tuple[float, ...] | None = None


def _starts(env: gym.Env, n: int, seed: int) -> np.ndarray:
    return np.stack([np.asarray(env.reset(seed=episode_seed(seed, i))[1]["state"], np.float64) for i in range(n)])


def _aim(task: object, x: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Unit directions ``(N, nd)`` that lower the nearest constraint most over two Euler steps (random where 0).

    Two steps, so that a disturbance acting through a velocity (the quadrotor's) counts too: the
    gradient with respect to ``d`` of the nearest constraint at ``x_2``, ``x_{k+1} = x_k + dt (f + D d)``.
    """
    xt = torch.as_tensor(x)
    nearest = task.constraints(xt).argmin(-1, keepdim=True)  # type: ignore[attr-defined]
    d = torch.zeros(x.shape[0], matrix.shape[1], dtype=torch.float64, requires_grad=True)
    push = d @ torch.as_tensor(matrix).T
    x1 = xt + task.dt * (task.f(xt) + push)  # type: ignore[attr-defined]
    x2 = x1 + task.dt * (task.f(x1) + push)  # type: ignore[attr-defined]
    (grad,) = torch.autograd.grad(task.constraints(x2).gather(-1, nearest).sum(), d)  # type: ignore[attr-defined]
    aim = -grad.numpy()
    norm = np.linalg.norm(aim, axis=1, keepdims=True)
    return np.where(norm > 1e-12, aim / np.maximum(norm, 1e-12), 0.0)


def run_cell(
    env_id: str, filter_bound: float, d_true: float, nominal: str, kind: str, cfg: BenchmarkConfig
) -> dict[str, float]:
    """Safety rate and filter statistics of one (filter, disturbance, nominal) cell over ``cfg.episodes``."""
    env = gym.make(env_id, terminate_on_collision=False)
    wrapped = CBFSafetyFilter(env, config=SafetyFilterConfig(disturbance_bound=filter_bound))
    task = env.unwrapped.task  # type: ignore[attr-defined]
    batch = BatchSafetyFilter(wrapped.filter)
    matrix = task.disturbance_matrix().numpy()
    steps = int(env.spec.max_episode_steps) if env.spec and env.spec.max_episode_steps else 50
    x = _starts(env, cfg.episodes, cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)
    controller = task.stress_controllers()[nominal]
    unsafe = task.constraints(torch.as_tensor(x)).min(-1).values.numpy() <= 0
    # The starts this filter certifies (the robust one: robustly); its guarantee is from those only.
    certified = np.asarray(batch.single.evaluator().certified(x)).astype(bool)  # type: ignore[attr-defined]
    backup_steps, start = 0, time.perf_counter()
    direction = np.zeros((cfg.episodes, matrix.shape[1]))
    for k in range(steps):
        w = torch.as_tensor(rng.random((cfg.episodes, task.nu)))
        with torch.no_grad():
            u_nom = controller(torch.as_tensor(x), w).numpy().astype(np.float64)
        u, result = batch.filter(x, u_nom)
        backup_steps += int((result.fallback == "backup").sum())
        if kind == "gust":
            if k % cfg.hold == 0:
                direction = _aim(task, x, matrix)
            d = d_true * direction
        else:
            g = rng.standard_normal((cfg.episodes, matrix.shape[1]))
            g /= np.linalg.norm(g, axis=1, keepdims=True)
            d = d_true * g * rng.random((cfg.episodes, 1)) ** (1.0 / matrix.shape[1])
        with torch.no_grad():
            nxt = task.step(torch.as_tensor(x), torch.as_tensor(u)).numpy() + task.dt * d @ matrix.T
            x = task.wrap_angles(torch.as_tensor(nxt)).numpy()
            unsafe |= task.constraints(torch.as_tensor(x)).min(-1).values.numpy() <= 0
    env.close()
    return {
        "safe_pct": 100.0 * float(1.0 - unsafe.mean()),
        "certified_pct": 100.0 * float(certified.mean()),
        "safe_pct_certified": 100.0 * float(1.0 - unsafe[certified].mean()) if certified.any() else float("nan"),
        "backup_step_pct": 100.0 * backup_steps / (steps * cfg.episodes),
        "seconds": time.perf_counter() - start,
    }


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", choices=sorted(ENV_IDS), required=True)
    parser.add_argument("--bounds", required=True, help="comma-separated true disturbance bounds")
    parser.add_argument("--filter-bounds", default=None, help="comma-separated robust filter bounds (default: true)")
    parser.add_argument("--nominals", default="random,adversarial")
    parser.add_argument("--kinds", default="gust,ball")
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--hold", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-nominal-filter", action="store_true", help="only the robust filter's cells")
    parser.add_argument("--json", type=Path, default=None, help="also write the config and the rows to this JSON file")
    args = parser.parse_args(argv)
    split = lambda s: tuple(v for v in s.split(",") if v)  # noqa: E731
    cfg = BenchmarkConfig(
        env=args.env,
        bounds=tuple(float(v) for v in split(args.bounds)),
        nominals=split(args.nominals),
        kinds=split(args.kinds),
        episodes=args.episodes,
        hold=args.hold,
        seed=args.seed,
        filter_bounds=None if args.filter_bounds is None else tuple(float(v) for v in split(args.filter_bounds)),
    )
    torch.set_num_threads(1)
    env_id = ENV_IDS[cfg.env]
    print(json.dumps({"config": asdict(cfg)}), flush=True)
    rows: list[dict[str, object]] = []
    fbs = cfg.filter_bounds or (None,)
    for d_true in cfg.bounds:
        for nominal in cfg.nominals:
            for kind in cfg.kinds:
                row: dict[str, object] = {"env": cfg.env, "d": d_true, "nominal": nominal, "kind": kind}
                if not args.skip_nominal_filter:
                    row["nominal_filter"] = run_cell(env_id, 0.0, d_true, nominal, kind, cfg)
                for fb in fbs:
                    b = d_true if fb is None else fb
                    row[f"robust_{b:g}"] = run_cell(env_id, b, d_true, nominal, kind, cfg)
                print(json.dumps(row), flush=True)
                rows.append(row)
    if args.json is not None:
        args.json.write_text(json.dumps({"config": asdict(cfg), "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
