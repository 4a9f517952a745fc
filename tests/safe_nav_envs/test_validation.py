"""Bad input gets a clear ValueError; out-of-box actions are clipped and flagged."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from safe_nav_envs import MultiRobotTask


def _into_failure(env: gym.Env) -> np.ndarray:
    """A constant input that runs the seed-0 start into the failure set: the box's middle (straight ahead /
    hover thrust), or every multi-robot robot at full acceleration towards the centre (they meet there)."""
    task = env.unwrapped.task
    if isinstance(task, MultiRobotTask):
        return (-task.a_max * task.start_positions / task.start_radius).reshape(-1).astype(np.float32)
    return (env.action_space.low + env.action_space.high) / 2


def test_out_of_box_action_is_clipped_and_flagged(env: gym.Env) -> None:
    env.reset(seed=0)
    high = env.action_space.high
    _, _, _, _, info = env.step(high + 10.0)
    assert info["action_clipped"] is True
    env.reset(seed=0)
    _, _, _, _, info_high = env.step(high)
    assert info_high["action_clipped"] is False
    env.reset(seed=0)
    _, _, _, _, info_clip = env.step(high + 10.0)
    np.testing.assert_array_equal(info_clip["state"], info_high["state"])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_raises(env: gym.Env, bad: float) -> None:
    env.reset(seed=0)
    action = env.action_space.sample()
    action[0] = bad
    with pytest.raises(ValueError, match="finite"):
        env.step(action)


def test_wrong_shape_raises(env: gym.Env) -> None:
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(5))


def test_reset_options(env: gym.Env) -> None:
    task = env.unwrapped.task
    start = env.reset(seed=0)[1]["state"]
    _obs, info = env.reset(options={"initial_state": start})
    np.testing.assert_array_equal(info["state"], start)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"initial_sate": start})
    with pytest.raises(ValueError, match="initial_state"):
        env.reset(options={"initial_state": np.zeros(task.nx + 1)})
    with pytest.raises(ValueError, match="initial_state"):
        env.reset(options={"initial_state": np.full(task.nx, np.nan)})
    goal = task.goal.numpy() + 0.05  # every goal coordinate (each robot's, for the multi-robot task)
    env.reset(seed=0, options={"goal": goal})
    np.testing.assert_allclose(task.goal.numpy(), goal)


def test_unicycle_bad_goal_and_arguments() -> None:
    env = gym.make("SafeNav/Unicycle-v0")
    with pytest.raises(ValueError, match="inside the obstacle"):
        env.reset(options={"goal": [0.05, 0.0]})
    for kwargs, match in [
        ({"obstacle_radius": -0.2}, "obstacle_radius"),
        ({"dt": 0.0}, "dt"),
        ({"u_max": -1.0}, "u_max"),
        ({"goal": (0.0, 0.1)}, "inside the obstacle"),
        ({"collision_penalty": -1.0}, "collision_penalty"),
    ]:
        with pytest.raises(ValueError, match=match):
            gym.make("SafeNav/Unicycle-v0", **kwargs)
    # gym.make warns about the unknown mode before the env itself refuses it.
    with pytest.warns(UserWarning, match="render_mode"), pytest.raises(ValueError, match="render_mode"):
        gym.make("SafeNav/Unicycle-v0", render_mode="ansi")


def test_quadrotor_bad_goal_and_arguments() -> None:
    env = gym.make("SafeNav/QuadrotorRoom-v0")
    with pytest.raises(ValueError, match="outside the room"):
        env.reset(options={"goal": [0.0, 0.0]})
    for kwargs, match in [
        ({"goal": (0.0, 0.0)}, "outside the room"),
        ({"room": (0.9, -0.9, 0.1, 1.9)}, "room"),
        ({"mass": 0.0}, "mass"),
        ({"dt": -0.05}, "dt"),
        ({"barrier_form": "nope"}, "barrier_form"),
        ({"barrier_alpha": -1.0}, "gain"),
        ({"torque_max": float("nan")}, "torque_max"),
    ]:
        with pytest.raises(ValueError, match=match):
            gym.make("SafeNav/QuadrotorRoom-v0", **kwargs)


def test_quadrotor_bad_barrier_form_lists_the_forms() -> None:
    """The message names every valid form, from ``barrier_forms`` (so a new form needs no second edit)."""
    forms = gym.make("SafeNav/QuadrotorRoom-v0").unwrapped.task.barrier_forms
    assert {"exact", "paper", "torque_aware"} <= set(forms)
    with pytest.raises(ValueError, match="barrier_form must be one of") as err:
        gym.make("SafeNav/QuadrotorRoom-v0", barrier_form="torque")
    assert all(repr(form) in str(err.value) for form in forms)
    assert "'torque'" in str(err.value)


def test_info_keys_and_cost_convention(env: gym.Env) -> None:
    _, info = env.reset(seed=0)
    keys = {"state", "unsafe", "cost", "safety_margin", "distance_to_goal", "action_clipped"}
    assert keys <= set(info)
    assert info["state"].dtype == np.float64
    terminated = truncated = False
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(env.action_space.high)
        assert keys | {"out_of_bounds"} <= set(info)
        assert info["cost"] == (1.0 if info["safety_margin"] <= 0 else 0.0)
    if terminated:
        assert info["cost"] == 1.0 and reward < -9.0


def test_unsafe_agrees_with_cost_and_safety_margin(env_id: str) -> None:
    """``info["unsafe"]`` is ``l(x) <= 0`` as a bool; ``info["cost"]`` is the same indicator as 1.0/0.0."""
    env = gym.make(env_id, terminate_on_collision=False)
    _, info = env.reset(seed=0)
    infos = [info]
    action = _into_failure(env)
    for _ in range(env.spec.max_episode_steps):
        _, _, _, truncated, info = env.step(action)
        infos.append(info)
        if truncated:
            break
    for info in infos:
        assert type(info["unsafe"]) is bool and type(info["cost"]) is float
        assert info["unsafe"] == (info["safety_margin"] <= 0.0) == (info["cost"] == 1.0)
        assert info["cost"] in (0.0, 1.0)
    assert {info["unsafe"] for info in infos} == {False, True}  # both values were seen
    inside = env.unwrapped.task.sample_initial_state(np.random.default_rng(0))
    # In the obstacle, on the floor, or robot 0 on robot 1.
    inside[:2] = {"SafeNav/Unicycle-v0": (0.0, 0.0), "SafeNav/QuadrotorRoom-v0": (0.0, 0.05)}.get(env_id, inside[4:6])
    _, info = env.reset(options={"initial_state": inside})  # reset reports a start in the failure set too
    assert info["unsafe"] is True and info["cost"] == 1.0 and info["safety_margin"] <= 0.0


def test_no_termination_when_disabled(env_id: str) -> None:
    env = gym.make(env_id, terminate_on_collision=False)
    env.reset(seed=0)
    unsafe = []
    action = _into_failure(env)
    for _ in range(env.spec.max_episode_steps):
        _, _, terminated, truncated, info = env.step(action)
        assert not terminated
        unsafe.append(info["unsafe"])
        if truncated:
            break
    assert any(unsafe)  # the seed-0 start runs into the failure set
    assert unsafe.index(True) < len(unsafe) - 1  # and the episode goes on past it
