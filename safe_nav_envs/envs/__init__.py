"""The Gymnasium environments, one per module."""

from safe_nav_envs.envs.base import SafeNavEnv
from safe_nav_envs.envs.multirobot import MultiRobotEnv
from safe_nav_envs.envs.quadrotor import QuadrotorRoomEnv
from safe_nav_envs.envs.unicycle import UnicycleEnv
from safe_nav_envs.envs.vector import SafeNavVectorEnv

__all__ = ["MultiRobotEnv", "QuadrotorRoomEnv", "SafeNavEnv", "SafeNavVectorEnv", "UnicycleEnv"]
