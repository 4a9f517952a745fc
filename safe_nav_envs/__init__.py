"""Safe-navigation tasks as Gymnasium environments on one differentiable task model.

Importing this package registers every shipped task with its profile
(:func:`profiles` lists them): its single env (``gym.make(id)``) and its vector env
(``gym.make_vec(id, num_envs=N)``, :class:`SafeNavVectorEnv`, for every task alike);
``gym.make("safe_nav_envs:SafeNav/Unicycle-v0")`` imports it on demand. Each task's
profile sits here, next to its registration: a new task is its task module, its env
module and one :func:`register_task` call.
"""

from typing import Any

from safe_nav_envs.envs import MultiRobotEnv, QuadrotorRoomEnv, SafeNavEnv, SafeNavVectorEnv, UnicycleEnv
from safe_nav_envs.profiles import (
    NOMINAL_SCENARIO,
    ScalingStudy,
    Scenario,
    TaskProfile,
    comparison_profiles,
    get_profile,
    profile_for,
    profiles,
    register_task,
)
from safe_nav_envs.tasks import MultiRobotTask, QuadrotorRoomTask, TaskModel, UnicycleTask

__all__ = [
    "NOMINAL_SCENARIO",
    "MultiRobotEnv",
    "MultiRobotTask",
    "QuadrotorRoomEnv",
    "QuadrotorRoomTask",
    "SafeNavEnv",
    "SafeNavVectorEnv",
    "ScalingStudy",
    "Scenario",
    "TaskModel",
    "TaskProfile",
    "UnicycleEnv",
    "UnicycleTask",
    "comparison_profiles",
    "get_profile",
    "profile_for",
    "profiles",
    "register_task",
]


def _tuned(gmpc: dict[str, Any], mppi: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """A scaling study's overrides at one value: each planner's settings, for its ``-CBF`` twin too."""
    return {"GMPC": gmpc, "GMPC-CBF": gmpc, "MPPI": mppi, "MPPI-CBF": mppi}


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
        # DECISIONS.md#filter-aware-penalty: under the backup-set filter GMPC penalises the filter's
        # own certificate (it then reaches the goal from exact head-on starts). GMPC-HOCBF keeps the
        # paper's penalty on l(x), weak under the filter (DECISIONS.md#gmpc-cbf-unicycle-penalty); its
        # own entry goes on top of the GMPC-CBF one (a -HOCBF row starts from its -CBF twin's).
        method_overrides={
            "GMPC-CBF": {"penalty_on": "backup"},
            "GMPC-HOCBF": {"penalty_on": "safety", "penalty_weight": 0.5},
        },
        # The -HOCBF rows: eq. 9.
        hocbf_form="paper",
        title="unicycle",
        # DECISIONS.md#scenarios: gusts of 0.1 m/s (the nominal filter fails on 15 % of random-input
        # episodes, the robust one on none), the speed 10 % faster than modelled, sensor and actuator noise.
        scenarios={
            "disturbed": Scenario(
                {"disturbance": "gust", "disturbance_bound": 0.1},
                "gusts of 0.1 m/s on the position rates, a random direction held 10 steps",
            ),
            "mismatch": Scenario({"model_mismatch": {"speed": 1.1}}, "the true speed 10 % above the model's"),
            "noisy": Scenario(
                {"observation_noise": (0.01, 0.01, 0.02), "action_noise": 0.05},
                "state noise 1 cm / 0.02 rad, input noise 5 % of the half-range (std)",
            ),
        },
        robust_bound=0.1,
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
        # DECISIONS.md#scenarios: wind gusts of 0.25 m/s^2, a heavier vehicle with less inertia than
        # modelled (+-20 %), sensor and actuator noise.
        scenarios={
            "disturbed": Scenario(
                {"disturbance": "gust", "disturbance_bound": 0.25},
                "wind gusts of 0.25 m/s^2 on the translational accelerations, a random direction held 10 steps",
            ),
            "mismatch": Scenario(
                {"model_mismatch": {"mass": 1.2, "inertia": 0.8}},
                "the true mass 20 % above, the inertia 20 % below the model's",
            ),
            "noisy": Scenario(
                {"observation_noise": (0.01, 0.01, 0.02, 0.05, 0.05, 0.1), "action_noise": 0.05},
                "state noise 1 cm / 0.02 rad / 5 cm/s / 0.1 rad/s, input noise 5 % of the half-range (std)",
            ),
        },
        robust_bound=0.25,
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
        # Gusts on every robot's acceleration (DECISIONS.md#scenarios).
        scenarios={
            "disturbed": Scenario(
                {"disturbance": "gust", "disturbance_bound": 0.1},
                "gusts of 0.1 m/s^2 on every robot's acceleration, a random direction held 10 steps",
            ),
        },
        robust_bound=0.1,
        # Not a Table I task: its experiment is the scaling study over n_robots (safe-nav scaling,
        # DECISIONS.md#scaling-tuning for the per-value planner settings and budgets).
        comparison=False,
        scaling=ScalingStudy(
            env_kwarg="n_robots",
            values=(1, 2, 4, 8, 16),
            # Two episodes per value, one at 16 robots: the default study fits 20 min (DECISIONS.md#scaling-study).
            episodes=(2, 2, 2, 2, 1),
            samples=1024,
            max_samples=(16384,) * 5,
            ladder_budget=150.0,
            match_tolerance=0.01,
            # DECISIONS.md#scaling-tuning: per value the lowest cost over safe episodes of a small sweep
            # (GMPC: horizon, penalty weight / margin, iterations; MPPI: temperature, noise, horizon);
            # the -CBF rows take their planner's settings.
            overrides={
                1: _tuned({"horizon": 40}, {"horizon": 40, "noise_scale": 0.5}),
                2: _tuned({"horizon": 40, "penalty_weight": 3.0}, {"temperature": 0.1}),
                4: _tuned({"horizon": 40, "penalty_weight": 3.0}, {"temperature": 0.1}),
                8: _tuned({"max_iterations": 50}, {"noise_scale": 0.5}),
                16: _tuned({"penalty_weight": 5.0}, {"noise_scale": 0.5}),
            },
        ),
    )
)
