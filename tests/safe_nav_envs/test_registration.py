"""Registration: versioned ids, string entry points, both ``gym.make`` spellings."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym

import safe_nav_envs


def test_registered_with_episode_lengths() -> None:
    for env_id, steps in safe_nav_envs.ENV_IDS.items():
        spec = gym.spec(env_id)
        assert isinstance(spec.entry_point, str)
        assert spec.max_episode_steps == steps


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
