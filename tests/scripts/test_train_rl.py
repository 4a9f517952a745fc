"""End-to-end tests of ``scripts/train_rl.py`` (tiny budgets) and ``scripts/ship_policy.py``."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401 - registers the envs
from agents import load_policy, load_run
from agents.harness import shipping, training

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "train_rl.py"
#: The script as a process (the slow tier's runs; the default tier calls ``training.main`` in-process).
COMMAND = (sys.executable, str(SCRIPT))
TINY_SAC = ["--hparams", json.dumps({"learning_starts": 100, "batch_size": 32})]


def _curve_steps(out: Path) -> list[int]:
    with (out / "learning_curve.csv").open(newline="") as fh:
        return [int(row["timesteps"]) for row in csv.DictReader(fh)]


def test_sac_run_writes_its_artefacts_and_resumes(tmp_path: Path, entry_point: Any) -> None:
    """A run's artefacts, then a resume from its last checkpoint before the end (an interruption).

    The slow tier's run, as a process: 600 steps (evaluations every 300, checkpoints every 200); the
    default tier's, in-process: half of each.
    """
    total = 600 if entry_point.real_process else 300
    every, last = total // 3, 2 * total // 3  # checkpoints; the last one before the end
    out = tmp_path / "run"
    common = ["--env", "SafeNav/Unicycle-v0", "--algo", "sac", "--timesteps", str(total), "--seed", "3"]
    common += ["--out", str(out), "--eval-freq", str(total // 2), "--eval-episodes", "2"]
    common += ["--checkpoint-freq", str(every), "--no-progress", *TINY_SAC]
    done = entry_point(COMMAND, training.main, *common, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr

    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == 3 and config["algo"] == "sac" and config["shielded"] is False
    assert config["command"].startswith("python scripts/train_rl.py --env SafeNav/Unicycle-v0")
    assert config["hparams"]["batch_size"] == 32
    for name in ("model.zip", "policy.pt", "best_policy.pt", "best.json", "result.json", "evaluations.npz"):
        assert (out / name).exists(), name
    assert _curve_steps(out) == [total // 2, total]
    ckpt = out / "checkpoints"
    assert (ckpt / f"rl_model_{last}_steps.zip").exists()
    assert (ckpt / f"rl_model_replay_buffer_{last}_steps.pkl").exists()
    assert json.loads((ckpt / f"rl_model_state_{last}_steps.json").read_text())["num_timesteps"] == last
    assert (out / "policy.pt").stat().st_size < 2_000_000

    # A second run into the same directory without --resume is refused (checked in-process: cheaper).
    with pytest.raises(FileExistsError, match="--resume"):
        train_rl = training
        train_rl.train(train_rl.parse_args(common)[0])

    # Simulate an interruption after the last checkpoint before the end, then resume.
    for p in [out / "model.zip", out / "result.json", *ckpt.glob(f"*_{total}_steps.*")]:
        p.unlink()
    resumed = entry_point(COMMAND, training.main, *common, "--resume", cwd=ROOT, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming from" in resumed.stdout and f"at {last} timesteps (replay buffer: True)" in resumed.stdout
    result = json.loads((out / "result.json").read_text())
    assert result["num_timesteps"] == total
    assert _curve_steps(out) == [total // 2, total]  # the row past the checkpoint was replaced, not duplicated
    config = json.loads((out / "config.json").read_text())
    assert len(config["resumed_commands"]) == 1 and config["command"].startswith("python scripts/train_rl.py")

    # The run directory loads as an agent in the raw env's box.
    env = gym.make("SafeNav/Unicycle-v0")
    agent = load_run(out, env=env)
    obs, _ = env.reset(seed=0)
    assert env.action_space.contains(agent.act(obs))


def test_ppo_shielded_run_on_the_quadrotor(tmp_path: Path, entry_point: Any) -> None:
    out = tmp_path / "ppo"
    hp = json.dumps({"n_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 1})
    done = entry_point(
        COMMAND, training.main,
        "--env", "SafeNav/QuadrotorRoom-v0", "--algo", "ppo", "--timesteps", "256", "--seed", "0", "--shielded",
        "--out", str(out), "--eval-freq", "128", "--eval-episodes", "1", "--checkpoint-freq", "128",
        "--progress-weight", "2", "--no-progress", "--hparams", hp, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    config = json.loads((out / "config.json").read_text())
    assert config["trained_action"] == "nominal"
    assert "CBFSafetyFilter" in config["env_stack"]
    assert config["progress_weight"] == 2.0
    assert _curve_steps(out) == [128, 256]
    assert (out / "train_1.monitor.csv").exists()  # one monitor file per parallel env
    assert not list((out / "checkpoints").glob("*replay_buffer*"))  # on-policy: no buffer


@pytest.mark.slow
def test_a_ppo_run_records_the_env_count_it_trained_with(tmp_path: Path, real_process: Any) -> None:
    """Issue 24, item 11: without n_envs PPO trains from one env, and config.json says 1, not the default's 8."""
    out = tmp_path / "ppo"
    hp = json.dumps({"n_steps": 64, "batch_size": 64, "n_epochs": 1})
    done = real_process(
        COMMAND, training.main,
        "--env", "SafeNav/Unicycle-v0", "--algo", "ppo", "--timesteps", "64", "--seed", "0", "--out", str(out),
        "--eval-freq", "64", "--eval-episodes", "1", "--checkpoint-freq", "64", "--no-progress", "--hparams", hp,
        cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    config = json.loads((out / "config.json").read_text())
    assert config["train_envs"] == config["hparams"]["n_envs"] == 1
    assert (out / "train_0.monitor.csv").exists() and not (out / "train_1.monitor.csv").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--algo", "a2c"], "invalid choice"),
        (["--hparams", '{"nope": 1}'], "unknown sac hparams"),
        (["--hparams", "[1]"], "JSON object"),
        (["--timesteps", "0"], "timesteps must be > 0"),
        (["--progress-weight", "-1"], "progress_weight must be >= 0"),
    ],
)
def test_bad_arguments_fail_with_a_clear_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    train_rl = training
    base = {"--env": "SafeNav/Unicycle-v0", "--algo": "sac", "--timesteps": "100", "--out": str(tmp_path / "x")}
    for key, value in zip(args[::2], args[1::2], strict=True):
        base[key] = value
    try:
        code = train_rl.main([t for kv in base.items() for t in kv])
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    assert code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_same_seed_same_policy_bit_for_bit(tmp_path: Path) -> None:
    train_rl = training
    weights = []
    for name in ("a", "b"):
        argv = ["--env", "SafeNav/Unicycle-v0", "--algo", "sac", "--timesteps", "300", "--seed", "7"]
        argv += ["--out", str(tmp_path / name), "--eval-freq", "300", "--eval-episodes", "1", "--no-progress"]
        argv += TINY_SAC
        cfg, resume = train_rl.parse_args(argv)
        train_rl.train(cfg, resume=resume)
        weights.append(torch.load(tmp_path / name / "policy.pt", weights_only=False)["state_dict"])
    assert weights[0].keys() == weights[1].keys()
    for key in weights[0]:
        assert torch.equal(weights[0][key], weights[1][key]), key


