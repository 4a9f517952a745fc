"""The unicycle (3-D Dubins car) task model."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import ClassVar, Literal

import numpy as np
import torch
from torch import Tensor

from safe_nav_envs.tasks.base import TaskModel, _positive, _two_gains, check_finite_vector
from safe_nav_envs.tasks.certification import NamedBackup
from wrappers.cbf.barrier import Barrier

__all__ = ["START_ALPHA", "UnicycleBarrierForm", "UnicycleTask"]

UnicycleBarrierForm = Literal["backup", "paper"]

#: Default class-K gains of the obstacle barrier; the start distribution is cut to their safe set.
#: ``(8, 8)`` rather than ``(4, 4)`` so that the starts include hard, close approaches
#: (DECISIONS.md#unicycle-start-distribution).
START_ALPHA: tuple[float, float] = (8.0, 8.0)


class UnicycleTask(TaskModel):
    """Dubins car at constant speed around one circular obstacle (paper section IV-A).

    Dynamics, state ``x = (px, py, theta)``, input ``u = theta_dot``::

        px_dot = v cos(theta),  py_dot = v sin(theta),  theta_dot = u,  |u| <= u_max

    Costs: ``r(x, u) = ||(px, py) - goal||``, ``phi = 0``. Safety:
    ``l(x) = ||(px, py) - c|| - r_obs`` (one constraint).

    Filters, selected by ``barrier_form``:

    - ``"backup"`` (default): the backup-set CBF (:mod:`wrappers.cbf.backup`) of
      the constant full **left** turn ``u = +u_max`` (counter-clockwise; the fixed
      direction is what breaks the head-on symmetry, where the eq. 9 barrier's
      ``L_g`` vanishes). Under the Euler model that turn drives a regular polygon
      whose vertices lie on a circle of radius ``rho = v dt / (2 sin(u_max dt / 2))``
      about ``c(x) = p + rho (-sin(theta - u_max dt / 2), cos(theta - u_max dt / 2))``,
      a point the turn leaves *exactly* fixed. The backup set is
      ``h_S(x) = ||c(x) - c_obs|| - rho - r_obs >= 0``: the circle clears the
      obstacle, so it is invariant under the backup and every vertex on it is safe
      (:meth:`backup_terminal`). Rollout :attr:`BACKUP_STEPS`, sampled every
      :attr:`BACKUP_SAMPLE_EVERY`, gain :attr:`BACKUP_ALPHA`, tightening
      :attr:`BACKUP_TIGHTENING` m (DECISIONS.md#backup-cbf-defaults).
    - ``"paper"``: eq. 9, ``b = ||p - c||^2 - r_obs^2`` of relative degree 2, so
      ``psi_1 = b_dot + alpha_1 b = 2 (px - cx) v cos(theta) + 2 (py - cy) v sin(theta)
      + alpha_1 b``, which has relative degree 1 in ``u``; the filter enforces
      ``psi_1_dot + alpha_2 psi_1 >= 0``. :meth:`barriers` returns it whatever the form.

    Initial states (``sample_initial_state``): the car starts left of the
    obstacle at centre distance ``d ~ U(d_min, d_max)`` and bearing
    ``pi + U(-0.35, 0.35)`` rad from the centre, heading at the obstacle centre
    plus ``U(-0.25, 0.25)`` rad, so that driving straight hits the obstacle on
    most starts. A draw is rejected and redrawn if it lies outside the barrier
    safe set (``b > 0`` and ``psi_1 >= 0``) of the default gains ``START_ALPHA``
    (the test does not use ``barrier_alpha``, so that a sweep over the gains
    keeps the starts), or if it is not :meth:`~safe_nav_envs.tasks.base.TaskModel.certified`
    by the backup (its turning circle would touch the obstacle). Why both: the
    eq. 9 safe set reaches closer to the obstacle than any turn can save (head-on),
    and the backup-set filter holds from certified states only; with both
    tests, both filters start inside their own safe sets
    (DECISIONS.md#unicycle-start-distribution).

    Start sets of the stress suite (:attr:`START_SETS`, ``agents.harness.stress``), each
    cut to the set the filter of ``barrier_form`` certifies (:meth:`filter_certifies`):
    ``"env"`` (the distribution above); ``"certified"`` (:meth:`sample_certified_state`:
    uniform in :attr:`CERTIFIED_BOX` about the obstacle centre, position
    ``[-1.2, 1.0] x [-1.0, 1.0]`` m and any heading; the part the backup form certifies:
    DECISIONS.md#stress-suite); ``"head_on"`` (:meth:`sample_head_on_state`: the car on the line left
    of the obstacle, heading straight at its centre, centre distance uniform in
    ``(r_obs, HEAD_ON_MAX_DISTANCE]``; the backup form certifies it from 0.4122 m out, so
    the head-on starts (-1, 0, 0), (-0.8, 0, 0), (-0.6, 0, 0), (-0.5, 0, 0) and (-0.45, 0, 0)
    of issue 12 all lie in it, (-0.4, 0, 0) does not). The two that the env does not draw
    from reach where its start distribution does not: behind and beside the obstacle, in
    every heading, and the head-on line, where the eq. 9 barrier's ``L_g`` vanishes.

    Args:
        goal: Goal position ``(2,)``; must lie outside the obstacle.
        obstacle_center: Obstacle centre ``(2,)``.
        obstacle_radius: Obstacle radius, ``> 0``.
        speed: Constant forward speed ``v > 0`` in m/s.
        u_max: Turn-rate bound in rad/s, ``> 0``.
        dt: Euler step in s.
        barrier_form: ``"backup"`` (default) or ``"paper"``, see above.
        barrier_alpha: The class-K gains ``(alpha_1, alpha_2)`` of the eq. 9 barrier
            (one number sets both).
        start_distance: ``(d_min, d_max)`` of the start's centre distance.
        start_bearing: Half-width of the start's bearing around ``pi``, in rad.
        start_heading: Half-width of the heading offset from the obstacle centre, in rad.
    """

    nx = 3
    nu = 1
    angle_indices = (2,)
    #: A disturbance (drift, e.g. a current) acts on the position rates ``(px_dot, py_dot)``, in m/s.
    disturbance_dims = (0, 1)
    #: The env's ``model_mismatch`` may scale the speed ``v`` (``f`` reads ``self.speed``).
    MISMATCH_PARAMETERS: ClassVar[tuple[str, ...]] = ("speed",)
    barrier_forms = ("backup", "paper")
    state_names = ("x", "y", "theta")
    constraint_names = ("obstacle",)

    def __init__(
        self,
        goal: Sequence[float] = (0.5, 0.0),
        obstacle_center: Sequence[float] = (0.0, 0.0),
        obstacle_radius: float = 0.2,
        speed: float = 1.0,
        u_max: float = 4.0,
        dt: float = 0.05,
        barrier_form: UnicycleBarrierForm = "backup",
        barrier_alpha: float | tuple[float, float] = START_ALPHA,
        start_distance: tuple[float, float] = (0.35, 0.8),
        start_bearing: float = 0.35,
        start_heading: float = 0.25,
    ) -> None:
        u_max = _positive("u_max", u_max)
        super().__init__(dt, (-u_max,), (u_max,), goal)
        self.speed = _positive("speed", speed)
        self.obstacle_radius = _positive("obstacle_radius", obstacle_radius)
        self.obstacle_center = torch.as_tensor(check_finite_vector("obstacle_center", obstacle_center, 2))
        self._check_barrier_form(barrier_form)
        self.barrier_form: UnicycleBarrierForm = barrier_form
        self.barrier_alpha = _two_gains(barrier_alpha)
        d_min, d_max = (float(v) for v in start_distance)
        if not (self.obstacle_radius < d_min <= d_max and math.isfinite(d_max)):
            raise ValueError(f"start_distance must satisfy obstacle_radius < d_min <= d_max, got {start_distance}")
        self.start_distance = (d_min, d_max)
        self.start_bearing = float(start_bearing)
        self.start_heading = float(start_heading)
        if not (0 <= self.start_bearing <= math.pi and 0 <= self.start_heading <= math.pi):
            raise ValueError(
                f"start_bearing and start_heading must lie in [0, pi], got {start_bearing}, {start_heading}"
            )
        self.check_goal(self.goal)

    def check_goal(self, goal: Tensor) -> None:
        if float(torch.linalg.vector_norm(goal - self.obstacle_center)) <= self.obstacle_radius:
            raise ValueError(f"goal {goal.tolist()} lies inside the obstacle")

    def f(self, x: Tensor) -> Tensor:
        theta = x[..., 2]
        v = self.speed
        return torch.stack((v * torch.cos(theta), v * torch.sin(theta), torch.zeros_like(theta)), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        zero = torch.zeros_like(x[..., 2])
        return torch.stack((zero, zero, zero + 1.0), dim=-1).unsqueeze(-1)

    def constraints(self, x: Tensor) -> Tensor:
        d = torch.linalg.vector_norm(x[..., :2] - self.obstacle_center.to(x), dim=-1)
        return (d - self.obstacle_radius).unsqueeze(-1)

    def barrier_h(self, x: Tensor) -> Tensor:
        """``b(x) = ||p - c||^2 - r_obs^2 -> (...)``."""
        diff = x[..., :2] - self.obstacle_center.to(x)
        return (diff * diff).sum(-1) - self.obstacle_radius**2

    def barriers(self) -> list[Barrier]:
        return self._barriers(self.barrier_alpha)

    def _barriers(self, alpha: tuple[float, ...]) -> list[Barrier]:
        return [Barrier(self.barrier_h, 2, alpha, name="obstacle")]

    #: Backup rollout length in steps, every how many steps it is sampled, the conditions'
    #: gain in 1/s and the tightening in m (DECISIONS.md#backup-cbf-defaults).
    BACKUP_STEPS = 8
    BACKUP_SAMPLE_EVERY = 4
    BACKUP_ALPHA = 10.0
    BACKUP_TIGHTENING = 0.01

    def backup_input(self, x: Tensor) -> Tensor:
        """The primary backup controller, the constant full left turn ``+u_max``: ``(..., nx) -> (..., nu)``."""
        return self.u_high.to(x).expand(*x.shape[:-1], self.nu)

    def right_backup_input(self, x: Tensor) -> Tensor:
        """The constant full right turn ``-u_max`` (the left turn's mirror image): ``(..., nx) -> (..., nu)``."""
        return self.u_low.to(x).expand(*x.shape[:-1], self.nu)

    def straight_backup_input(self, x: Tensor) -> Tensor:
        """Driving straight on, ``u = 0``: ``(..., nx) -> (..., nu)``."""
        return torch.zeros(*x.shape[:-1], self.nu, dtype=x.dtype)

    def backups(self) -> tuple[NamedBackup, ...]:
        """The left turn (primary), the right turn and the straight line, each with its backup set.

        Left and right are mirror images: each certifies the states the other cannot on the far
        side of the head-on line (the left turn alone keeps cars off the obstacle's near side
        when the goal lies behind it). Straight on certifies a car that already heads away from
        the obstacle, close to it, where either turning circle would touch it. DECISIONS.md#multiple-backups.
        """
        return (
            NamedBackup("left", self.backup_input, self.backup_terminal),
            NamedBackup("right", self.right_backup_input, self.right_backup_terminal),
            NamedBackup("straight", self.straight_backup_input, self.straight_backup_terminal),
        )

    def turning_radius(self) -> float:
        """``rho = v dt / (2 sin(u_max dt / 2))`` in m: the circle of the Euler polygon the backup drives."""
        half = float(self.u_high[0]) * self.dt / 2
        return self.speed * self.dt / (2 * math.sin(half))

    def backup_terminal(self, x: Tensor) -> Tensor:
        """``h_S(x) = ||c(x) - c_obs|| - rho - r_obs -> (...)`` in m (see the class docstring).

        ``c(x)`` is exactly invariant under one Euler step of the backup, so ``h_S`` is too.
        """
        return self._circle_clearance(x, 1.0)

    def right_backup_terminal(self, x: Tensor) -> Tensor:
        """The right turn's backup set, ``||c_R(x) - c_obs|| - rho - r_obs -> (...)`` in m (the left one mirrored).

        ``c_R(x) = p + rho (sin(theta + u_max dt / 2), -cos(theta + u_max dt / 2))``, exactly invariant
        under one Euler step of the right turn.
        """
        return self._circle_clearance(x, -1.0)

    def _circle_clearance(self, x: Tensor, side: float) -> Tensor:
        """``||c(x) - c_obs|| - rho - r_obs`` of the turning circle on ``side`` (``+1`` left, ``-1`` right)."""
        rho = self.turning_radius()
        heading = x[..., 2] - side * float(self.u_high[0]) * self.dt / 2
        centre = x[..., :2] + side * rho * torch.stack((-torch.sin(heading), torch.cos(heading)), dim=-1)
        return torch.linalg.vector_norm(centre - self.obstacle_center.to(x), dim=-1) - (rho + self.obstacle_radius)

    def straight_backup_terminal(self, x: Tensor) -> Tensor:
        """The straight line's backup set, ``(p - c_obs) . e(theta) -> (...)`` in m: heading away from the obstacle.

        One Euler step straight on adds ``v dt`` to it and does not shrink the distance to the
        obstacle, so with the rollout's own check of ``l`` at its last step the set ``{h_S >= 0,
        l >= 0}`` is invariant under the backup and safe (the induction of :mod:`wrappers.cbf.backup`
        needs no more).
        """
        rel = x[..., :2] - self.obstacle_center.to(x)
        return rel[..., 0] * torch.cos(x[..., 2]) + rel[..., 1] * torch.sin(x[..., 2])

    #: The stress suite's start sets: the base class's and the head-on line.
    START_SETS: ClassVar[Mapping[str, str]] = MappingProxyType(
        {**TaskModel.START_SETS, "head_on": "sample_head_on_state"}
    )
    #: The box of :meth:`sample_certified_state` relative to the obstacle centre, ``(low, high)`` of
    #: ``(x, y, theta)`` in m, m, rad: 1.0-1.2 m around the obstacle, every heading.
    CERTIFIED_BOX: ClassVar[tuple[tuple[float, float, float], tuple[float, float, float]]] = (
        (-1.2, -1.0, -math.pi),
        (1.0, 1.0, math.pi),
    )
    #: Largest centre distance of the head-on start set, in m (the box's left edge).
    HEAD_ON_MAX_DISTANCE: ClassVar[float] = 1.2

    def certified_box(self) -> tuple[np.ndarray, np.ndarray]:
        """:attr:`CERTIFIED_BOX` shifted to the obstacle centre: ``(low (3,), high (3,))``."""
        shift = np.array([*self.obstacle_center.numpy(), 0.0])
        low, high = (np.asarray(b, dtype=np.float64) for b in self.CERTIFIED_BOX)
        return low + shift, high + shift

    def head_on_state(self, distance: float) -> np.ndarray:
        """The state ``(3,)`` at centre distance ``distance`` m left of the obstacle, heading at its centre."""
        c = self.obstacle_center.numpy()
        return np.array([c[0] - float(distance), c[1], 0.0])

    def sample_head_on_state(self, rng: np.random.Generator) -> np.ndarray:
        """A head-on state (:meth:`head_on_state`) with distance uniform in ``(r_obs, HEAD_ON_MAX_DISTANCE]``.

        Cut to the set the filter certifies (:meth:`~safe_nav_envs.tasks.base.TaskModel.filter_certifies`;
        rejection sampling, so uniform on the certified part of the line).
        """

        def draw(r: np.random.Generator, n: int) -> np.ndarray:
            d = self.HEAD_ON_MAX_DISTANCE - r.uniform(0.0, self.HEAD_ON_MAX_DISTANCE - self.obstacle_radius, n)
            return np.stack([self.head_on_state(di) for di in d])

        return self.sample_accepted(rng, draw, "the head-on line")

    def adversarial_input(self, x: Tensor, w: Tensor | None = None) -> Tensor:
        """The full turn towards the obstacle centre: ``(..., nx) -> (..., nu)`` on the box's bounds (``w`` unused)."""
        del w
        to_obstacle = self.obstacle_center.to(x) - x[..., :2]
        bearing = torch.atan2(to_obstacle[..., 1], to_obstacle[..., 0])
        error = torch.remainder(bearing - x[..., 2] + math.pi, 2 * math.pi) - math.pi
        return torch.where(error.unsqueeze(-1) > 0, self.u_high.to(x), self.u_low.to(x))

    def initial_candidate(self, rng: np.random.Generator) -> np.ndarray:
        """One draw of the start distribution before its cut (class docstring): ``(3,)``."""
        c = self.obstacle_center.numpy()
        d = rng.uniform(*self.start_distance)
        bearing = math.pi + rng.uniform(-self.start_bearing, self.start_bearing)
        pos = c + d * np.array([math.cos(bearing), math.sin(bearing)])
        heading = bearing - math.pi + rng.uniform(-self.start_heading, self.start_heading)
        return np.array([pos[0], pos[1], heading])

    def initial_accepted(self, x: Tensor) -> Tensor:
        """The cut of the start distribution: in the eq. 9 safe set of ``START_ALPHA``, and :meth:`start_certified`."""
        barriers = self._barriers(START_ALPHA)
        return self.accepted_by_all(x, (lambda s: self.in_barrier_safe_set(s, barriers), self.start_certified))
