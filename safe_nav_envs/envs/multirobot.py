"""``SafeNav/MultiRobot-v0``: N double-integrator robots swap places without touching each other or the walls."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.patches import Circle, Rectangle

from safe_nav_envs.envs.base import TaskEnv
from safe_nav_envs.envs.vector import SafeNavVectorEnv
from safe_nav_envs.tasks.multirobot import MultiRobotTask

__all__ = ["MultiRobotEnv", "MultiRobotVectorEnv"]


class MultiRobotEnv(TaskEnv):
    """Swap ``N`` disc robots to the antipodal points of their start circle in a walled arena.

    ## Description
    The task whose dimension is a parameter (``n_robots``): ``N`` planar robots with
    double-integrator dynamics ``p_i_ddot = u_i`` start at rest on a circle and must each
    reach the antipodal point, so all of them meet at the centre and must pass each other.
    The dynamics, costs, constraints and barriers live in the public task model
    ``env.unwrapped.task`` (a :class:`~safe_nav_envs.tasks.MultiRobotTask`); one step is one
    explicit Euler step of it (``dt = 0.05`` s).

    ## Action Space
    ``Box(-a_max, a_max, (2 N,), float32)``: each robot's acceleration ``(ax_i, ay_i)`` in
    m/s^2, robot by robot (``a_max = 1``). Actions outside the box are clipped (flagged in
    ``info["action_clipped"]``); non-finite actions or a wrong shape raise ``ValueError``.

    ## Observation Space
    ``Box(-high, high, (4 N,), float32)``, the state ``(px_1, py_1, vx_1, vy_1, ..., px_N,
    py_N, vx_N, vy_N)`` in m and m/s, with ``high = 3 L`` for positions and 10 m/s for
    velocities (``L`` the arena's half-width).

    ## Rewards
    ``-(1/N) sum_i ||p_i - goal_i|| dt`` per step (the mean distance of the robots to their
    goals, the running cost of the task), minus ``collision_penalty`` on a step that ends
    unsafe (two robots overlap or one touches a wall).

    ## Starting State
    Robot ``i`` at rest, uniform in the disc of radius ``start_jitter`` (0.05 m) about
    ``start_radius (cos t_i, sin t_i)``, ``t_i = 2 pi i / N``, drawn from the env's generator.
    With a ``disturbance`` the draw is also redrawn unless the backup certificate holds
    robustly at ``disturbance_bound`` (``task.start_certified``). ``reset(options={"initial_state":
    ..., "goal": ...})`` overrides the start and the goals (``(2 N,)``, validated).

    ## Episode End
    Terminated when the state is unsafe (``l(x) <= 0``) if ``terminate_on_collision`` (the
    default); truncated after 100 steps (5 s, ``max_episode_steps`` of the registration) or
    when the state leaves the observation box.

    ## Arguments
    ``gym.make("SafeNav/MultiRobot-v0", n_robots=4, robot_radius=0.1, arena_half_width=1.5,
    start_radius=1.0, start_jitter=0.05, a_max=1.0, dt=0.05, barrier_form="backup",
    barrier_alpha=(3.0, 3.0), terminate_on_collision=True, collision_penalty=10.0,
    render_mode=None)``. ``barrier_form`` picks the filter ``CBFSafetyFilter(env)`` builds:
    ``"backup"`` (default; the backup-set CBF of "every robot brakes") or ``"pairwise"`` (one
    relative-degree-2 barrier per pair and per wall, gains ``barrier_alpha``), see
    :class:`~safe_nav_envs.tasks.MultiRobotTask`. Impossible values (``n_robots < 1``,
    non-positive lengths, a start circle that does not fit the arena or whose neighbours can
    overlap, an unknown ``barrier_form``) raise ``ValueError``. As in every SafeNav env, the
    keywords other than the env's own go to the task class, and the perturbations are one
    ``perturbations`` mapping (``disturbance``, ``disturbance_bound``, ``gust_steps``,
    ``action_noise``, ``observation_noise``; :mod:`safe_nav_envs.envs.perturbations`);
    a disturbance is an acceleration on every robot's velocity rates (``task.disturbance_dims``),
    in m/s^2. The task has no mismatch parameters.

    ## Info keys
    At reset and every step: ``state`` (float64 copy of the state), ``unsafe`` (``l(x) <=
    0``), ``cost`` (the same indicator as a float), ``safety_margin`` (``l(x)``, m: the smallest
    pair separation ``||p_i - p_j|| - 2 r`` or wall distance), ``distance_to_goal`` (the
    *largest* robot-to-goal distance, m), ``action_clipped``; every step also
    ``out_of_bounds`` and ``step_cost``; with a perturbation on ``true_state``,
    ``applied_action`` and ``disturbance`` (``(2 N,)``), as in the other SafeNav envs.
    """

    task_class = MultiRobotTask
    task: MultiRobotTask

    @classmethod
    def observation_high(cls, task: MultiRobotTask) -> np.ndarray:
        """The observation box's half-widths ``(nx,)``."""
        return np.tile([3 * task.arena_half_width, 3 * task.arena_half_width, 10.0, 10.0], task.n_robots)

    def draw_scene(self, ax: Any, trajectory: np.ndarray) -> None:
        """Every robot's path and its disc at the end of ``trajectory (T, nx)``, one colour per robot."""
        self.draw_background(ax)
        n = self.task.n_robots
        paths = trajectory.reshape(len(trajectory), n, 4)
        colours = [f"C{i % 10}" for i in range(n)]
        for i in range(n):
            ax.plot(paths[:, i, 0], paths[:, i, 1], "-", color=colours[i], lw=1.2, zorder=3)
        self.draw_vehicle(ax, trajectory[-1], colours)

    def draw_background(self, ax: Any) -> None:
        task = self.task
        half, pad = task.arena_half_width, 0.1
        for corner, w, h in [
            ((-half - pad, -half - pad), 2 * (half + pad), pad),
            ((-half - pad, half), 2 * (half + pad), pad),
            ((-half - pad, -half), pad, 2 * half),
            ((half, -half), pad, 2 * half),
        ]:
            ax.add_patch(Rectangle(corner, w, h, color="0.3", zorder=1))
        goals = task.goal.numpy().reshape(-1, 2)
        ax.plot(goals[:, 0], goals[:, 1], "x", color="tab:green", markersize=6, zorder=2)
        ax.set_xlim(-half - pad, half + pad)
        ax.set_ylim(-half - pad, half + pad)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")

    def draw_vehicle(self, ax: Any, state: np.ndarray, color: str | Sequence[str]) -> None:
        """Every robot's disc at ``state (nx,)``; ``color`` one colour or one per robot."""
        n = self.task.n_robots
        colours = [color] * n if isinstance(color, str) else list(color)
        for i, (px, py) in enumerate(state.reshape(n, 4)[:, :2]):
            ax.add_patch(Circle((float(px), float(py)), self.task.robot_radius, color=colours[i], alpha=0.8, zorder=4))


class MultiRobotVectorEnv(SafeNavVectorEnv):
    """``gym.make_vec("SafeNav/MultiRobot-v0", num_envs=N)``: the vector env of :class:`MultiRobotEnv`.

    A :class:`~safe_nav_envs.envs.vector.SafeNavVectorEnv`, the registration's importable
    ``vector_entry_point`` (``gym.spec(id).to_json()`` needs a string there); arguments,
    spaces and info are the vector env's, see its docstring.
    """

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__(MultiRobotEnv, num_envs, **kwargs)
