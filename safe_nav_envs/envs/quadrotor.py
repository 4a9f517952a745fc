"""``SafeNav/QuadrotorRoom-v0``: a planar quadrotor that must stay inside a room."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from matplotlib.patches import Rectangle

from safe_nav_envs.envs.base import TaskEnv
from safe_nav_envs.envs.vector import SafeNavVectorEnv
from safe_nav_envs.tasks.quadrotor import QuadrotorRoomTask

__all__ = ["QuadrotorRoomEnv", "QuadrotorRoomVectorEnv"]


class QuadrotorRoomEnv(TaskEnv):
    """Fly a planar quadrotor to the room centre without touching walls, floor or ceiling.

    ## Description
    The quadrotor task of the paper (section IV-B). State
    ``(x, z, theta, x_dot, z_dot, theta_dot)``, inputs thrust ``F`` and torque
    ``M``, with the paper's dynamics exactly::

        m x_ddot = F cos(theta),   m z_ddot = F sin(theta) - m g,   J theta_ddot = -M

    The thrust points along ``theta``: **hover is at theta = pi/2** with
    ``F = m g`` (not at 0 as in most planar-quadrotor papers). The public task
    model ``env.unwrapped.task`` (a
    :class:`~safe_nav_envs.tasks.QuadrotorRoomTask`) holds the dynamics, costs,
    walls and barriers; one step is one explicit Euler step of it
    (``task.step``, then ``task.wrap_angles``).

    Parameters (the paper gives none): ``m = 1`` kg (so eq. 10 holds as printed,
    without ``1/m``), ``J = 0.1`` kg m^2, ``g = 9.81`` m/s^2.

    ## Action Space
    ``Box((0, -1), (2 m g, 1), (2,), float32)``: thrust ``F in [0, 2 m g]`` N (a
    thrust-to-weight ratio of 2) and torque ``M in [-1, 1]`` N m (angular
    acceleration up to 10 rad/s^2). Out-of-box actions are clipped and flagged
    in ``info["action_clipped"]``; NaN/inf or a wrong shape raises ``ValueError``.

    ## Observation Space
    ``Box`` of the full state in float32 with bounds ``|x|, |z| <= 10`` m,
    ``|x_dot|, |z_dot| <= 50`` m/s, ``|theta_dot| <= 200`` rad/s and
    ``theta`` wrapped into ``[-pi, pi)`` after every step. Under ``observation_noise``
    the observation is the noisy state (see Arguments).

    ## Rewards
    ``-||(x, z) - goal|| * dt`` of the state before the step, minus
    ``collision_penalty`` (default 10) on a step that ends in a wall.

    ## Starting State
    Position uniform in the room shrunk by 0.25 m, ``theta = pi/2 + U(-0.3, 0.3)``,
    a velocity of speed ``U(0.5, 2.0)`` m/s in a uniformly random direction (so
    many starts are carried at a wall), ``theta_dot ~ U(-1, 1)``; draws outside
    the barrier safe set (every wall distance ``b > 0`` and
    ``psi_1 = b_dot + alpha b >= 0``) are redrawn, and so are draws the backup-set
    filter does not certify (``task.certified``: the brake-and-hover backup hits
    a wall within 2 s or does not come to rest clear of them): the barrier safe
    set alone admits starts no controller can save under the input bounds, and
    the default filter holds from certified states
    (DECISIONS.md#quadrotor-start-distribution). With a ``disturbance``, draws
    not certified robustly at ``disturbance_bound`` (``task.start_certified``: the
    brake-and-hover stays clear of the walls under the worst disturbance, to first
    order) are redrawn too, so that safety is possible from every start
    (DECISIONS.md#robust-starts); the other options leave the starts alone.
    ``reset(options=...)`` accepts ``initial_state`` and ``goal`` (validated).

    ## Episode End
    Terminated on touching a wall, the floor or the ceiling (``l(x) <= 0``) if
    ``terminate_on_collision`` (default); truncated after 60 steps (3 s) or
    when the state leaves the observation box.

    ## Arguments
    ``gym.make("SafeNav/QuadrotorRoom-v0", goal=(0.0, 1.0), mass=1.0, inertia=0.1,
    gravity=9.81, thrust_max=None (= 2 m g), torque_max=1.0,
    room=(-0.9, 0.9, 0.1, 1.9), dt=0.05, barrier_form="backup", barrier_alpha=3.0,
    terminate_on_collision=True, collision_penalty=10.0, render_mode=None)``.
    ``barrier_form`` (the filter ``CBFSafetyFilter(env)`` builds) is one of
    ``QuadrotorRoomTask.barrier_forms``: ``"backup"`` (default), ``"exact"``,
    ``"paper"`` or ``"torque_aware"`` (see Constraints);
    ``barrier_alpha`` is one class-K gain for every order or one per order
    (``"torque_aware"``: four, the torque rows' orders, of which the walls use
    the first two). The paper's goal ``(0, 0)`` lies inside its own floor
    (``z > 0.1``); the default goal is the room centre ``(0, 1)``. A goal
    outside the room, a degenerate room, non-positive physical parameters, an
    unknown ``barrier_form`` (the message lists the valid ones) or gains of the
    wrong number or sign raise ``ValueError``.

    The keywords other than the env's own go to the task class, and the perturbations
    (all off by default; off, the env is bitwise the unperturbed one) are one
    ``perturbations`` mapping, as in every :class:`~safe_nav_envs.envs.base.TaskEnv`
    (the options and their defaults: :class:`~safe_nav_envs.envs.unicycle.UnicycleEnv`,
    :mod:`safe_nav_envs.envs.perturbations`). Here:

    - ``disturbance``: a wind ``d`` on the translational accelerations
      ``(x_ddot, z_ddot)`` (``task.disturbance_dims``), in m/s^2 (a force per unit mass),
      ``||d||_2 <= disturbance_bound``; the step adds ``dt d`` to ``(x_dot, z_dot)``.
      ``"uniform"``: drawn uniformly in the disc at every step. ``"gust"``: at the bound,
      in a direction uniform on the circle, held for ``gust_steps`` steps, then redrawn (a
      persistent push at the bound: what a robust filter's guarantee must cover, and what
      zero-mean per-step draws average out).
    - ``model_mismatch``: relative factors on ``QuadrotorRoomTask.MISMATCH_PARAMETERS``
      (``{"mass": 1.2, "inertia": 0.8}``; each in ``[0.1, 10]``). The env steps the true model
      while ``env.unwrapped.task``, which planners and the filter get, stays the nominal
      one; the input box stays the nominal one (``thrust_max`` of the nominal mass: the
      actuators are known, the vehicle is not). Fixed for the env's lifetime.
    - ``action_noise``: the applied input is ``clip(clip(u) + n)`` in the box, ``n``
      Gaussian per input with std ``action_noise`` times that input's half-range
      (``thrust_max / 2``, ``torque_max``), drawn per step.
    - ``observation_noise``: one std for every coordinate or six (state units): Gaussian
      noise on the observation and ``info["state"]`` (what a filter reading
      ``info["state"]`` sees), theta wrapped, clipped into the observation box.

    The draws come from a generator spawned from ``np_random`` at every reset, never from
    ``np_random`` itself: the starts are the unperturbed env's, and the same seed gives
    the same noise. Bad values raise ``ValueError`` as for ``SafeNav/Unicycle-v0``.

    ## Info keys
    As for ``SafeNav/Unicycle-v0``: ``state``, ``unsafe`` (bool, ``l(x) <= 0``),
    ``cost`` (``unsafe`` as 1.0/0.0, safety-gymnasium's convention),
    ``safety_margin`` (``l(x)``: the smallest wall distance, m),
    ``distance_to_goal``, ``action_clipped`` and, every step, ``out_of_bounds`` and
    ``step_cost`` (``r(x_k, u_k) dt`` of the applied input). With any perturbation on,
    also ``true_state`` (the true state, for evaluation only; ``state`` is then what the
    sensors read), and every step ``applied_action`` (``(2,)``, the input applied with its
    noise, clipped) and ``disturbance`` (``(2,)``, the step's ``d`` in m/s^2, zeros without
    one); the flags, margins, costs and reward belong to the true state, as there.

    ## Constraints
    Four, ``(ceiling, floor, right, left) = (1.9 - z, z - 0.1, 0.9 - x, 0.9 + x)``;
    ``l(x)`` is their minimum. The default filter is the backup-set CBF of the
    brake-and-hover controller ``task.backup_input`` (``barrier_form="backup"``:
    acts on thrust and torque, safe for every nominal action from every start).
    The explicit barriers: one per wall, either the exact HOCBF
    (relative degree 2 in ``F``; ``barrier_form="exact"``) or the
    paper's eq. 10 (relative degree 3, thrust held constant;
    ``barrier_form="paper"``), or the exact ones plus one per wall of relative
    degree 4 in the torque ``M`` (input held constant, linearised at the
    nominal input; ``barrier_form="torque_aware"``, eight barriers), see
    :class:`~safe_nav_envs.tasks.QuadrotorRoomTask`. ``"exact"`` is
    the safer of the first two under the CBF filter
    (``wrappers.CBFSafetyFilter``) when the nominal input pushes at a wall, and
    about as safe otherwise (DECISIONS.md#quadrotor-barrier-form). Neither
    guarantees safety here: both act on the thrust only (see the task model's
    docstring). ``"torque_aware"`` can also correct a tilt: under the filter it
    keeps most random-action episodes safe, but not every wall-seeking one
    (DECISIONS.md#quadrotor-torque-aware-walls).
    """

    task_class = QuadrotorRoomTask
    task: QuadrotorRoomTask

    @classmethod
    def observation_high(cls, task: QuadrotorRoomTask) -> np.ndarray:
        """The observation box's half-widths ``(nx,)``."""
        return np.array([10.0, 10.0, np.pi, 50.0, 50.0, 200.0])

    def draw_background(self, ax: Any) -> None:
        x_min, x_max, z_min, z_max = self.task.room
        pad = 0.15
        width, height = x_max - x_min + 2 * pad, z_max - z_min
        for corner, w, h in [
            ((x_min - pad, z_min - pad), width, pad),  # floor
            ((x_min - pad, z_max), width, pad),  # ceiling
            ((x_min - pad, z_min), pad, height),  # left wall
            ((x_max, z_min), pad, height),  # right wall
        ]:
            ax.add_patch(Rectangle(corner, w, h, color="0.3", zorder=1))
        goal = self.task.goal.numpy()
        ax.plot(goal[0], goal[1], "o", color="tab:green", markersize=8, zorder=2)
        ax.set_xlim(x_min - pad, x_max + pad)
        ax.set_ylim(z_min - pad, z_max + pad)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("z [m]")

    def draw_vehicle(self, ax: Any, state: np.ndarray, color: str) -> None:
        x, z, th = state[:3]
        # The body is perpendicular to the thrust direction theta.
        bx, bz = 0.08 * math.sin(th), -0.08 * math.cos(th)
        ax.plot([x - bx, x + bx], [z - bz, z + bz], "-", color=color, lw=3, zorder=4)
        ax.arrow(x, z, 0.06 * math.cos(th), 0.06 * math.sin(th), width=0.008, color=color, zorder=4)


class QuadrotorRoomVectorEnv(SafeNavVectorEnv):
    """``gym.make_vec("SafeNav/QuadrotorRoom-v0", num_envs=N)``: the vector env of :class:`QuadrotorRoomEnv`.

    A :class:`~safe_nav_envs.envs.vector.SafeNavVectorEnv`, the registration's importable
    ``vector_entry_point`` (``gym.spec(id).to_json()`` needs a string there); arguments,
    spaces and info are the vector env's, see its docstring.
    """

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__(QuadrotorRoomEnv, num_envs, **kwargs)
