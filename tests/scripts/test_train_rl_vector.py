"""``scripts/train_rl.py --num-envs``: the vector-env training stack equals the DummyVecEnv one, and a tiny run."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import DummyVecEnv

import safe_nav_envs  # noqa: F401 - registers the envs
from agents.harness import training
from agents.harness.rl_envs import make_env, make_vector_env

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "train_rl.py"
TINY_PPO = {"n_steps": 64, "batch_size": 64, "n_epochs": 2}




def _same(a: Any, b: Any, path: str) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (path, sorted(set(a) ^ set(b)))
        for key in a:
            if key not in ("t", "cbf_solve_time"):  # wall-clock times (the monitor's, the filter call's)
                _same(a[key], b[key], f"{path}/{key}")
    elif isinstance(a, np.ndarray) and a.dtype == np.float32:
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6, err_msg=path)  # the brief's bound; bitwise here
    else:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=path)


@pytest.mark.parametrize(
    ("env_id", "shielded", "weight", "bonus"),
    [
        ("SafeNav/Unicycle-v0", False, 5.0, 2.0),
        ("SafeNav/QuadrotorRoom-v0", False, 5.0, 2.0),
        ("SafeNav/Unicycle-v0", False, 0.0, 0.0),
        ("SafeNav/Unicycle-v0", True, 5.0, 2.0),  # VectorCBFSafetyFilter vs CBFSafetyFilter
        ("SafeNav/QuadrotorRoom-v0", True, 5.0, 2.0),
    ],
)
@pytest.mark.slow
def test_vector_stack_equals_dummy_vec_env_of_make_env(
    env_id: str, shielded: bool, weight: float, bonus: float
) -> None:
    n, seed = 4, 3
    dummy = DummyVecEnv([lambda: make_env(env_id, shielded, None, None, weight, 1.0, bonus) for _ in range(n)])
    vec = make_vector_env(env_id, n, shielded, None, None, weight, 1.0, bonus)
    assert (vec.observation_space, vec.action_space) == (dummy.observation_space, dummy.action_space)
    for env in (dummy, vec):
        env.seed(seed)
    _same(dummy.reset(), vec.reset(), "reset")
    rng = np.random.default_rng(0)
    episodes = 0
    for step in range(300):
        actions = rng.uniform(-1, 1, (n, dummy.action_space.shape[0])).astype(np.float32)
        (o1, r1, d1, i1), (o2, r2, d2, i2) = dummy.step(actions), vec.step(actions)
        _same(o1, o2, f"{step}/obs")
        assert r1.dtype == r2.dtype == np.float32
        np.testing.assert_array_equal(r1, r2, err_msg=f"{step}/rewards")
        np.testing.assert_array_equal(d1, d2, err_msg=f"{step}/dones")
        for i in range(n):
            # terminal_observation, TimeLimit.truncated, is_success, episode (r, l), reward_unshaped, ...
            _same(i1[i], i2[i], f"{step}/info{i}")
            _same(dummy.reset_infos[i], vec.reset_infos[i], f"{step}/reset_info{i}")
        episodes += int(d1.sum())
    assert episodes >= 10  # many episode ends (and autoresets) were compared
    vec.close()
    dummy.close()


@pytest.mark.parametrize("shielded", [False, True])
def test_num_envs_trains_the_same_ppo_policy_as_n_envs(tmp_path: Path, shielded: bool) -> None:
    train_rl = training
    weights = []
    for name, extra in (("dummy", {"n_envs": 2}), ("vector", {})):
        argv = ["--env", "SafeNav/QuadrotorRoom-v0", "--algo", "ppo", "--timesteps", "256", "--seed", "1"]
        argv += ["--shielded"] if shielded else []
        argv += ["--out", str(tmp_path / name), "--eval-freq", "256", "--eval-episodes", "1", "--no-progress"]
        argv += ["--progress-weight", "5", "--goal-bonus", "2", "--hparams", json.dumps({**TINY_PPO, **extra})]
        argv += ["--num-envs", "2"] if name == "vector" else []
        cfg, resume = train_rl.parse_args(argv)
        train_rl.train(cfg, resume=resume)
        weights.append(torch.load(tmp_path / name / "policy.pt", weights_only=False)["state_dict"])
    for key in weights[0]:
        assert torch.equal(weights[0][key], weights[1][key]), key


def test_num_envs_run_writes_its_config_and_resumes(tmp_path: Path, entry_point: Any) -> None:
    """The script's run (the slow tier's: as a process; the default tier's: ``training.main`` in-process)."""
    out = tmp_path / "run"
    args = ["--env", "SafeNav/Unicycle-v0", "--algo", "ppo", "--timesteps", "256"]
    args += ["--num-envs", "2", "--out", str(out), "--eval-freq", "128", "--eval-episodes", "1"]
    args += ["--checkpoint-freq", "128", "--progress-weight", "2", "--no-progress", "--hparams", json.dumps(TINY_PPO)]

    def run(*extra: str) -> Any:
        return entry_point((sys.executable, str(SCRIPT)), training.main, *args, *extra, cwd=ROOT, timeout=300)

    done = run()
    assert done.returncode == 0, done.stderr
    config = json.loads((out / "config.json").read_text())
    assert config["num_envs"] == 2 and config["train_envs"] == 2 and config["hparams"]["n_envs"] == 2
    assert config["train_env_stack"][0].startswith("gym.make_vec") and config["train_env_stack"][-1] == "SB3VecEnv"
    assert "VectorGoalProgressReward (training envs only)" in config["train_env_stack"]
    with (out / "learning_curve.csv").open(newline="") as fh:
        assert [int(row["timesteps"]) for row in csv.DictReader(fh)] == [128, 256]
    episodes = (out / "train.monitor.csv").read_text().splitlines()
    assert episodes[1] == "r,l,t,is_success" and len(episodes) > 2  # one SB3 monitor file for all envs

    for p in [out / "model.zip", out / "result.json", *(out / "checkpoints").glob("*_256_steps.*")]:
        p.unlink()  # an interruption after the 128-step checkpoint
    resumed = run("--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert "at 128 timesteps" in resumed.stdout
    assert json.loads((out / "result.json").read_text())["num_timesteps"] == 256
    assert len((out / "train.monitor.csv").read_text().splitlines()) > len(episodes)  # appended, not replaced
    changed = run("--resume", "--num-envs", "4")
    assert changed.returncode == 2 and "cannot resume: num_envs was 2, now 4" in changed.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--num-envs", "0"], "num_envs must be >= 1"),
        (["--num-envs", "2", "--hparams", '{"n_envs": 4}'], "contradicts num_envs=2"),
    ],
)
def test_bad_num_envs_fail_with_a_clear_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    train_rl = training
    argv = ["--env", "SafeNav/Unicycle-v0", "--algo", "ppo", "--timesteps", "100", "--out", str(tmp_path / "x"), *args]
    try:
        code = train_rl.main(argv)
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    assert code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_training_run_leaves_no_sb3_folder_in_the_temp_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """SB3's default logger makes an empty ``tempdir/SB3-<time>`` folder per ``learn()``; training sets its own."""
    import tempfile

    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    argv = ["--env", "SafeNav/Unicycle-v0", "--algo", "ppo", "--timesteps", "64", "--seed", "0", "--no-progress"]
    argv += ["--out", str(tmp_path / "run"), "--eval-freq", "64", "--eval-episodes", "1"]
    argv += ["--hparams", json.dumps({**TINY_PPO, "n_steps": 32, "batch_size": 32, "n_envs": 2})]
    cfg, resume = training.parse_args(argv)
    training.train(cfg, resume=resume)
    assert (tmp_path / "run" / "policy.pt").exists()
    assert not list(temp.glob("SB3-*"))
