"""Tests for the RL policy agent (``agents.policy``) and the shipped policies."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401 - registers the envs
from agents import Agent, PolicyAgent, PolicySpec, list_policies, load_policy
from agents.harness.episodes import evaluate
from agents.harness.training import set_silent_logger
from agents.policy import MANIFEST, _policies_dir
from wrappers import NormalizeAction, ObservationShaping, ShapedObservation, denormalize_action

ENV_IDS = ["SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"]
SHIPPED = list_policies()
EXPECTED = {(a, e, c) for a in ("sac", "ppo") for e in ENV_IDS for c in (False, True)}


def _training_env(env_id: str) -> gym.Env:
    env = gym.make(env_id)
    task = env.unwrapped.task
    shaping = PolicySpec.for_env(env).shaping  # the training script's shaping (body-frame goal included)
    assert shaping == ObservationShaping(task.angle_indices, (0, 1), body_frame_angle=2)
    return ShapedObservation(NormalizeAction(env), shaping, lambda: task.goal.numpy())


@pytest.fixture(scope="module", params=ENV_IDS)
def tiny_model(request: pytest.FixtureRequest) -> tuple[str, Any]:
    """A PPO model trained for a few hundred steps on the shaped, normalised env."""
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    env_id = request.param
    model = PPO("MlpPolicy", _training_env(env_id), n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu")
    set_silent_logger(model)  # no empty <tempdir>/SB3-<time> folder
    model.learn(256)
    return env_id, model


def _run_episode(agent: Agent, env: gym.Env, seed: int) -> list[np.ndarray]:
    obs, info = env.reset(seed=seed)
    agent.reset(seed=seed)
    actions, done = [], False
    while not done:
        action = agent.act(obs, info)
        assert env.action_space.contains(action), action
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    return actions


# --- the adapter -------------------------------------------------------------------------
def test_adapter_applies_the_training_transforms(tiny_model: tuple[str, Any]) -> None:
    env_id, model = tiny_model
    env = gym.make(env_id)
    agent = PolicyAgent.for_env(model, env)
    assert isinstance(agent, Agent)
    shaped = _training_env(env_id)
    raw, _ = env.reset(seed=5)
    obs, _ = shaped.reset(seed=5)
    np.testing.assert_array_equal(agent.observe(raw), obs)
    box = env.action_space
    expected = denormalize_action(model.predict(obs, deterministic=True)[0], box.low, box.high)
    action = agent.act(raw)
    assert action.shape == env.action_space.shape and action.dtype == env.action_space.dtype
    np.testing.assert_allclose(action, expected.astype(np.float32))


def test_adapter_is_deterministic_and_stays_in_the_box(tiny_model: tuple[str, Any]) -> None:
    env_id, model = tiny_model
    env = gym.make(env_id)
    agent = PolicyAgent.for_env(model, env)
    first = _run_episode(agent, env, seed=1)
    second = _run_episode(agent, env, seed=1)
    np.testing.assert_array_equal(np.array(first), np.array(second))


def test_stochastic_adapter_repeats_after_reset_with_the_same_seed(tiny_model: tuple[str, Any]) -> None:
    env_id, model = tiny_model
    env = gym.make(env_id)
    agent = PolicyAgent.for_env(model, env, deterministic=False)
    first = _run_episode(agent, env, seed=2)
    second = _run_episode(agent, env, seed=2)
    np.testing.assert_array_equal(np.array(first), np.array(second))
    deterministic = _run_episode(PolicyAgent.for_env(model, env), env, seed=2)
    assert len(first) != len(deterministic) or not np.array_equal(np.array(first), np.array(deterministic))


def test_adapter_drops_into_the_evaluation_loop(tiny_model: tuple[str, Any]) -> None:
    env_id, model = tiny_model
    env = gym.make(env_id)
    summary = evaluate(PolicyAgent.for_env(model, env), env, n_episodes=2, seed=0).summary
    assert summary.n_episodes == 2 and np.isfinite(summary.cost_all)


class _Constant:
    """Any object with SB3's predict: returns a fixed normalised action."""

    def __init__(self, action: np.ndarray) -> None:
        self.action = action
        self.seen: list[np.ndarray] = []

    def predict(self, observation: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, None]:
        self.seen.append(observation)
        return self.action, None


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_normalised_extremes_are_the_exact_box_bounds(env_id: str) -> None:
    env = gym.make(env_id)
    nu = env.action_space.shape[0]
    obs, _ = env.reset(seed=0)
    for sign, bound in ((1.0, env.action_space.high), (-1.0, env.action_space.low)):
        agent = PolicyAgent.for_env(_Constant(sign * np.ones(nu, dtype=np.float32)), env)
        np.testing.assert_array_equal(agent.act(obs), bound)
    # SB3 squashes/clips, but an arbitrary model may not: still inside the box.
    agent = PolicyAgent.for_env(_Constant(5.0 * np.ones(nu)), env)
    np.testing.assert_array_equal(agent.act(obs), env.action_space.high)


