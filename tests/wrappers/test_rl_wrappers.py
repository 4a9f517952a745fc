"""Tests for the RL observation/action/reward wrappers in ``wrappers.rl``."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import safe_nav_envs  # noqa: F401 - registers the envs
from wrappers import (
    EpisodeSuccess,
    GoalProgressReward,
    NormalizeAction,
    ObservationShaping,
    ShapedObservation,
    denormalize_action,
    normalize_action,
)

ENV_IDS = ["SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"]


def _shaped(env_id: str) -> gym.Env:
    env = gym.make(env_id)
    task = env.unwrapped.task
    env = EpisodeSuccess(env, 0.1)
    env = NormalizeAction(env)
    return ShapedObservation(env, ObservationShaping(task.angle_indices), goal_fn=lambda: task.goal.numpy())


# --- action normalisation ---------------------------------------------------------------
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_normalized_bounds_map_exactly_onto_the_env_box(env_id: str) -> None:
    env = NormalizeAction(gym.make(env_id))
    box = env.env.action_space
    nu = box.shape[0]
    assert env.action_space == spaces.Box(-1.0, 1.0, (nu,), np.float32)
    np.testing.assert_array_equal(env.action(np.ones(nu)), box.high)
    np.testing.assert_array_equal(env.action(-np.ones(nu)), box.low)
    assert env.action(np.ones(nu)).dtype == box.dtype
    # Mixed corners too.
    corner = np.array([1.0, -1.0][:nu])
    np.testing.assert_array_equal(env.action(corner), np.where(corner > 0, box.high, box.low))


def test_denormalize_is_exact_at_the_bounds_for_arbitrary_boxes() -> None:
    # gymnasium's RescaleAction misses the bounds by an ulp for most such boxes; ours must not.
    rng = np.random.default_rng(0)
    for _ in range(500):
        low = rng.uniform(-10, 10, size=3).astype(np.float32).astype(np.float64)
        high = (low + rng.uniform(0.01, 20, size=3)).astype(np.float32).astype(np.float64)
        np.testing.assert_array_equal(denormalize_action(np.ones(3), low, high), high)
        np.testing.assert_array_equal(denormalize_action(-np.ones(3), low, high), low)


def test_normalize_round_trips_inside_the_box() -> None:
    low, high = np.array([0.0, -1.0]), np.array([19.62, 1.0])
    a = np.random.default_rng(1).uniform(-1, 1, size=(200, 2))
    u = denormalize_action(a, low, high)
    assert np.all((u >= low) & (u <= high))
    np.testing.assert_allclose(normalize_action(u, low, high), a, atol=1e-12)
    np.testing.assert_allclose(denormalize_action(normalize_action(u, low, high), low, high), u, atol=1e-12)
    np.testing.assert_array_equal(denormalize_action([0.0, 0.0], low, high), (low + high) / 2)


def test_out_of_range_normalized_action_is_clipped_and_flagged() -> None:
    env = NormalizeAction(gym.make("SafeNav/Unicycle-v0"))
    env.reset(seed=0)
    np.testing.assert_array_equal(env.action(np.array([7.0])), [4.0])
    _, _, _, _, info = env.step(np.array([3.0], dtype=np.float32))
    assert info["normalized_action_clipped"] is True
    _, _, _, _, info = env.step(np.array([0.5], dtype=np.float32))
    assert info["normalized_action_clipped"] is False


def test_nan_action_still_raises_in_the_env() -> None:
    env = NormalizeAction(gym.make("SafeNav/Unicycle-v0"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))


def test_normalize_action_rejects_unbounded_or_degenerate_boxes() -> None:
    class Dummy(gym.Env):
        def __init__(self, low: float, high: float) -> None:
            self.action_space = spaces.Box(low, high, (1,), np.float32)
            self.observation_space = spaces.Box(-1, 1, (1,), np.float32)

    with pytest.raises(ValueError, match="finite bounds"):
        NormalizeAction(Dummy(-np.inf, 1.0))
    with pytest.raises(ValueError, match="low < high"):
        NormalizeAction(Dummy(1.0, 1.0))


# --- observation shaping ------------------------------------------------------------------
def test_shaping_layout_unicycle() -> None:
    shaping = ObservationShaping(angle_indices=(2,), position_indices=(0, 1))
    obs = np.array([-0.8, 0.1, 0.3], dtype=np.float32)
    out = shaping.transform(obs, goal=(0.5, 0.0))
    expected = [-0.8, 0.1, math.cos(0.3), math.sin(0.3), 0.5 + 0.8, -0.1]
    np.testing.assert_allclose(out, expected, rtol=1e-6)
    assert out.dtype == np.float32
    assert shaping.shaped_size(3) == 6


def test_shaping_is_continuous_across_the_angle_wrap() -> None:
    shaping = ObservationShaping(angle_indices=(2,), position_indices=())
    a = shaping.transform(np.array([0.0, 0.0, np.pi - 1e-6]))
    b = shaping.transform(np.array([0.0, 0.0, -np.pi]))
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_shaping_batches_and_quadrotor_layout() -> None:
    shaping = ObservationShaping(angle_indices=(2,))
    x = np.random.default_rng(0).normal(size=(5, 6))
    out = shaping.transform(x, goal=(0.0, 1.0))
    assert out.shape == (5, 9)
    np.testing.assert_allclose(out[:, :5], x[:, [0, 1, 3, 4, 5]], rtol=1e-6)
    np.testing.assert_allclose(out[:, 5], np.cos(x[:, 2]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out[:, 7:], np.array([0.0, 1.0]) - x[:, :2], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"angle_indices": (1, 1)}, "distinct"),
        ({"angle_indices": (-1,)}, "non-negative"),
        ({"angle_indices": (0,), "position_indices": (0, 1)}, "both"),
    ],
)
def test_shaping_rejects_bad_indices(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ObservationShaping(**kwargs)


def test_shaping_rejects_bad_inputs() -> None:
    shaping = ObservationShaping(angle_indices=(2,))
    with pytest.raises(ValueError, match="goal is required"):
        shaping.transform(np.zeros(3))
    with pytest.raises(ValueError, match="goal must be finite"):
        shaping.transform(np.zeros(3), goal=(np.nan, 0.0))
    with pytest.raises(ValueError, match="finite"):
        shaping.transform(np.array([np.inf, 0.0, 0.0]), goal=(0.0, 0.0))
    with pytest.raises(ValueError, match="no index"):
        shaping.transform(np.zeros(2), goal=(0.0, 0.0))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_shaped_env_stays_in_its_spaces_and_is_deterministic(env_id: str) -> None:
    env = _shaped(env_id)
    assert env.observation_space.shape == (env.unwrapped.observation_space.shape[0] + 3,)  # no body frame here
    first, _ = env.reset(seed=3)
    again, _ = _shaped(env_id).reset(seed=3)
    np.testing.assert_array_equal(first, again)
    obs = first
    for _ in range(30):
        assert env.observation_space.contains(obs)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()


def test_shaped_observation_follows_a_goal_moved_at_reset() -> None:
    env = _shaped("SafeNav/Unicycle-v0")
    obs, info = env.reset(seed=0, options={"goal": (0.3, 0.6)})
    np.testing.assert_allclose(obs[-2:], np.array([0.3, 0.6]) - info["state"][:2], rtol=1e-5, atol=1e-6)


def test_shaped_observation_requires_a_goal_getter() -> None:
    with pytest.raises(ValueError, match="goal_fn"):
        ShapedObservation(gym.make("SafeNav/Unicycle-v0"), ObservationShaping((2,)))


# --- episode success and progress shaping ----------------------------------------------
def test_episode_success_marks_the_last_step_only() -> None:
    env = EpisodeSuccess(gym.make("SafeNav/Unicycle-v0"), threshold=0.1)
    _, info = env.reset(seed=0, options={"initial_state": (0.45, 0.3, -np.pi / 2)})
    done, steps = False, 0
    while not done:
        _, _, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
        done = terminated or truncated
        steps += 1
        if not done:
            assert "is_success" not in info
    # Driving straight down at x = 0.45 passes within 0.05 m of the goal (0.5, 0).
    assert info["is_success"] is True
    assert info["min_distance_to_goal"] <= 0.1
    _, info = env.reset(seed=0, options={"initial_state": (-0.8, 0.8, np.pi / 2)})
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
        done = terminated or truncated
    assert info["is_success"] is False


def test_goal_progress_reward_is_potential_based() -> None:
    gamma, w = 0.98, 5.0
    base = gym.make("SafeNav/Unicycle-v0")
    env = GoalProgressReward(gym.make("SafeNav/Unicycle-v0"), weight=w, gamma=gamma)
    base.reset(seed=4)
    _, info = env.reset(seed=4)
    d = info["distance_to_goal"]
    for _ in range(10):
        a = np.array([1.0], dtype=np.float32)
        _, r0, *_ = base.step(a)
        _, r, _, _, info = env.step(a)
        assert info["reward_unshaped"] == pytest.approx(r0)
        assert r == pytest.approx(r0 + w * (d - gamma * info["distance_to_goal"]))
        d = info["distance_to_goal"]
    with pytest.raises(ValueError, match="gamma"):
        GoalProgressReward(base, weight=1.0, gamma=0.0)
    with pytest.raises(ValueError, match="weight"):
        GoalProgressReward(base, weight=-1.0, gamma=0.9)


def test_body_frame_goal_is_the_goal_seen_from_the_vehicle() -> None:
    shaping = ObservationShaping(angle_indices=(2,), position_indices=(0, 1), body_frame_angle=2)
    # Heading +90 deg, goal 1 m to the world's +x: it lies to the vehicle's right (-y in the body frame).
    out = shaping.transform(np.array([0.0, 0.0, np.pi / 2]), goal=(1.0, 0.0))
    assert shaping.shaped_size(3) == out.shape[0] == 8
    np.testing.assert_allclose(out[-2:], [0.0, -1.0], atol=1e-6)
    high = np.array([10, 10, np.pi], dtype=np.float32)
    space = shaping.shaped_space(spaces.Box(-high, high, dtype=np.float32))
    assert space.shape == (8,) and space.contains(out)
    with pytest.raises(ValueError, match="two position_indices"):
        ObservationShaping(angle_indices=(2,), position_indices=(0,), body_frame_angle=2)


def test_goal_bonus_is_paid_once_on_entering_the_region() -> None:
    env = GoalProgressReward(gym.make("SafeNav/Unicycle-v0"), weight=0.0, gamma=1.0, bonus=2.0, threshold=0.1)
    base = gym.make("SafeNav/Unicycle-v0")
    start = {"initial_state": (0.45, 0.3, -np.pi / 2)}  # drives straight through the goal region
    env.reset(seed=0, options=start)
    base.reset(seed=0, options=start)
    bonuses = []
    for _ in range(12):
        a = np.zeros(1, dtype=np.float32)
        _, r, *_ = env.step(a)
        _, r0, *_ = base.step(a)
        bonuses.append(float(r) - float(r0))
    assert sorted(bonuses)[-1] == pytest.approx(2.0) and sum(bonuses) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="threshold"):
        GoalProgressReward(base, weight=0.0, gamma=1.0, bonus=1.0)


def test_shaped_observation_needs_a_goal_getter_only_for_a_goal_block() -> None:
    """Single and vector wrappers share :meth:`ObservationShaping.check_goal_source`."""
    with pytest.raises(ValueError, match=r"goal_fn is required when shaping\.position_indices is non-empty"):
        ObservationShaping(position_indices=(0, 1)).check_goal_source(None)
    ObservationShaping(position_indices=()).check_goal_source(None)
    ObservationShaping(position_indices=(0, 1)).check_goal_source(lambda: np.zeros(2))
    with pytest.raises(ValueError, match="goal_fn is required"):
        ShapedObservation(gym.make("SafeNav/Unicycle-v0"), ObservationShaping(angle_indices=(2,)))