def test_ship_policy_writes_a_manifest_that_load_policy_reads(tmp_path: Path) -> None:
    train_rl = training
    ship_policy = shipping
    run = tmp_path / "run"
    argv = ["--env", "SafeNav/Unicycle-v0", "--algo", "sac", "--timesteps", "200", "--out", str(run)]
    argv += ["--eval-freq", "200", "--eval-episodes", "1", "--no-progress", *TINY_SAC]
    cfg, _ = train_rl.parse_args(argv)
    train_rl.train(cfg)
    dest = tmp_path / "policies"
    assert ship_policy.main([str(run), "--dest", str(dest), "--episodes", "3"]) == 0
    manifest = json.loads((dest / "manifest.json").read_text())
    (entry,) = manifest["policies"]
    assert entry["file"] == "unicycle_sac.pt" and entry["timesteps"] == 200
    assert entry["evaluation"]["unfiltered"]["episodes"] == 3
    assert entry["selected"]["which"] == "best periodic evaluation"
    assert entry["evaluation"]["filtered"]["safety_rate"] == 100.0
    # The scores are the episode core's, on the comparison's env (episode_seed starts, the env's own cost).
    assert entry["evaluation"]["terminate_on_collision"] is False
    assert ship_policy.main(["--rescore", "--dest", str(dest), "--episodes", "2"]) == 0
    (rescored,) = json.loads((dest / "manifest.json").read_text())["policies"]
    assert rescored["evaluation"]["unfiltered"]["episodes"] == 2 and rescored["sha256"] == entry["sha256"]
    assert rescored["reproduce"][-1].endswith("--rescore --episodes 2")
    agent = load_policy("sac", "SafeNav/Unicycle-v0", directory=dest)
    obs, _ = gym.make("SafeNav/Unicycle-v0").reset(seed=0)
    assert np.all(np.abs(agent.act(obs)) <= 4.0)


def test_the_cli_takes_its_defaults_from_train_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import dataclasses

    train_rl = training
    base = ["--env", "SafeNav/Unicycle-v0", "--algo", "ppo", "--timesteps", "10"]
    cfg, resume = train_rl.parse_args(base)
    defaults = train_rl.TrainConfig("SafeNav/Unicycle-v0", "ppo", 10)
    for f in dataclasses.fields(defaults):
        if f.name not in ("out", "command"):
            assert getattr(cfg, f.name) == getattr(defaults, f.name), f.name
    assert not resume and cfg.out == str(Path("runs", "rl", "unicycle_ppo_s0"))
    shielded, _ = train_rl.parse_args([*base, "--shielded"])
    assert shielded.shielded and shielded.out == str(Path("runs", "rl", "unicycle_ppo_shielded_s0"))
    with pytest.raises(SystemExit):  # the old flag is gone: --cbf means deployment filtering elsewhere
        train_rl.parse_args([*base, "--cbf"])
    assert "unrecognized arguments: --cbf" in capsys.readouterr().err
