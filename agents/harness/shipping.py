"""Evaluate trained RL runs and install their policies as package data with a manifest.

The logic of ``scripts/ship_policy.py`` (its command line is :func:`main`).

Usage::

    python scripts/ship_policy.py RUN_DIR [RUN_DIR ...] [--dest agents/policies] [--episodes 100] [--final]
    python scripts/ship_policy.py --rescore [--dest agents/policies] [--episodes 100]

For each ``scripts/train_rl.py`` run directory this loads the policy of its best
periodic evaluation (``best_policy.pt``; ``--final`` for the last one, ``policy.pt``),
evaluates it once without and once with the CBF filter at deployment, copies it to
``DEST/<task>_<algo>[_shielded].pt`` and writes its entry into ``DEST/manifest.json``
(replacing an older entry for the same algorithm, task and shielding).
``--rescore`` re-evaluates every policy already in the manifest (the files are
not touched) and rewrites only the entries' ``evaluation``.

The evaluation is the comparison's: the episode core
(:func:`agents.harness.episodes.evaluate`) on the env of ``safe-nav compare``
(``terminate_on_collision=False``), the same starts (``episode_seed(seed, i)``),
the env's own cost and the task profile's goal radius, so the manifest's scores
are the table's SAC / SAC-CBF / ... rows.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch

import safe_nav_envs
from agents.base import Agent
from agents.harness.episodes import evaluate
from agents.policy import MANIFEST, PolicySpec, is_shielded, load_policy_file

__all__ = ["evaluate_agent", "main", "rescore", "ship"]

_MAX_BYTES = 2_000_000


def evaluate_agent(agent: Agent, env: gym.Env[Any, Any], episodes: int = 100, seed: int = 0) -> dict[str, Any]:
    """The episode core's summary of ``episodes`` episodes of run seed ``seed``, rounded for the manifest."""
    t0 = time.perf_counter()
    summary = evaluate(agent, env, episodes, seed).summary
    wall = time.perf_counter() - t0
    fields = ("safety_rate", "goal_rate", "cost_safe", "cost_all", "interventions", "infeasible")
    out: dict[str, Any] = {"episodes": episodes, "seed": seed}
    for name in fields:
        value = getattr(summary, name)
        out[name] = round(value, 4) if isinstance(value, float) else value
    out["wall_time_s"] = round(wall, 2)
    return out


def _evaluation(policy: Path, algo: str, spec: PolicySpec, env_id: str, episodes: int) -> dict[str, Any]:
    """Scores without and with the filter at deployment, on the comparison's env."""
    from wrappers import CBFSafetyFilter

    profile = safe_nav_envs.get_profile(env_id)
    result: dict[str, Any] = {"goal_radius": profile.goal_radius, "terminate_on_collision": False}
    for key, filtered in (("unfiltered", False), ("filtered", True)):
        env: gym.Env[Any, Any] = gym.make(env_id, terminate_on_collision=False)
        if filtered:
            env = CBFSafetyFilter(env)
        result[key] = evaluate_agent(load_policy_file(policy, algo, spec, env=env), env, episodes)
        env.close()
    return result


def ship(run_dir: Path, dest: Path, episodes: int, command: str, final: bool = False) -> dict[str, Any]:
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

    spec = PolicySpec.from_dict(config["transform"])
    evaluation = _evaluation(policy, algo, spec, env_id, episodes)

    name = f"{safe_nav_envs.get_profile(env_id).short}_{algo}{'_shielded' if shielded else ''}.pt"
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
        "train_envs": config.get("train_envs", config["hparams"].get("n_envs", 1)),
        "transform": config["transform"],
        "evaluation": evaluation,
        "bytes": size,
        "sha256": hashlib.sha256((dest / name).read_bytes()).hexdigest(),
        "versions": config.get("versions"),
        "reproduce": [train_cmd, command],
    }


def _key(entry: dict[str, Any]) -> tuple[str, str, bool]:
    return (entry["algo"], entry["env_id"], is_shielded(entry))


def _update_manifest(dest: Path, entries: list[dict[str, Any]]) -> None:
    """Write ``entries`` into ``DEST/manifest.json``, replacing entries of the same policy (atomic write)."""
    path = dest / MANIFEST
    manifest: dict[str, Any] = {"format": 2, "policies": []}
    if path.exists():
        manifest = json.loads(path.read_text())
    new_keys = {_key(n) for n in entries}
    keep = [e for e in manifest["policies"] if _key(e) not in new_keys]
    manifest = {
        "format": 2,
        "note": (
            "Policy files are pickles (SB3 BasePolicy.save): load only files you trust. "
            "Scores (the episode core's, as in safe-nav compare): cost = sum_k r(x_k) dt over safe "
            "episodes (cost_safe) and all (cost_all), lower is better; rates in %."
        ),
        "policies": sorted([*keep, *entries], key=_key),
    }
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp.replace(path)


def rescore(dest: Path, episodes: int) -> list[dict[str, Any]]:
    """Re-evaluate every policy of ``DEST/manifest.json`` and rewrite its ``evaluation`` (files untouched)."""
    path = dest / MANIFEST
    entries = json.loads(path.read_text())["policies"]
    command = shlex.join(["python", "scripts/ship_policy.py", "--rescore", "--episodes", str(episodes)])
    for entry in entries:
        spec = PolicySpec.from_dict(entry["transform"])
        entry["evaluation"] = _evaluation(dest / entry["file"], entry["algo"], spec, entry["env_id"], episodes)
        # Keep the training and shipping commands; the third says how these scores were made.
        entry["reproduce"] = [*entry["reproduce"][:2], command]
        print(json.dumps({"file": entry["file"], "evaluation": entry["evaluation"]}, indent=2))
    _update_manifest(dest, entries)
    return entries


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("runs", nargs="*", type=Path, help="train_rl.py run directories")
    parser.add_argument("--dest", type=Path, default=Path(__file__).resolve().parents[1] / "policies")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--final", action="store_true", help="ship the final policy, not the best-evaluated one")
    parser.add_argument("--rescore", action="store_true", help="re-evaluate the policies already in the manifest")
    args = parser.parse_args(argv)
    if bool(args.runs) == args.rescore:
        parser.error("give run directories or --rescore (not both)")
    torch.set_num_threads(1)
    if args.rescore:
        rescore(args.dest, args.episodes)
        return 0
    entries = []
    for run in args.runs:
        command = shlex.join(["python", "scripts/ship_policy.py", str(run), *(["--final"] if args.final else [])])
        entry = ship(run, args.dest, args.episodes, command, final=args.final)
        keys = ("file", "timesteps", "selected", "train_wall_time_s", "evaluation")
        print(json.dumps({k: entry[k] for k in keys}, indent=2))
        entries.append(entry)
        _update_manifest(args.dest, entries)
    return 0
