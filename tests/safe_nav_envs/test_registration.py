"""Registration: versioned ids, string entry points, both ``gym.make`` spellings."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import gymnasium as gym
import pytest

import safe_nav_envs


def test_registered_with_episode_lengths() -> None:
    assert [p.id for p in safe_nav_envs.profiles()][:2] == ["SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"]
    for profile in safe_nav_envs.profiles():
        spec = gym.spec(profile.id)
        assert spec.entry_point == profile.entry_point
        assert spec.max_episode_steps == profile.max_episode_steps
    shipped = [safe_nav_envs.get_profile(i) for i in ("SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0")]
    assert all(isinstance(p.entry_point, str) for p in shipped)  # string entry points: lazy env imports
    assert safe_nav_envs.get_profile("SafeNav/Unicycle-v0").max_episode_steps == 40
    assert safe_nav_envs.get_profile("quadrotor").max_episode_steps == 60


@pytest.mark.parametrize("profile", safe_nav_envs.profiles(), ids=lambda p: p.short)
def test_every_spec_round_trips_through_json_and_makes_its_vector_env(profile: safe_nav_envs.TaskProfile) -> None:
    """``gym.spec(id).to_json()`` works for every shipped id: both entry points are strings (issue 24, item 9)."""
    spec = gym.spec(profile.id)
    again = gym.envs.registration.EnvSpec.from_json(spec.to_json())
    assert (again.id, again.entry_point, again.vector_entry_point) == (
        profile.id,
        profile.entry_point,
        profile.vector_entry_point,
    )
    vec = gym.make_vec(profile.id, num_envs=2)
    assert isinstance(vec, safe_nav_envs.SafeNavVectorEnv) and vec.num_envs == 2
    assert type(vec.unwrapped._env.unwrapped).__name__ == profile.entry_point.rsplit(":", 1)[1]
    vec.close()


def test_a_vector_entry_point_must_be_a_module_path() -> None:
    unicycle = safe_nav_envs.get_profile("unicycle")
    with pytest.raises(ValueError, match="vector_entry_point must be 'module:Class' or None"):
        dataclasses.replace(unicycle, vector_entry_point="NoColon")


def test_profiles_are_found_by_id_short_name_env_and_task() -> None:
    for profile in safe_nav_envs.profiles():
        assert safe_nav_envs.get_profile(profile.short.upper()) is profile
        env = gym.make(profile.id)
        assert safe_nav_envs.profile_for(env) is profile
        assert safe_nav_envs.profile_for(env.unwrapped.task) is profile
        env.close()
        assert safe_nav_envs.register_task(profile) is profile  # registering again is a no-op
    with pytest.raises(ValueError, match="unknown task 'nowhere'; registered: SafeNav/Unicycle-v0"):
        safe_nav_envs.get_profile("nowhere")


def test_profile_validation_and_clashes() -> None:
    unicycle = safe_nav_envs.get_profile("unicycle")
    with pytest.raises(ValueError, match="short"):
        dataclasses.replace(unicycle, short="Bad Name")
    with pytest.raises(ValueError, match="goal_radius"):
        dataclasses.replace(unicycle, goal_radius=0.0)
    with pytest.raises(ValueError, match="task_class"):
        dataclasses.replace(unicycle, task_class=int)
    with pytest.raises(ValueError, match="clashes"):
        safe_nav_envs.register_task(dataclasses.replace(unicycle, id="SafeNav/Other-v0"))
    with pytest.raises(TypeError, match="method_overrides"):  # experiments are not the env layer's (issue 24)
        dataclasses.replace(unicycle, method_overrides={})  # type: ignore[call-arg]


def test_make_without_prior_import() -> None:
    code = (
        "import sys, gymnasium as gym\n"
        "assert 'safe_nav_envs' not in sys.modules\n"
        "for i in ('SafeNav/Unicycle-v0', 'SafeNav/QuadrotorRoom-v0'):\n"
        "    env = gym.make('safe_nav_envs:' + i)\n"
        "    env.reset(seed=0)\n"
        "    print(type(env.unwrapped).__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.split() == ["UnicycleEnv", "QuadrotorRoomEnv"]


def test_task_is_public(env: gym.Env) -> None:
    task = env.unwrapped.task
    assert isinstance(task, safe_nav_envs.TaskModel)
    assert task.u_low.shape == (task.nu,) == task.u_high.shape
    assert env.action_space.shape == (task.nu,)
    assert env.observation_space.shape == (task.nx,)
