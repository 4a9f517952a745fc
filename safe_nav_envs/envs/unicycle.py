"""``SafeNav/Unicycle-v0``: a Dubins car that must pass a circular obstacle."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.patches import Circle

from safe_nav_envs.envs.base import TaskEnv
from safe_nav_envs.envs.vector import SafeNavVectorEnv
from safe_nav_envs.tasks.unicycle import UnicycleTask

__all__ = ["UnicycleEnv", "UnicycleVectorEnv"]


class UnicycleEnv(TaskEnv):
    """Drive a constant-speed Dubins car to a goal behind a circular obstacle.

    ## Description
    The unicycle task of "Integrating Gradient-Based MPC and Control Barrier
    Functions for Safe and Performant Control" (section IV-A). The car moves at
    constant speed ``v`` and steers with its turn rate; it starts left of an
    obstacle, heading roughly at it, and must reach the goal right of it. The
    dynamics, costs, safety function and barrier live in the public task model
    ``env.unwrapped.task`` (a :class:`~safe_nav_envs.tasks.UnicycleTask`), which
    planners and the CBF filter use directly. One step is one explicit Euler
    step of that model (``task.step``, then ``task.wrap_angles``)::

        x' = x + v cos(theta) dt,  y' = y + v sin(theta) dt,  theta' = theta + u dt

    ## Action Space
    ``Box(-u_max, u_max, (1,), float32)``: the turn rate ``u = theta_dot`` in
    rad/s (default ``u_max = 4``, a turning radius of 0.25 m at 1 m/s, tight
    enough to pass the 0.2 m obstacle from most starts, loose enough that late
    turns fail). Actions outside the box are clipped and flagged in
    ``info["action_clipped"]``; NaN/inf or a wrong shape raises ``ValueError``.

    ## Observation Space
    ``Box((-10, -10, -pi), (10, 10, pi), (3,), float32)``: the full state
    ``(x, y, theta)`` in m, m, rad. ``theta`` is wrapped into ``[-pi, pi)``
    after every step (the model uses it only through its cosine and sine).
    Under ``observation_noise`` the observation is the noisy state (see Arguments).

    ## Rewards
    ``-||(x, y) - goal|| * dt`` of the state before the step (the integrand of
    the paper's eq. 1), minus ``collision_penalty`` (default 10) on a step that
    ends inside the obstacle. The terminal cost is zero.

    ## Starting State
    Centre distance ``d ~ U(0.35, 0.8)`` m, bearing ``pi + U(-0.35, 0.35)`` rad
    from the obstacle centre, heading at the centre plus ``U(-0.25, 0.25)`` rad.
    A draw is redrawn if it lies outside the eq. 9 barrier's safe set (``b > 0``
    and ``psi_1 >= 0`` for the default gains ``alpha = (8, 8)``), so that filter's
    condition holds at every start, or if the backup-set filter does not certify
    it (``task.certified``: the full left turn's circle would come within 1 cm of
    the obstacle), so that the default filter holds from every start
    (DECISIONS.md#unicycle-start-distribution). Many starts
    need a hard turn at once: a planner that hesitates hits the obstacle. With a
    ``disturbance``, a draw is also redrawn unless it is certified robustly at
    ``disturbance_bound`` (``task.start_certified``: the turn's circle clears the
    obstacle even drifted by the worst disturbance), so that safety is possible from
    every start (DECISIONS.md#robust-starts); the other options leave the starts alone.
    ``reset(options={"initial_state": ..., "goal": ...})`` overrides the start
    and the goal (validated; unknown keys raise ``ValueError``).

    ## Episode End
    Terminated when the car enters the obstacle (``l(x) <= 0``) if
    ``terminate_on_collision`` (the default); truncated after 40 steps (2 s, by
    ``max_episode_steps`` in the registration) or when the state leaves the
    observation box. Reaching the goal does not end the episode: the car
    cannot stop, so it circles near the goal.

    ## Arguments
    ``gym.make("SafeNav/Unicycle-v0", goal=(0.5, 0.0), obstacle_center=(0.0, 0.0),
    obstacle_radius=0.2, speed=1.0, u_max=4.0, dt=0.05, barrier_form="backup",
    barrier_alpha=(8.0, 8.0), terminate_on_collision=True, collision_penalty=10.0,
    render_mode=None)``. ``barrier_form`` picks the filter ``CBFSafetyFilter(env)``
    builds: ``"backup"`` (default; the backup-set CBF of the full left turn) or
    ``"paper"`` (eq. 9 with the gains ``barrier_alpha``), see
    :class:`~safe_nav_envs.tasks.UnicycleTask`. Impossible values (non-positive
    radius, speed, ``u_max`` or ``dt``, a goal inside the obstacle, an unknown
    ``barrier_form``) raise ``ValueError``.

    Every keyword but ``terminate_on_collision``, ``collision_penalty``, ``render_mode``
    and ``perturbations`` goes to the task class as it is (the env takes the task's
    arguments once; a keyword the task lacks raises ``TypeError`` naming it).

    Perturbations, all off by default (off, the env is bitwise the unperturbed one;
    :mod:`safe_nav_envs.envs.perturbations`, DECISIONS.md#env-perturbations), are one
    argument, ``perturbations={"disturbance": "gust", "disturbance_bound": 0.1, ...}``
    (a mapping of these options, or a ``Perturbations``): ``disturbance="none"``
    (``"uniform"`` | ``"gust"``), ``disturbance_bound=0.0``, ``gust_steps=10``,
    ``model_mismatch=None``, ``action_noise=0.0``, ``observation_noise=0.0``. Given as
    separate keywords (the arguments before one release) they still work, with a
    ``DeprecationWarning``.

    - ``disturbance``: a drift ``d`` on the position rates ``(x_dot, y_dot)``
      (``task.disturbance_dims``), in m/s, ``||d||_2 <= disturbance_bound``; the step
      adds ``dt d`` to ``(x, y)``. ``"uniform"``: drawn uniformly in the disc at every
      step. ``"gust"``: at the bound, in a direction uniform on the circle, held for
      ``gust_steps`` steps, then redrawn (a persistent push at the bound: what a robust
      filter's guarantee must cover, and what zero-mean per-step draws average out).
    - ``model_mismatch``: relative factors on ``UnicycleTask.MISMATCH_PARAMETERS``
      (``{"speed": 1.1}``: the car drives 10 % faster than the model says; in
      ``[0.1, 10]``). The env steps the true model while ``env.unwrapped.task``, which planners
      and the filter get, stays the nominal one. Fixed for the env's lifetime.
    - ``action_noise``: the applied turn rate is ``clip(clip(u) + n)`` in the box,
      ``n ~ N(0, (action_noise u_max)^2)`` (the std is a fraction of the input's
      half-range), drawn per step.
    - ``observation_noise``: one std for every coordinate or three (m, m, rad): Gaussian
      noise on the observation and ``info["state"]`` (what a filter reading
      ``info["state"]`` sees), theta wrapped, clipped into the observation box.

    The draws come from a generator spawned from ``np_random`` at every reset, never from
    ``np_random`` itself: the starts are the unperturbed env's, and the same seed gives
    the same noise. An unknown ``disturbance`` or mismatch parameter (the message lists
    the allowed ones), a negative or non-finite bound, noise or factor, a bound without a
    disturbance, ``gust_steps`` not an int ``>= 1`` or three-entry noise of another
    length raise ``ValueError``.

    ## Info keys
    At reset and every step: ``state`` (float64 copy of the state), ``unsafe``
    (bool: the state is in the failure set, ``l(x) <= 0``), ``cost`` (the same
    indicator as a float, 1.0 or 0.0: safety-gymnasium's convention, not the
    task cost), ``safety_margin`` (``l(x)``, m), ``distance_to_goal``, ``action_clipped``;
    every step also ``out_of_bounds`` and ``step_cost`` (``r(x_k, u_k) dt`` of the
    applied, clipped input: the increment of the cumulative cost). With any
    perturbation on, also ``true_state`` (float64, at reset and every step: the true
    state, for evaluation only; ``state`` is then what the sensor reads) and, every
    step, ``applied_action`` (float64 ``(1,)``: the input applied, clipped, with its
    noise) and ``disturbance`` (float64 ``(2,)``: the step's ``d`` in m/s, zeros without
    one). ``unsafe``, ``cost``, ``safety_margin``, ``distance_to_goal``, ``step_cost``,
    ``out_of_bounds`` and the reward always belong to the true state and the applied
    input; ``action_clipped`` flags the commanded action.

    ## Constraints
    One: ``l(x) = ||(x, y) - c|| - r_obs > 0``. The default filter is the backup-set
    CBF of the constant full left turn (``barrier_form="backup"``: safe for every
    nominal action from every start, head-on included); the paper's barrier
    (eq. 9, ``barrier_form="paper"``): ``b = ||(x, y) - c||^2 - r_obs^2`` with
    relative degree 2, i.e. ``psi_1 = 2 (x - cx) v cos(theta) + 2 (y - cy) v sin(theta)
    + alpha_1 b`` of relative degree 1 in ``u``; its ``L_g`` vanishes head-on.
    """

    task_class = UnicycleTask
    task: UnicycleTask

    @classmethod
    def observation_high(cls, task: UnicycleTask) -> np.ndarray:
        """The observation box's half-widths ``(nx,)``."""
        return np.array([10.0, 10.0, np.pi])

    def draw_background(self, ax: Any) -> None:
        task = self.task
        c = task.obstacle_center.numpy()
        ax.add_patch(Circle((float(c[0]), float(c[1])), task.obstacle_radius, color="0.3", zorder=1))
        goal = task.goal.numpy()
        ax.plot(goal[0], goal[1], "o", color="tab:green", markersize=8, zorder=2)
        ax.set_xlim(-1.2, 1.0)
        ax.set_ylim(-1.1, 1.1)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")

    def draw_vehicle(self, ax: Any, state: np.ndarray, color: str) -> None:
        x, y, th = state
        ax.arrow(x, y, 0.08 * np.cos(th), 0.08 * np.sin(th), width=0.012, color=color, zorder=4)


class UnicycleVectorEnv(SafeNavVectorEnv):
    """``gym.make_vec("SafeNav/Unicycle-v0", num_envs=N)``: the vector env of :class:`UnicycleEnv`.

    A :class:`~safe_nav_envs.envs.vector.SafeNavVectorEnv`, the registration's importable
    ``vector_entry_point`` (``gym.spec(id).to_json()`` needs a string there); arguments,
    spaces and info are the vector env's, see its docstring.
    """

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__(UnicycleEnv, num_envs, **kwargs)
