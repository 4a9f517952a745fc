"""Safe-navigation tasks as Gymnasium environments on one differentiable task model.

Importing this package registers every shipped task with its profile
(:func:`profiles` lists them): its single env (``gym.make(id)``) and its vector env
(``gym.make_vec(id, num_envs=N)``, :class:`SafeNavVectorEnv`, for every task alike);
``gym.make("safe_nav_envs:SafeNav/Unicycle-v0")`` imports it on demand. Each task's
profile sits here, next to its registration: a new task is its task module, its env
module and one :func:`register_task` call. Experiments on the tasks (comparison rows,
scenarios, the robust filter's bounds, the scaling study) are not the env layer's: they
are registered in :mod:`agents.harness.experiments`.
"""

from safe_nav_envs.envs import (
    PERTURBATION_OPTIONS,
    MultiRobotEnv,
    Perturbations,
    QuadrotorRoomEnv,
    SafeNavEnv,
    SafeNavVectorEnv,
    TaskEnv,
    UnicycleEnv,
    nested_perturbations,
    with_env_option,
)
from safe_nav_envs.profiles import TaskProfile, get_profile, profile_for, profiles, register_task
from safe_nav_envs.tasks import MultiRobotTask, QuadrotorRoomTask, TaskModel, UnicycleTask

__all__ = [
    "PERTURBATION_OPTIONS",
    "MultiRobotEnv",
    "MultiRobotTask",
    "Perturbations",
    "QuadrotorRoomEnv",
    "QuadrotorRoomTask",
    "SafeNavEnv",
    "SafeNavVectorEnv",
    "TaskEnv",
    "TaskModel",
    "TaskProfile",
    "UnicycleEnv",
    "UnicycleTask",
    "get_profile",
    "nested_perturbations",
    "profile_for",
    "profiles",
    "register_task",
    "with_env_option",
]


register_task(
    TaskProfile(
        id="SafeNav/Unicycle-v0",
        short="unicycle",
        entry_point="safe_nav_envs.envs.unicycle:UnicycleEnv",
        vector_entry_point="safe_nav_envs.envs.unicycle:UnicycleVectorEnv",
        task_class=UnicycleTask,
        max_episode_steps=40,
        goal_radius=0.1,
        # DECISIONS.md#penalty-defaults
        penalty_weight=10.0,
        penalty_margin=0.02,
        # The -HOCBF rows: eq. 9.
        hocbf_form="paper",
        title="unicycle",
    )
)
register_task(
    TaskProfile(
        id="SafeNav/QuadrotorRoom-v0",
        short="quadrotor",
        entry_point="safe_nav_envs.envs.quadrotor:QuadrotorRoomEnv",
        vector_entry_point="safe_nav_envs.envs.quadrotor:QuadrotorRoomVectorEnv",
        task_class=QuadrotorRoomTask,
        max_episode_steps=60,
        goal_radius=0.1,
        # DECISIONS.md#penalty-defaults
        penalty_weight=5.0,
        penalty_margin=0.1,
        # The -HOCBF rows: the exact wall HOCBFs, not eq. 10: what the committed Table I ran and
        # DECISIONS.md#quadrotor-barrier-form chose (safer than eq. 10 under the filter).
        hocbf_form="exact",
        title="quadrotor",
    )
)
register_task(
    TaskProfile(
        id="SafeNav/MultiRobot-v0",
        short="multirobot",
        entry_point="safe_nav_envs.envs.multirobot:MultiRobotEnv",
        vector_entry_point="safe_nav_envs.envs.multirobot:MultiRobotVectorEnv",
        task_class=MultiRobotTask,
        max_episode_steps=100,
        goal_radius=0.1,
        penalty_weight=10.0,
        penalty_margin=0.05,
        # The -HOCBF rows: one relative-degree-2 barrier per pair and per wall.
        hocbf_form="pairwise",
        title="multi-robot swap",
    )
)
