"""The unicycle (3-D Dubins car) task model."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from safe_nav_envs.tasks.base import TaskModel, _positive, check_finite_vector
from wrappers.cbf.barrier import Barrier

__all__ = ["START_ALPHA", "UnicycleTask"]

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

    Barrier (paper eq. 9): ``b = ||p - c||^2 - r_obs^2`` of relative degree 2,
    so ``psi_1 = b_dot + alpha_1 b = 2 (px - cx) v cos(theta) + 2 (py - cy) v sin(theta)
    + alpha_1 b``, which has relative degree 1 in ``u``; the filter enforces
    ``psi_1_dot + alpha_2 psi_1 >= 0``.

    Initial states (``sample_initial_state``): the car starts left of the
    obstacle at centre distance ``d ~ U(d_min, d_max)`` and bearing
    ``pi + U(-0.35, 0.35)`` rad from the centre, heading at the obstacle centre
    plus ``U(-0.25, 0.25)`` rad, so that driving straight hits the obstacle on
    most starts. A draw is rejected and redrawn if it lies outside the barrier
    safe set (``b > 0`` and ``psi_1 >= 0``) of the default gains ``START_ALPHA``
    (the test does not use ``barrier_alpha``, so that a sweep over the gains
    keeps the starts), or if the full turn away from the obstacle
    (:meth:`recovery_input`) comes within ``RECOVERY_CLEARANCE`` of it within
    ``RECOVERY_STEPS`` steps. Why both: the safe set of the default gains reaches
    closer to the obstacle than a full turn can save (head-on), so the barrier
    test alone admits starts nobody can save; the turn-away test removes them,
    and its clearance covers a filter that turns later than the full turn
    (gains, distances and loss counts: DECISIONS.md#unicycle-start-distribution).

    Args:
        goal: Goal position ``(2,)``; must lie outside the obstacle.
        obstacle_center: Obstacle centre ``(2,)``.
        obstacle_radius: Obstacle radius, ``> 0``.
        speed: Constant forward speed ``v > 0`` in m/s.
        u_max: Turn-rate bound in rad/s, ``> 0``.
        dt: Euler step in s.
        barrier_alpha: The class-K gains ``(alpha_1, alpha_2)`` of the eq. 9 barrier
            (one number sets both).
        start_distance: ``(d_min, d_max)`` of the start's centre distance.
        start_bearing: Half-width of the start's bearing around ``pi``, in rad.
        start_heading: Half-width of the heading offset from the obstacle centre, in rad.
    """

    nx = 3
    nu = 1
    angle_indices = (2,)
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
        alphas = (barrier_alpha, barrier_alpha) if isinstance(barrier_alpha, int | float) else tuple(barrier_alpha)
        self.barrier_alpha = tuple(_positive(f"barrier_alpha[{i}]", a) for i, a in enumerate(alphas))
        if len(self.barrier_alpha) != 2:
            raise ValueError(f"barrier_alpha must hold 2 gains (alpha_1, alpha_2), got {barrier_alpha}")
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

    #: Steps of the full turn away from the obstacle that a start must survive.
    RECOVERY_STEPS = 40
    #: Clearance in m that the full turn away must keep from the obstacle (default 0.02: the
    #: smallest tried at which no filtered episode was lost, DECISIONS.md#unicycle-start-distribution).
    RECOVERY_CLEARANCE = 0.02

    def recovery_input(self, x: Tensor) -> Tensor:
        """The full turn away from the obstacle: ``-u_max`` if it lies to the car's left, else ``+u_max``.

        Args:
            x: States ``(..., nx)``.

        Returns:
            Inputs ``(..., nu)`` on the box's bounds.
        """
        to_obstacle = self.obstacle_center.to(x) - x[..., :2]
        left = torch.cos(x[..., 2]) * to_obstacle[..., 1] - torch.sin(x[..., 2]) * to_obstacle[..., 0]
        return torch.where(left.unsqueeze(-1) > 0, self.u_low.to(x), self.u_high.to(x))

    def adversarial_input(self, x: Tensor, w: Tensor | None = None) -> Tensor:
        """The full turn towards the obstacle centre: ``(..., nx) -> (..., nu)`` on the box's bounds (``w`` unused)."""
        del w
        to_obstacle = self.obstacle_center.to(x) - x[..., :2]
        bearing = torch.atan2(to_obstacle[..., 1], to_obstacle[..., 0])
        error = torch.remainder(bearing - x[..., 2] + math.pi, 2 * math.pi) - math.pi
        return torch.where(error.unsqueeze(-1) > 0, self.u_high.to(x), self.u_low.to(x))

    def _recoverable(self, x0: np.ndarray) -> bool:
        return self.survives(x0, self.recovery_input, self.RECOVERY_STEPS, self.RECOVERY_CLEARANCE)

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        c = self.obstacle_center.numpy()
        while True:
            d = rng.uniform(*self.start_distance)
            bearing = math.pi + rng.uniform(-self.start_bearing, self.start_bearing)
            pos = c + d * np.array([math.cos(bearing), math.sin(bearing)])
            heading = bearing - math.pi + rng.uniform(-self.start_heading, self.start_heading)
            x = np.array([pos[0], pos[1], heading])
            if bool(self.in_barrier_safe_set(torch.as_tensor(x), self._barriers(START_ALPHA))) and self._recoverable(x):
                return x
