"""The Gymnasium environments, one per module."""

from safe_nav_envs.envs.base import SafeNavEnv, TaskEnv
from safe_nav_envs.envs.multirobot import MultiRobotEnv
from safe_nav_envs.envs.perturbations import (
    PERTURBATION_OPTIONS,
    Perturbations,
    nested_perturbations,
    with_env_option,
)
from safe_nav_envs.envs.quadrotor import QuadrotorRoomEnv
from safe_nav_envs.envs.unicycle import UnicycleEnv
from safe_nav_envs.envs.vector import SafeNavVectorEnv

__all__ = [
    "PERTURBATION_OPTIONS",
    "MultiRobotEnv",
    "Perturbations",
    "QuadrotorRoomEnv",
    "SafeNavEnv",
    "SafeNavVectorEnv",
    "TaskEnv",
    "UnicycleEnv",
    "nested_perturbations",
    "with_env_option",
]
