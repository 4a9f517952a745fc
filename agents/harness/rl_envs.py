"""The env stacks of ``scripts/train_rl.py``: :func:`make_env` (one env) and :func:`make_vector_env` (a batch).

The stack, innermost first (the same at training, evaluation and deployment)::

    gym.make(env_id)          raw state obs, physical actions, TimeLimit
    CBFSafetyFilter           only when shielded: filters the physical action with the CBF-QP
    EpisodeSuccess            info["is_success"] = came within goal_radius of the goal
    NormalizeAction           the agent acts in [-1, 1]^nu
    ShapedObservation         angles -> cos/sin, goal - position appended, in the world and
                              in the heading frame
    Monitor                   training episode log (*.monitor.csv), true env returns
    GoalProgressReward        training only, with progress_weight > 0 or goal_bonus > 0

:func:`make_vector_env` builds the same stack of vector wrappers (``VectorCBFSafetyFilter``,
:mod:`wrappers.rl_vector`, :class:`wrappers.sb3.VectorMonitor`) on ``gym.make_vec`` and adapts it to SB3
(:class:`wrappers.sb3.SB3VecEnv`); with the same seeds it gives what a ``DummyVecEnv`` of
:func:`make_env` gives, observation for observation and reward for reward.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np

import safe_nav_envs
from agents.policy import observation_shaping as policy_shaping
from wrappers import CBFSafetyFilter, VectorCBFSafetyFilter
from wrappers.rl import EpisodeSuccess, GoalProgressReward, NormalizeAction, ObservationShaping, ShapedObservation
from wrappers.rl_vector import (
    VectorEpisodeSuccess,
    VectorGoalProgressReward,
    VectorNormalizeAction,
    VectorShapedObservation,
)

__all__ = ["make_env", "make_vector_env", "observation_shaping"]

def observation_shaping(env: gym.Env[Any, Any]) -> ObservationShaping:
    """The shaping for a SafeNav env: :func:`agents.policy.observation_shaping` of its task model."""
    return policy_shaping(env.unwrapped.task)  # type: ignore[attr-defined]

def make_env(
    env_id: str,
    shielded: bool = False,
    goal_radius: float | None = None,
    monitor_file: str | None = None,
    progress_weight: float = 0.0,
    gamma: float = 0.99,
    goal_bonus: float = 0.0,
    **env_kwargs: Any,
) -> gym.Env[np.ndarray, np.ndarray]:
    """Build the training/evaluation env stack described in the module docstring.

    Args:
        env_id: Registered SafeNav env id.
        shielded: Insert the CBF safety filter right after the raw env (it works in physical units).
        goal_radius: Distance for ``info["is_success"]``, m; ``None``: the task profile's.
        monitor_file: Path prefix for an SB3 ``Monitor`` log; ``None`` for no file. An existing
            file is appended to (so a resumed run keeps its history).
        progress_weight: Add :class:`~wrappers.rl.GoalProgressReward` with this weight (0: none),
            outside the Monitor so the monitor logs the env's own returns.
        gamma: The discount of the shaping term.
        goal_bonus: One-off reward on entering the ``goal_radius`` region (with the shaping wrapper).
        **env_kwargs: Passed to ``gym.make``.

    Returns:
        The wrapped env: shaped float32 observations, actions in ``[-1, 1]``.
    """
    from stable_baselines3.common.monitor import Monitor

    env: gym.Env[Any, Any] = gym.make(env_id, **env_kwargs)
    if shielded:
        env = CBFSafetyFilter(env)
    task = env.unwrapped.task  # type: ignore[attr-defined]
    shaping = observation_shaping(env)
    if goal_radius is None:
        goal_radius = safe_nav_envs.get_profile(env_id).goal_radius
    env = EpisodeSuccess(env, goal_radius, key="distance_to_goal")
    env = NormalizeAction(env)
    env = ShapedObservation(env, shaping, goal_fn=lambda: task.goal.numpy())
    append = monitor_file is not None and os.path.exists(monitor_file + ".monitor.csv")
    env = Monitor(env, monitor_file, info_keywords=("is_success",), override_existing=not append)
    if progress_weight > 0 or goal_bonus > 0:
        env = GoalProgressReward(env, progress_weight, gamma, bonus=goal_bonus, threshold=goal_radius)
    return env

def make_vector_env(
    env_id: str,
    num_envs: int,
    shielded: bool = False,
    goal_radius: float | None = None,
    monitor_file: str | None = None,
    progress_weight: float = 0.0,
    gamma: float = 0.99,
    goal_bonus: float = 0.0,
    **env_kwargs: Any,
) -> Any:
    """:func:`make_env`'s stack on ``gym.make_vec(env_id, num_envs)``, as an SB3 ``VecEnv``.

    The same wrappers in the same order, in their vector forms (``wrappers.rl_vector``; the
    monitor is :class:`wrappers.sb3.VectorMonitor`, one ``.monitor.csv`` for all envs), on the
    batched vector env in same-step autoreset, adapted by :class:`wrappers.sb3.SB3VecEnv`:
    env ``i`` seeded ``s + i`` gives the observations, rewards, dones and infos that
    ``DummyVecEnv`` of :func:`make_env` gives (``tests/scripts/test_train_rl_vector.py``).

    Args:
        env_id: Registered SafeNav env id.
        num_envs: Number of envs ``N``.
        shielded, goal_radius, monitor_file, progress_weight, gamma, goal_bonus: As :func:`make_env`.
        **env_kwargs: Passed to ``gym.make_vec``.

    Returns:
        The ``SB3VecEnv``: shaped float32 observations ``(N, m)``, actions in ``[-1, 1]``.

    """
    from gymnasium.vector import AutoresetMode

    from wrappers.sb3 import SB3VecEnv, VectorMonitor

    venv: Any = gym.make_vec(env_id, num_envs=num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
    if shielded:
        venv = VectorCBFSafetyFilter(venv)  # the batched CBFSafetyFilter, same defaults
    base = venv.unwrapped
    if goal_radius is None:
        goal_radius = safe_nav_envs.get_profile(env_id).goal_radius
    venv = VectorEpisodeSuccess(venv, goal_radius, key="distance_to_goal")
    venv = VectorNormalizeAction(venv)
    venv = VectorShapedObservation(venv, policy_shaping(base.task), goal_fn=lambda: base.goals)
    append = monitor_file is not None and os.path.exists(monitor_file + ".monitor.csv")
    venv = VectorMonitor(venv, monitor_file, info_keywords=("is_success",), override_existing=not append)
    if progress_weight > 0 or goal_bonus > 0:
        venv = VectorGoalProgressReward(venv, progress_weight, gamma, bonus=goal_bonus, threshold=goal_radius)
    return SB3VecEnv(venv)
