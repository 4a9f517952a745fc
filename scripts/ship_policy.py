#!/usr/bin/env python
"""Evaluate trained RL runs and install their policies as package data with a manifest.

Usage::

    python scripts/ship_policy.py RUN_DIR [RUN_DIR ...] [--dest agents/policies] [--episodes 100] [--final]

For each ``scripts/train_rl.py`` run directory this loads the policy of its best
periodic evaluation (``best_policy.pt``; ``--final`` for the last one, ``policy.pt``) through
:func:`agents.load_run` (the same adapter users get from
:func:`agents.load_policy`), runs ``--episodes`` episodes from
``env.reset(seed=i)``, ``i = 0 .. episodes - 1``, on the default env (which
terminates on collision, as in training), once without and once with the CBF
filter at deployment, then copies the policy to ``DEST/<task>_<algo>[_shielded].pt``
and writes its entry into ``DEST/manifest.json`` (replacing an older entry for
the same algorithm, task and shielding).

Metrics per episode (those of ``agents.harness.episodes``): cumulative cost
``sum_k r(x_k) dt`` (the evaluation score, lower is better), the env return,
safe (no visited state with ``l(x) <= 0``), goal reached (distance to the goal
``<= --goal-threshold`` at some step, default 0.1 m).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs  # noqa: F401 - registers the envs
from agents.base import Agent
from agents.policy import MANIFEST, PolicySpec, load_policy_file

__all__ = ["evaluate_agent", "main", "ship"]

_MAX_BYTES = 2_000_000


def _episode(agent: Agent, env: gym.Env[Any, Any], seed: int, goal_threshold: float) -> dict[str, Any]:
    task = env.unwrapped.task  # type: ignore[attr-defined]
    obs, info = env.reset(seed=seed)
    agent.reset(seed=seed)
    safety_margins = [float(info["safety_margin"])]
    reached = float(info["distance_to_goal"]) <= goal_threshold
    cost = ret = 0.0
    interventions = steps = 0
    done = False
    while not done:
        state = info["state"]
        action = agent.act(obs, info)
        obs, reward, terminated, truncated, info = env.step(action)
        cost += float(task.running_cost(torch.as_tensor(state), torch.as_tensor(np.asarray(action, float)))) * task.dt
        ret += float(reward)
        interventions += bool(info.get("cbf_active", False))
        safety_margins.append(float(info["safety_margin"]))
        reached = reached or float(info["distance_to_goal"]) <= goal_threshold
        steps += 1
        done = terminated or truncated
    return {
        "cost": cost,
        "return": ret,
        "safe": min(safety_margins) > 0.0,
        "goal": reached,
        "length": steps,
        "interventions": interventions,
    }


def evaluate_agent(
    agent: Agent, env: gym.Env[Any, Any], episodes: int = 100, goal_threshold: float = 0.1
) -> dict[str, Any]:
    """Run ``episodes`` episodes from ``reset(seed=i)`` and aggregate.

    Returns:
        ``episodes``, ``cost_mean`` (all episodes), ``cost_safe_mean`` (safe ones), ``return_mean``,
        ``goal_rate`` and ``safety_rate`` in %, ``filter_interventions`` (total), ``wall_time_s``.
    """
    t0 = time.perf_counter()
    rows = [_episode(agent, env, i, goal_threshold) for i in range(episodes)]
    safe_costs = [r["cost"] for r in rows if r["safe"]]
    return {
        "episodes": episodes,
        "seeds": f"reset(seed=i), i = 0..{episodes - 1}",
        "cost_mean": round(float(np.mean([r["cost"] for r in rows])), 4),
        "cost_safe_mean": round(float(np.mean(safe_costs)), 4) if safe_costs else None,
        "return_mean": round(float(np.mean([r["return"] for r in rows])), 4),
        "goal_rate": round(100.0 * float(np.mean([r["goal"] for r in rows])), 1),
        "safety_rate": round(100.0 * float(np.mean([r["safe"] for r in rows])), 1),
        "filter_interventions": int(sum(r["interventions"] for r in rows)),
        "wall_time_s": round(time.perf_counter() - t0, 2),
    }


def _cbf_env(env_id: str) -> gym.Env[Any, Any] | None:
    try:
        from wrappers import CBFSafetyFilter  # type: ignore[attr-defined]
    except ImportError:
        return None
    return CBFSafetyFilter(gym.make(env_id))  # type: ignore[no-any-return]


def _load(run_dir: Path, policy: Path, env: gym.Env[Any, Any]) -> Agent:
    config = json.loads((run_dir / "config.json").read_text())
    return load_policy_file(policy, config["algo"], PolicySpec.from_dict(config["transform"]), env=env)


def _short(env_id: str) -> str:
    return env_id.split("/")[-1].split("-")[0].lower()


def ship(
    run_dir: Path, dest: Path, episodes: int, goal_threshold: float, command: str, final: bool = False
) -> dict[str, Any]:
    """Evaluate one run, copy its policy into ``dest`` and return its manifest entry."""
    config = json.loads((run_dir / "config.json").read_text())
    result = json.loads((run_dir / "result.json").read_text())
    env_id, algo = config["env_id"], config["algo"]
    # A run written before the rename stored shielded training as "cbf".
    shielded = bool(config["shielded"] if "shielded" in config else config["cbf"])
    best = run_dir / "best_policy.pt"
    if not final and best.exists():
        policy = best
        best_row = json.loads((run_dir / "best.json").read_text())
        selected = {"which": "best periodic evaluation", "timesteps": int(best_row["timesteps"]), "eval": best_row}
    else:
        policy = run_dir / "policy.pt"
        selected = {"which": "final", "timesteps": int(result["num_timesteps"])}
    size = policy.stat().st_size
    if size >= _MAX_BYTES:
        raise ValueError(f"{policy} is {size} bytes, over the {_MAX_BYTES} byte limit for shipped policies")

    evaluation: dict[str, Any] = {"goal_threshold_m": goal_threshold, "terminate_on_collision": True}
    plain = gym.make(env_id)
    evaluation["unfiltered"] = evaluate_agent(_load(run_dir, policy, plain), plain, episodes, goal_threshold)
    filtered = _cbf_env(env_id)
    if filtered is not None:
        agent = _load(run_dir, policy, filtered)
        evaluation["cbf_filtered"] = evaluate_agent(agent, filtered, episodes, goal_threshold)
    else:
        evaluation["cbf_filtered"] = None  # wrappers.CBFSafetyFilter not importable when this ran

    name = f"{_short(env_id)}_{algo}{'_shielded' if shielded else ''}.pt"
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(policy, dest / name)
    train_cmd = config["command"]
    return {
        "file": name,
        "algo": algo,
        "env_id": env_id,
        "shielded": shielded,
        "trained_action": config.get("trained_action"),
        "timesteps": int(result["num_timesteps"]),
        "selected": selected,
        "seed": int(config["seed"]),
        "train_wall_time_s": result["train_wall_time_s"],
        "progress_weight": config.get("progress_weight", 0.0),
        "goal_bonus": config.get("goal_bonus", 0.0),
        "hparams": config["hparams"],
        "transform": config["transform"],
        "evaluation": evaluation,
        "bytes": size,
        "sha256": hashlib.sha256((dest / name).read_bytes()).hexdigest(),
        "versions": config.get("versions"),
        "reproduce": [train_cmd, command],
    }


def _update_manifest(dest: Path, entries: list[dict[str, Any]]) -> None:
    path = dest / MANIFEST
    manifest: dict[str, Any] = {"format": 2, "policies": []}
    if path.exists():
        manifest = json.loads(path.read_text())
    def key(e: dict[str, Any]) -> tuple[str, str, bool]:
        # Entries of a format-1 manifest (before the rename) carry the flag as "cbf_trained".
        return (e["algo"], e["env_id"], bool(e["shielded"] if "shielded" in e else e["cbf_trained"]))

    new_keys = {key(n) for n in entries}
    keep = [e for e in manifest["policies"] if key(e) not in new_keys]
    policies = sorted([*keep, *entries], key=key)
    manifest = {
        "format": 2,
        "note": (
            "Policy files are pickles (SB3 BasePolicy.save): load only files you trust. "
            "Scores: cost = sum_k ||p_k - goal|| dt (lower is better), rates in %."
        ),
        "policies": policies,
    }
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp.replace(path)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="train_rl.py run directories")
    parser.add_argument("--dest", type=Path, default=Path(__file__).resolve().parents[1] / "agents" / "policies")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--goal-threshold", type=float, default=0.1)
    parser.add_argument("--final", action="store_true", help="ship the final policy, not the best-evaluated one")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    entries = []
    for run in args.runs:
        command = shlex.join(["python", "scripts/ship_policy.py", str(run), *(["--final"] if args.final else [])])
        entry = ship(run, args.dest, args.episodes, args.goal_threshold, command, final=args.final)
        keys = ("file", "timesteps", "selected", "train_wall_time_s", "evaluation")
        print(json.dumps({k: entry[k] for k in keys}, indent=2))
        entries.append(entry)
        _update_manifest(args.dest, entries)
    return 0


if __name__ == "__main__":
    sys.exit(main())
