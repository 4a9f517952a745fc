"""Train an SB3 policy (SAC, PPO or TD3) on a SafeNav env, optionally shielded (the CBF filter in the loop).

The logic of ``scripts/train_rl.py`` (its command line is :func:`main`).

Usage::

    python scripts/train_rl.py --env SafeNav/Unicycle-v0 --algo sac --timesteps 40000 --seed 0 [--shielded]
        [--out DIR] [--resume] [--hparams '{"gamma": 0.98}'] [--eval-freq N] [--checkpoint-freq N]
        [--num-envs N]

The env stack, innermost first (the same at training, evaluation and deployment)::

    gym.make(env_id)          raw state obs, physical actions, TimeLimit
    CBFSafetyFilter           only with --shielded: filters the physical action with the CBF-QP
    EpisodeSuccess            info["is_success"] = came within --goal-radius of the goal
    NormalizeAction           the agent acts in [-1, 1]^nu
    ShapedObservation         angles -> cos/sin, goal - position appended, in the world and
                              in the heading frame
    Monitor                   training episode log (train_*.monitor.csv), true env returns
    GoalProgressReward        training only, with --progress-weight W > 0: progress shaping
                              W (d - d') of the goal distance (see _SHAPING_GAMMA), and with
                              --goal-bonus B > 0 a one-off B on entering the goal region

**Which action the agent is trained on with --shielded**: the *nominal* one, the
action the policy chose. SB3 stores the action it sampled in its rollout or
replay buffer, and this script leaves it so: the filter is part of the
environment from the agent's point of view (a state-dependent projection of its
action before the dynamics). That is a valid MDP for every algorithm, it is
exactly what the agent meets at deployment behind the same filter, and for PPO
it is the only correct choice: the log-probability of a *filtered* action under
the policy can be arbitrarily small (or, at a bound, the action can lie on the
tanh/clip boundary), which would blow up the importance ratios. Relabelling
with the filtered action would be sound for SAC/TD3 but would make the two
algorithm families train on different problems. ``config.json`` records this
as ``"trained_action": "nominal"``.

Artefacts in ``--out`` (written as the run goes, so an interrupted run keeps them):
``config.json`` (every setting, the seed, the exact command), ``learning_curve.csv``
(one row per periodic evaluation: timesteps, wall time, return, goal and safety
rate), ``evaluations.npz`` (SB3's EvalCallback log), ``train_*.monitor.csv``,
``checkpoints/`` (model + replay buffer + wall time), and at the end ``model.zip``
(the full SB3 model, for further training), ``policy.pt`` (the policy network
only, what inference needs) and ``result.json`` (wall time, final evaluation). The
policy of the best periodic evaluation (highest safety rate + goal rate, then
return) is kept as ``best_policy.pt`` with ``best.json``: RL curves on these
short tasks oscillate, and ``scripts/ship_policy.py`` ships the best one.

**Training envs.** By default a ``DummyVecEnv`` of ``n_envs`` single envs (``n_envs`` from
``--hparams``, else 1; see :attr:`TrainConfig.n_envs`), each the stack above
(:func:`agents.harness.rl_envs.make_env`, one ``train_<i>.monitor.csv`` each). With
``--num-envs N`` the training envs are the batched vector env ``gym.make_vec(env_id, N)``
with the same stack in vector form (:func:`agents.harness.rl_envs.make_vector_env`, one
``train.monitor.csv``), adapted to SB3 by :class:`wrappers.sb3.SB3VecEnv`: the same MDP,
observations, rewards and seeds, so ``--num-envs N`` and ``--hparams '{"n_envs": N}'`` train
the same PPO policy bit for bit, only faster (``results/DECISIONS.md#sb3-vector-env``).
Evaluation is always a single-env ``DummyVecEnv`` of the stack above.

``--resume`` continues from the newest checkpoint in ``--out`` (with the replay
buffer for SAC/TD3) until ``--timesteps`` in total. Same seed, same run, bit
for bit on the CPU when not resumed; a resumed run continues the model, buffer
and step counter but not the exact RNG streams, so it is statistically, not
bitwise, equal to an uninterrupted one.

Torch is limited to one thread (``--threads``): the networks are small, and the
machines this runs on are shared.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import shlex
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import gymnasium as gym
import numpy as np
import torch

import safe_nav_envs
from agents.harness.config_cli import add_config_arguments, config_from_args
from agents.harness.rl_envs import make_env, make_vector_env, observation_shaping

__all__ = [
    "ALGOS",
    "DEFAULT_HPARAMS",
    "TrainConfig",
    "main",
    "make_env",
    "make_vector_env",
    "parse_args",
    "set_silent_logger",
    "train",
]

Algo = Literal["sac", "ppo", "td3"]
ALGOS: tuple[str, ...] = get_args(Algo)

#: Per-algorithm defaults, tuned (in a few minutes of CPU) for the 40-60 step SafeNav episodes.
#: ``net_arch`` is kept small so that the shipped ``policy.pt`` stays far below 2 MB.
DEFAULT_HPARAMS: dict[str, dict[str, Any]] = {
    "sac": {
        "learning_rate": 3e-4,
        "buffer_size": 200_000,
        "learning_starts": 1_000,
        "batch_size": 256,
        "tau": 0.005,
        "gamma": 0.98,
        "train_freq": 1,
        "gradient_steps": 1,
        "lr_schedule": "constant",
        "net_arch": [64, 64],
    },
    "td3": {
        "learning_rate": 1e-3,
        "buffer_size": 200_000,
        "learning_starts": 1_000,
        "batch_size": 256,
        "gamma": 0.98,
        "train_freq": 1,
        "gradient_steps": 1,
        "action_noise_std": 0.2,
        "lr_schedule": "constant",
        "net_arch": [64, 64],
    },
    "ppo": {
        "n_envs": 8,
        "learning_rate": 3e-4,
        "n_steps": 256,
        "batch_size": 256,
        "n_epochs": 10,
        "gamma": 0.98,
        "gae_lambda": 0.95,
        "clip_range": 0.2,
        "ent_coef": 0.0,
        # Decay the step size linearly to 0: PPO's policy otherwise keeps oscillating at the end of the run.
        "lr_schedule": "linear",
        "net_arch": [64, 64],
    },
}

#: Discount of the progress shaping term ``W (d - gamma d')``. Exact policy invariance would use the
#: learner's gamma, but then every step also pays ``W (1 - gamma) d'`` for being *far* from the goal,
#: which at W = 5 outweighs the true per-step cost ``d dt``; with gamma = 1 the term is pure progress
#: ``W (d - d')`` and its sum telescopes to ``W (d_0 - d_T)``, aligned with the task's cost.
_SHAPING_GAMMA = 1.0

_CURVE_FIELDS = ("timesteps", "wall_time_s", "mean_return", "std_return", "mean_length", "goal_rate", "safety_rate")
_CKPT_PREFIX = "rl_model"


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines one training run (written to ``config.json``).

    Attributes:
        env_id: A registered SafeNav env id.
        algo: ``"sac"``, ``"ppo"`` or ``"td3"``.
        timesteps: Total environment steps (over all parallel envs).
        seed: Seed of the model, the training envs (``seed + i``) and the eval env (``seed + 10_000``).
        shielded: Train with the CBF safety filter in the loop (shielded training; the policy
            ships as ``*_shielded.pt``). Filtering at deployment is a separate choice.
        out: Output directory.
        hparams: Algorithm hyperparameters (defaults from :data:`DEFAULT_HPARAMS`, overridden by ``--hparams``).
        eval_freq: Evaluate every this many timesteps.
        n_eval_episodes: Episodes per periodic evaluation.
        checkpoint_freq: Checkpoint every this many timesteps.
        goal_radius: Goal reached when the distance to the goal is ``<=`` this at some step, m
            (``none``: the task profile's ``goal_radius``, as in every evaluation).
        progress_weight: Weight of the progress shaping on the training envs (0 = the env's own
            reward). Evaluation always uses the env's own reward.
        goal_bonus: One-off training reward for entering the goal region (``goal_radius``).
        threads: Torch intra-op threads.
        num_envs: Train on the batched vector env (``gym.make_vec``, :func:`make_vector_env`) with
            this many envs (``none``: a ``DummyVecEnv`` of single envs, the path of every shipped
            policy). PPO then collects from these envs (``n_envs`` becomes this number); SAC and
            TD3 take any number, but with ``N > 1`` each of their steps adds ``N`` transitions
            per gradient step (``train_freq`` counts vector steps): another algorithm than ``N = 1``.
        progress_bar: Show SB3's progress bar.
        command: The exact command line that started the run.
    """

    env_id: str
    algo: Algo
    timesteps: int
    seed: int = 0
    shielded: bool = False
    out: str = ""
    hparams: dict[str, Any] = field(default_factory=dict)
    eval_freq: int = 5_000
    n_eval_episodes: int = 20
    checkpoint_freq: int = 10_000
    goal_radius: float | None = None
    progress_weight: float = 0.0
    goal_bonus: float = 0.0
    threads: int = 1
    num_envs: int | None = None
    progress_bar: bool = True
    command: str = ""

    def __post_init__(self) -> None:
        safe_nav_envs.get_profile(self.env_id)  # raises ValueError naming the registered tasks
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; choose from {ALGOS}")
        for name in ("timesteps", "eval_freq", "n_eval_episodes", "checkpoint_freq", "threads"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not self.progress_weight >= 0:
            raise ValueError(f"progress_weight must be >= 0, got {self.progress_weight!r}")
        if not self.goal_bonus >= 0:
            raise ValueError(f"goal_bonus must be >= 0, got {self.goal_bonus!r}")
        if self.goal_radius is not None and not self.goal_radius > 0:
            raise ValueError(f"goal_radius must be > 0, got {self.goal_radius!r}")
        unknown = set(self.hparams) - set(DEFAULT_HPARAMS[self.algo])
        if unknown:
            known = sorted(DEFAULT_HPARAMS[self.algo])
            raise ValueError(f"unknown {self.algo} hparams {sorted(unknown)}; known: {known}")
        if self.num_envs is not None:
            if self.num_envs < 1:
                raise ValueError(f"num_envs must be >= 1 or none, got {self.num_envs!r}")
            if "n_envs" in self.hparams and int(self.hparams["n_envs"]) != self.num_envs:
                raise ValueError(f"hparams n_envs={self.hparams['n_envs']} contradicts num_envs={self.num_envs}")

    @property
    def n_envs(self) -> int:
        """Parallel training envs: ``num_envs``, else the ``n_envs`` of ``--hparams``, else 1.

        Not :data:`DEFAULT_HPARAMS`' PPO ``n_envs = 8``: this property never read the defaults,
        so every PPO run without ``n_envs`` in ``--hparams`` (all shipped PPO policies) trained
        on one env; kept so that their reproduce commands give the same runs, and
        ``config.json`` records the number used as ``train_envs``.
        """
        if self.num_envs is not None:
            return self.num_envs
        return int(self.hparams.get("n_envs", 1))


# --- environment -----------------------------------------------------------------
def _vec_env(cfg: TrainConfig, seed: int, monitor_prefix: str | None, n_envs: int, training: bool) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv

    def factory(i: int) -> Callable[[], gym.Env[Any, Any]]:
        path = None if monitor_prefix is None else f"{monitor_prefix}_{i}"
        weight = cfg.progress_weight if training else 0.0
        bonus = cfg.goal_bonus if training else 0.0
        return lambda: make_env(cfg.env_id, cfg.shielded, cfg.goal_radius, path, weight, _SHAPING_GAMMA, bonus)

    if training and cfg.num_envs is not None:  # the batched vector env; evaluation stays on single envs
        shaping = (cfg.progress_weight, _SHAPING_GAMMA, cfg.goal_bonus)
        venv = make_vector_env(cfg.env_id, n_envs, cfg.shielded, cfg.goal_radius, monitor_prefix, *shaping)
    else:
        venv = DummyVecEnv([factory(i) for i in range(n_envs)])
    venv.seed(seed)
    return venv


# --- model -----------------------------------------------------------------------
def _build_model(cfg: TrainConfig, venv: Any) -> Any:
    from stable_baselines3 import PPO, SAC, TD3
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.utils import LinearSchedule

    hp = {**DEFAULT_HPARAMS[cfg.algo], **cfg.hparams}
    net_arch = list(hp.pop("net_arch"))
    hp.pop("n_envs", None)
    schedule = hp.pop("lr_schedule", "constant")
    if schedule == "linear":
        hp["learning_rate"] = LinearSchedule(float(hp["learning_rate"]), 0.0, 1.0)
    elif schedule != "constant":
        raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {schedule!r}")
    common: dict[str, Any] = {"seed": cfg.seed, "device": "cpu", "verbose": 0}
    if cfg.algo == "sac":
        hp["buffer_size"] = min(int(hp["buffer_size"]), cfg.timesteps)  # never allocate more than the run fills
        return SAC("MlpPolicy", venv, policy_kwargs={"net_arch": net_arch}, **hp, **common)
    if cfg.algo == "td3":
        hp["buffer_size"] = min(int(hp["buffer_size"]), cfg.timesteps)
        nu = venv.action_space.shape[0]
        noise = NormalActionNoise(np.zeros(nu), float(hp.pop("action_noise_std")) * np.ones(nu))
        return TD3("MlpPolicy", venv, action_noise=noise, policy_kwargs={"net_arch": net_arch}, **hp, **common)
    policy_kwargs = {"net_arch": {"pi": net_arch, "vf": net_arch}}
    return PPO("MlpPolicy", venv, policy_kwargs=policy_kwargs, **hp, **common)


def _algo_class(algo: str) -> Any:
    from stable_baselines3 import PPO, SAC, TD3

    return {"sac": SAC, "ppo": PPO, "td3": TD3}[algo]


# --- callbacks -------------------------------------------------------------------
def _callbacks(cfg: TrainConfig, out: Path, eval_env: Any, wall_offset: float, t_start: float) -> list[Any]:
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback

    def wall() -> float:
        return wall_offset + time.perf_counter() - t_start

    class SafeNavEval(EvalCallback):
        """EvalCallback on a timestep schedule that also counts unsafe episodes and writes ``learning_curve.csv``.

        SB3 schedules by callback calls, which restart at 0 on resume; scheduling by
        ``num_timesteps`` keeps a resumed run's evaluations at the same steps.
        """

        def __init__(self, eval_env: Any, every: int, **kwargs: Any) -> None:
            super().__init__(eval_env, eval_freq=1, **kwargs)
            self._every = every
            self._next = every
            self._unsafe_now: dict[int, bool] = {}
            self._unsafe: list[bool] = []
            best = out / "best.json"
            self._best = tuple(json.loads(best.read_text())["score"]) if best.exists() else None

        def _on_training_start(self) -> None:
            self._next = (self.num_timesteps // self._every + 1) * self._every

        def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
            super()._log_success_callback(locals_, globals_)
            i, info = int(locals_["i"]), locals_["info"]
            self._unsafe_now[i] = self._unsafe_now.get(i, False) or bool(info.get("unsafe", False))
            if locals_["done"]:
                self._unsafe.append(self._unsafe_now.pop(i))

        def _on_step(self) -> bool:
            if self.num_timesteps < self._next:
                return True
            while self._next <= self.num_timesteps:
                self._next += self._every
            self._unsafe, self._unsafe_now = [], {}
            keep_going = super()._on_step()  # eval_freq=1: evaluates now
            returns = np.asarray(self.evaluations_results[-1], dtype=float)
            row = {
                "timesteps": self.num_timesteps,
                "wall_time_s": round(wall(), 3),
                "mean_return": float(returns.mean()),
                "std_return": float(returns.std()),
                "mean_length": float(np.mean(self.evaluations_length[-1])),
                "goal_rate": float(np.mean(self._is_success_buffer)) if self._is_success_buffer else float("nan"),
                "safety_rate": 1.0 - float(np.mean(self._unsafe)) if self._unsafe else float("nan"),
            }
            _append_curve(out / "learning_curve.csv", row)
            self.logger.record("eval/safety_rate", row["safety_rate"])
            rates = [0.0 if np.isnan(row[k]) else row[k] for k in ("safety_rate", "goal_rate")]
            score = (round(sum(rates), 6), row["mean_return"])
            if self._best is None or score > self._best:
                self._best = score
                self.model.policy.save(str(out / "best_policy.pt"))
                _write_json(out / "best.json", {**row, "score": list(score), "criterion": "safety+goal, then return"})
            return keep_going

    class Checkpoint(CheckpointCallback):
        """CheckpointCallback on a timestep schedule that also records the cumulative wall time."""

        def __init__(self, every: int, **kwargs: Any) -> None:
            super().__init__(save_freq=1, **kwargs)
            self._every = every
            self._next = every

        def _on_training_start(self) -> None:
            self._next = (self.num_timesteps // self._every + 1) * self._every

        def _on_step(self) -> bool:
            if self.num_timesteps < self._next:
                return True
            while self._next <= self.num_timesteps:
                self._next += self._every
            keep_going = super()._on_step()  # save_freq=1: saves now
            _write_json(self._checkpoint_path("state_", extension="json"), _ckpt_state(self.num_timesteps, wall()))
            return keep_going

    class LogWall(BaseCallback):
        """Record the wall time in SB3's logger (shows next to fps)."""

        def _on_step(self) -> bool:
            self.logger.record("time/wall_time_s", wall())
            return True

    evaluator = SafeNavEval(
        eval_env,
        every=cfg.eval_freq,
        n_eval_episodes=cfg.n_eval_episodes,
        log_path=str(out),
        best_model_save_path=None,
        deterministic=True,
        verbose=0,
    )
    checkpoint = Checkpoint(
        every=cfg.checkpoint_freq,
        save_path=str(out / "checkpoints"),
        name_prefix=_CKPT_PREFIX,
        save_replay_buffer=cfg.algo in ("sac", "td3"),
        verbose=0,
    )
    return [evaluator, checkpoint, LogWall()]


def _ckpt_state(num_timesteps: int, wall_time_s: float) -> dict[str, Any]:
    return {"num_timesteps": int(num_timesteps), "wall_time_s": round(float(wall_time_s), 3)}


def _append_curve(path: Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=_CURVE_FIELDS)
        if new:
            writer.writeheader()
        writer.writerow(row)


def _truncate_curve(path: Path, max_timesteps: int) -> None:
    """Drop learning-curve rows past the checkpoint a resumed run restarts from (no duplicates)."""
    if not path.exists():
        return
    with path.open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if int(float(r["timesteps"])) <= max_timesteps]
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=_CURVE_FIELDS)
        writer.writeheader()
        writer.writerows(rows)


def _write_json(path: str | Path, data: dict[str, Any]) -> None:
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    tmp.replace(path)  # atomic: an interrupted write never leaves half a file


def latest_checkpoint(out: Path) -> tuple[int, Path] | None:
    """The newest ``checkpoints/rl_model_<steps>_steps.zip`` in ``out`` as ``(steps, path)``, or None."""
    best: tuple[int, Path] | None = None
    for p in (out / "checkpoints").glob(f"{_CKPT_PREFIX}_*_steps.zip"):
        m = re.fullmatch(rf"{_CKPT_PREFIX}_(\d+)_steps\.zip", p.name)
        if m and (best is None or int(m.group(1)) > best[0]):
            best = (int(m.group(1)), p)
    return best


def _save_checkpoint(model: Any, out: Path, wall_time_s: float) -> None:
    ckpt = out / "checkpoints"
    ckpt.mkdir(parents=True, exist_ok=True)
    n = model.num_timesteps
    model.save(ckpt / f"{_CKPT_PREFIX}_{n}_steps.zip")
    if hasattr(model, "replay_buffer") and model.replay_buffer is not None:
        model.save_replay_buffer(ckpt / f"{_CKPT_PREFIX}_replay_buffer_{n}_steps.pkl")
    _write_json(ckpt / f"{_CKPT_PREFIX}_state_{n}_steps.json", _ckpt_state(n, wall_time_s))


# --- training --------------------------------------------------------------------
def _transform_spec(env_id: str) -> dict[str, Any]:
    env = gym.make(env_id)
    try:
        shaping = observation_shaping(env)
        return {
            "observation": {
                "angle_indices": list(shaping.angle_indices),
                "position_indices": list(shaping.position_indices),
                "body_frame_angle": shaping.body_frame_angle,
            },
            "goal": env.unwrapped.task.goal.tolist(),  # type: ignore[attr-defined]
            "action_low": np.asarray(env.action_space.low, dtype=np.float64).tolist(),  # type: ignore[attr-defined]
            "action_high": np.asarray(env.action_space.high, dtype=np.float64).tolist(),  # type: ignore[attr-defined]
            "action_normalized": True,
        }
    finally:
        env.close()


def _used_envs(cfg: TrainConfig) -> dict[str, Any]:
    """``{"n_envs": cfg.n_envs}`` for an algorithm whose hyperparameters name ``n_envs`` (PPO): what was used."""
    return {"n_envs": cfg.n_envs} if "n_envs" in DEFAULT_HPARAMS[cfg.algo] else {}


def _vector_hparams(cfg: TrainConfig) -> dict[str, Any]:
    """PPO's ``n_envs`` is ``num_envs`` on the vector path."""
    return {"n_envs": cfg.num_envs} if cfg.num_envs is not None and "n_envs" in DEFAULT_HPARAMS[cfg.algo] else {}


def _env_stack(cfg: TrainConfig, vector: bool) -> list[str]:
    """The wrappers of :func:`make_env` (``vector``: of :func:`make_vector_env`), innermost first."""
    names = ["CBFSafetyFilter", "EpisodeSuccess", "NormalizeAction", "ShapedObservation", "Monitor"]
    prefix = "Vector" if vector else ""
    stack = ["gym.make_vec (SafeNavVectorEnv, SAME_STEP)" if vector else "gym.make"]
    stack += [prefix + name for name in names if cfg.shielded or name != "CBFSafetyFilter"]
    if cfg.progress_weight > 0 or cfg.goal_bonus > 0:
        stack.append(f"{prefix}GoalProgressReward (training envs only)")
    return [*stack, "SB3VecEnv"] if vector else stack


def set_silent_logger(model: Any) -> None:
    """Give an SB3 ``model`` a logger without outputs, before its ``learn()``.

    ``verbose=0`` writes no SB3 log, but ``learn()`` would still make an empty
    ``<tempdir>/SB3-<time>`` folder per call for its default logger; a logger
    without outputs makes none.
    """
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))


