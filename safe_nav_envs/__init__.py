"""Safe-navigation tasks as Gymnasium environments on one differentiable task model.

Importing this package registers ``SafeNav/Unicycle-v0`` and
``SafeNav/QuadrotorRoom-v0``; ``gym.make("safe_nav_envs:SafeNav/Unicycle-v0")``
imports it on demand.
"""

from gymnasium.envs.registration import register, registry

from safe_nav_envs.envs import QuadrotorRoomEnv, SafeNavEnv, UnicycleEnv
from safe_nav_envs.tasks import QuadrotorRoomTask, TaskModel, UnicycleTask

__all__ = [
    "ENV_IDS",
    "QuadrotorRoomEnv",
    "QuadrotorRoomTask",
    "SafeNavEnv",
    "TaskModel",
    "UnicycleEnv",
    "UnicycleTask",
]

#: Every registered environment id with its episode length in steps.
ENV_IDS: dict[str, int] = {"SafeNav/Unicycle-v0": 40, "SafeNav/QuadrotorRoom-v0": 60}

_ENTRY_POINTS = {
    "SafeNav/Unicycle-v0": "safe_nav_envs.envs.unicycle:UnicycleEnv",
    "SafeNav/QuadrotorRoom-v0": "safe_nav_envs.envs.quadrotor:QuadrotorRoomEnv",
}

for _env_id, _steps in ENV_IDS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_ENTRY_POINTS[_env_id], max_episode_steps=_steps)