def test_goal_is_read_live_from_the_env() -> None:
    env = gym.make("SafeNav/Unicycle-v0")
    model = _Constant(np.zeros(1))
    agent = PolicyAgent.for_env(model, env)
    obs, info = env.reset(seed=0, options={"goal": (0.2, 0.7)})
    agent.act(obs)
    # Layout: x, y, cos, sin, goal - p (2), body-frame goal (2).
    np.testing.assert_allclose(model.seen[-1][4:6], np.array([0.2, 0.7]) - info["state"][:2], rtol=1e-5, atol=1e-6)
    fixed = PolicyAgent(model, PolicySpec((-4.0,), (4.0,), ObservationShaping((2,)), goal=(0.5, 0.0)))
    fixed.act(obs)  # no getter: the spec's (training) goal
    np.testing.assert_allclose(model.seen[-1][4:6], np.array([0.5, 0.0]) - info["state"][:2], rtol=1e-5, atol=1e-6)


def test_adapter_rejects_bad_input() -> None:
    env = gym.make("SafeNav/Unicycle-v0")
    agent = PolicyAgent.for_env(_Constant(np.zeros(1)), env)
    with pytest.raises(ValueError, match="finite"):
        agent.act(np.array([np.nan, 0.0, 0.0], dtype=np.float32))
    with pytest.raises(ValueError, match="1-D"):
        agent.act(np.zeros((2, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        PolicyAgent.for_env(_Constant(np.zeros(2)), env).act(np.zeros(3, dtype=np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        PolicyAgent.for_env(_Constant(np.array([np.inf])), env).act(np.zeros(3, dtype=np.float32))
    with pytest.raises(TypeError, match="predict"):
        PolicyAgent(object(), PolicySpec.for_env(env))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="action_low"):
        PolicySpec(action_low=(1.0,), action_high=(0.0,))
    with pytest.raises(ValueError, match="goal"):
        PolicyAgent(_Constant(np.zeros(1)), PolicySpec((-4.0,), (4.0,), ObservationShaping((2,))))


def test_spec_round_trips_through_the_run_dict() -> None:
    env = gym.make("SafeNav/QuadrotorRoom-v0")
    spec = PolicySpec.for_env(env)
    data = {
        "observation": {"angle_indices": [2], "position_indices": [0, 1], "body_frame_angle": 2},
        "goal": [0.0, 1.0],
        "action_low": list(spec.action_low),
        "action_high": list(spec.action_high),
        "action_normalized": True,
    }
    assert PolicySpec.from_dict(data) == spec


# --- shipped policies ----------------------------------------------------------------
def test_the_manifest_ships_sac_and_ppo_on_both_tasks_with_and_without_shielding() -> None:
    assert {(e["algo"], e["env_id"], e["shielded"]) for e in SHIPPED} == EXPECTED
    for entry in SHIPPED:
        for key in ("timesteps", "seed", "train_wall_time_s", "evaluation", "reproduce", "file", "sha256"):
            assert key in entry, (entry["file"], key)
        assert entry["reproduce"][0].startswith("python scripts/train_rl.py")
        # The training settings are the ones the run used (issue 24, item 11): PPO's n_envs its env count.
        assert entry["train_envs"] >= 1, entry["file"]
        if "n_envs" in entry["hparams"]:
            assert entry["hparams"]["n_envs"] == entry["train_envs"], entry["file"]
        if "--num-envs" not in entry["reproduce"][0] and "n_envs" not in entry["reproduce"][0]:
            assert entry["train_envs"] == 1, entry["file"]  # without either, train_rl.py trains from one env


@pytest.mark.parametrize("entry", SHIPPED, ids=[e["file"] for e in SHIPPED])
def test_shipped_policy_file_is_small_and_intact(entry: dict[str, Any]) -> None:
    path = _policies_dir(None) / entry["file"]
    data = path.read_bytes()
    assert len(data) < 2_000_000
    assert hashlib.sha256(data).hexdigest() == entry["sha256"]


@pytest.mark.parametrize("entry", SHIPPED, ids=[e["file"] for e in SHIPPED])
def test_shipped_policy_loads_acts_in_the_box_and_is_deterministic(entry: dict[str, Any]) -> None:
    env = gym.make(entry["env_id"])
    agent = load_policy(entry["algo"], entry["env_id"], shielded=entry["shielded"], env=env)
    assert isinstance(agent, Agent)
    first = _run_episode(agent, env, seed=11)
    again = load_policy(entry["algo"], entry["env_id"], shielded=entry["shielded"])  # no env: training goal
    second = _run_episode(again, env, seed=11)
    np.testing.assert_array_equal(np.array(first), np.array(second))


def test_load_policy_names_what_is_available() -> None:
    with pytest.raises(KeyError, match="available"):
        load_policy("a2c", "SafeNav/Unicycle-v0")


def test_load_policy_from_another_directory(tmp_path: Path) -> None:
    assert list_policies(tmp_path) == []
    (tmp_path / MANIFEST).write_text('{"format": 1, "policies": []}')
    with pytest.raises(KeyError):
        load_policy("sac", "SafeNav/Unicycle-v0", directory=tmp_path)


def test_shipped_file_names_say_shielded_exactly_for_the_shielded_policies() -> None:
    for entry in SHIPPED:
        assert entry["file"].endswith("_shielded.pt") == entry["shielded"], entry["file"]
        assert ("--shielded" in entry["reproduce"][0]) == entry["shielded"], entry["reproduce"]


def test_a_format_1_manifest_with_cbf_trained_still_loads(tmp_path: Path) -> None:
    """Policy directories written before the rename store the flag as ``cbf_trained``."""
    (entry,) = [e for e in SHIPPED if e["algo"] == "sac" and e["env_id"] == ENV_IDS[0] and e["shielded"]]
    old = {k: v for k, v in entry.items() if k != "shielded"} | {"cbf_trained": True, "file": "old.pt"}
    (tmp_path / "old.pt").write_bytes((_policies_dir(None) / entry["file"]).read_bytes())
    (tmp_path / MANIFEST).write_text(json.dumps({"format": 1, "policies": [old]}))
    agent = load_policy("sac", ENV_IDS[0], shielded=True, directory=tmp_path)
    assert isinstance(agent, PolicyAgent)
    with pytest.raises(KeyError, match="shielded=False"):
        load_policy("sac", ENV_IDS[0], shielded=False, directory=tmp_path)


class _Net(torch.nn.Module):
    """A torch policy with SB3's predict: its weights are what its fingerprint hashes."""

    def __init__(self, nu: int) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(1, nu)

    def predict(self, observation: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, None]:
        return np.zeros(self.layer.out_features, dtype=np.float32), None


def test_the_fingerprint_names_the_weights_and_the_action_mode(tmp_path: Path) -> None:
    """Equal weights, equal fingerprints; one changed weight or the mode, another; resume refuses it."""
    from agents.harness.records import RecordsMismatchError

    env = gym.make("SafeNav/Unicycle-v0", max_episode_steps=3)
    torch.manual_seed(0)
    net = _Net(1)
    same = _Net(1)
    same.load_state_dict(net.state_dict())
    a, b = PolicyAgent.for_env(net, env), PolicyAgent.for_env(same, env)
    assert a.fingerprint == b.fingerprint and a.fingerprint.startswith("weights=sha256:")
    assert a.fingerprint != PolicyAgent.for_env(net, env, deterministic=False).fingerprint
    with torch.no_grad():
        same.layer.bias[0] += 1e-7
    assert a.fingerprint != b.fingerprint
    assert "weights=unknown" in PolicyAgent.for_env(_Constant(np.zeros(1)), env).fingerprint
    # The records of one policy are not taken for another's.
    path = tmp_path / "policy.jsonl"
    evaluate(a, env, n_episodes=1, seed=0, jsonl_path=path)
    with pytest.raises(RecordsMismatchError, match="agent"):
        evaluate(b, env, n_episodes=2, seed=0, jsonl_path=path)
    assert len(evaluate(a, env, n_episodes=2, seed=0, jsonl_path=path).records) == 2