def train(cfg: TrainConfig, resume: bool = False) -> dict[str, Any]:
    """Run (or resume) one training run and write its artefacts to ``cfg.out``.

    Args:
        cfg: The run configuration.
        resume: Continue from the newest checkpoint in ``cfg.out`` (start fresh if there is none).

    Returns:
        The content of ``result.json``.

    Raises:
        FileExistsError: If ``cfg.out`` already holds a run and ``resume`` is False.
        ValueError: If resuming a run whose env, algo, seed, shielding, hparams, reward shaping or num_envs differ.
    """
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    config_path = out / "config.json"
    ckpt = latest_checkpoint(out) if resume else None
    if config_path.exists() and not resume:
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    if resume and config_path.exists():
        old = json.loads(config_path.read_text())
        old["hparams"] = old.get("hparams_overrides", {})  # compare what the user set, not the merged defaults
        if "shielded" not in old and "cbf" in old:
            old["shielded"] = old["cbf"]  # a run written before the rename stored the flag as "cbf"
        for key in ("env_id", "algo", "seed", "shielded", "hparams", "progress_weight", "goal_bonus", "num_envs"):
            if old.get(key) != getattr(cfg, key):
                raise ValueError(f"cannot resume: {key} was {old.get(key)!r}, now {getattr(cfg, key)!r}")
    out.mkdir(parents=True, exist_ok=True)

    config = {
        **asdict(cfg),
        # The settings used: n_envs is the number of training envs (not DEFAULT_HPARAMS' 8, issue 24 item 11).
        "hparams": {**DEFAULT_HPARAMS[cfg.algo], **cfg.hparams, **_vector_hparams(cfg), **_used_envs(cfg)},
        "trained_action": "nominal" if cfg.shielded else "executed",
        "train_envs": cfg.n_envs,
        "env_stack": _env_stack(cfg, vector=False),
        **({"train_env_stack": _env_stack(cfg, vector=True)} if cfg.num_envs is not None else {}),
        "transform": _transform_spec(cfg.env_id),
        "versions": _versions(),
    }
    config["hparams_overrides"] = cfg.hparams
    if resume and config_path.exists():
        config["resumed_commands"] = [*json.loads(config_path.read_text()).get("resumed_commands", []), cfg.command]
        config["command"] = json.loads(config_path.read_text()).get("command", cfg.command)
    _write_json(config_path, config)

    venv = _vec_env(cfg, cfg.seed, str(out / "train"), cfg.n_envs, training=True)
    eval_env = _vec_env(cfg, cfg.seed + 10_000, None, 1, training=False)
    wall_offset = 0.0
    if ckpt is not None:
        steps, path = ckpt
        model = _algo_class(cfg.algo).load(path, env=venv, device="cpu")
        buffer = path.with_name(f"{_CKPT_PREFIX}_replay_buffer_{steps}_steps.pkl")
        if buffer.exists():
            model.load_replay_buffer(buffer)
        state = path.with_name(f"{_CKPT_PREFIX}_state_{steps}_steps.json")
        if state.exists():
            wall_offset = float(json.loads(state.read_text())["wall_time_s"])
        _truncate_curve(out / "learning_curve.csv", steps)
        print(f"resuming from {path} at {steps} timesteps (replay buffer: {buffer.exists()})", flush=True)
    else:
        model = _build_model(cfg, venv)
        for stale in ("learning_curve.csv", "best.json", "best_policy.pt"):
            (out / stale).unlink(missing_ok=True)
    set_silent_logger(model)
    remaining = cfg.timesteps - model.num_timesteps
    t_start = time.perf_counter()
    interrupted = False
    if remaining > 0:
        callbacks = _callbacks(cfg, out, eval_env, wall_offset, t_start)
        try:
            with warnings.catch_warnings():
                # The vector training env and the single-env evaluation differ in type on purpose (one stack).
                warnings.filterwarnings("ignore", message="Training and eval env are not of the same type")
                model.learn(
                    total_timesteps=remaining,
                    callback=callbacks,
                    reset_num_timesteps=ckpt is None,
                    progress_bar=cfg.progress_bar,
                )
        except KeyboardInterrupt:
            interrupted = True  # keep what was learned: checkpoint it, then report
    wall_time = wall_offset + time.perf_counter() - t_start
    _save_checkpoint(model, out, wall_time)
    if interrupted:
        print(f"interrupted at {model.num_timesteps} timesteps; checkpoint saved, rerun with --resume", flush=True)
        raise KeyboardInterrupt
    model.save(out / "model.zip")
    model.policy.save(str(out / "policy.pt"))  # policy weights + constructor args only: no optimizer, no buffer
    result = {
        "num_timesteps": int(model.num_timesteps),
        "train_wall_time_s": round(wall_time, 2),
        "last_eval": _last_curve_row(out / "learning_curve.csv"),
        "policy_file": "policy.pt",
        "policy_bytes": (out / "policy.pt").stat().st_size,
    }
    _write_json(out / "result.json", result)
    venv.close()
    eval_env.close()
    return result


