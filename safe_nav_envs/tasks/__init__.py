"""Batch-first differentiable task models: the single source of truth per task."""

from safe_nav_envs.tasks.base import TaskModel
from safe_nav_envs.tasks.multirobot import MultiRobotTask
from safe_nav_envs.tasks.quadrotor import BrakeBackup, QuadrotorRoomTask
from safe_nav_envs.tasks.unicycle import UnicycleTask

__all__ = ["BrakeBackup", "MultiRobotTask", "QuadrotorRoomTask", "TaskModel", "UnicycleTask"]