def _last_curve_row(path: Path) -> dict[str, float] | None:
    if not path.exists():
        return None
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k: float(v) for k, v in rows[-1].items()} if rows else None


def _versions() -> dict[str, str]:
    import stable_baselines3

    return {
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "gymnasium": gym.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "numpy": np.__version__,
    }


# --- command line ----------------------------------------------------------------
def parse_args(argv: Sequence[str] | None = None) -> tuple[TrainConfig, bool]:
    """Parse the command line into a :class:`TrainConfig` and the resume flag.

    The options of :class:`TrainConfig`'s fields, their defaults and help come from the
    dataclass itself (:func:`agents.harness.config_cli.add_config_arguments`); ``--out``
    (whose default depends on other options), ``--hparams`` (JSON), ``--no-progress`` and
    ``--resume`` are plain options.

    Raises:
        SystemExit: Status 2 on a bad argument, naming it (argparse's convention).
    """
    parser = argparse.ArgumentParser(
        description=(__doc__ or "").split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_config_arguments(
        parser,
        TrainConfig,
        exclude=("out", "hparams", "progress_bar", "command"),
        flags={"env_id": ("--env", "--env-id"), "n_eval_episodes": ("--eval-episodes", "--n-eval-episodes")},
        choices={"env_id": [p.id for p in safe_nav_envs.profiles()]},
    )
    parser.add_argument("--out", default=None, help="output dir (default runs/rl/<env>_<algo>[_shielded]_s<seed>)")
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    parser.add_argument("--hparams", default="{}", help="JSON dict overriding the algorithm defaults")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args(argv)
    try:
        hparams = json.loads(args.hparams)
    except json.JSONDecodeError as err:
        parser.error(f"--hparams is not valid JSON: {err}")
    if not isinstance(hparams, dict):
        parser.error("--hparams must be a JSON object")
    argv_list = list(sys.argv[1:] if argv is None else argv)
    suffix = "_shielded" if args.shielded else ""
    short = safe_nav_envs.get_profile(args.env_id).short
    default_out = os.path.join("runs", "rl", f"{short}_{args.algo}{suffix}_s{args.seed}")
    cfg = config_from_args(
        TrainConfig,
        args,
        parser=parser,
        out=args.out or default_out,
        hparams=hparams,
        progress_bar=not args.no_progress,
        command=shlex.join(["python", "scripts/train_rl.py", *argv_list]),
    )
    return cfg, bool(args.resume)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    try:
        cfg, resume = parse_args(argv)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        result = train(cfg, resume=resume)
    except (FileExistsError, ValueError, RuntimeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    print(json.dumps(result, indent=2))
    return 0
