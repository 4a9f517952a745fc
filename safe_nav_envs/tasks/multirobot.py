"""N planar double-integrator robots swapping places in a walled arena: the task whose dimension is a parameter."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from safe_nav_envs.tasks.base import TaskModel, _positive, _two_gains
from wrappers.cbf.barrier import Barrier

__all__ = ["MultiRobotBarrierForm", "MultiRobotTask"]

MultiRobotBarrierForm = Literal["backup", "pairwise"]


class MultiRobotTask(TaskModel):
    """``N`` disc robots, ``p_i_ddot = u_i``, each driving to the antipodal point of its start circle.

    State ``x = (p_1, v_1, ..., p_N, v_N)`` with ``p_i = (px_i, py_i)`` in m and
    ``v_i = (vx_i, vy_i)`` in m/s (``nx = 4 N``), inputs ``u = (u_1, ..., u_N)``,
    ``u_i = (ax_i, ay_i)`` in m/s^2 with ``|ax_i|, |ay_i| <= a_max`` (``nu = 2 N``)::

        p_i_dot = v_i,   v_i_dot = u_i

    Robot ``i`` starts at rest near ``start_radius (cos t_i, sin t_i)``, ``t_i = 2 pi i / N``,
    and its goal is the antipodal point ``-start_radius (cos t_i, sin t_i)``: the classic
    position swap, all robots meet at the centre. The goal is the ``(2 N,)`` vector of
    every robot's goal (:attr:`position_indices` are every robot's ``(px, py)``).

    Costs: ``r(x, u) = (1/N) sum_i ||p_i - goal_i||`` (the mean distance of the robots to
    their goals), ``phi = 0``; :meth:`distance_to_goal` is the *largest* distance, so
    "reached the goal" means every robot did. Safety: the constraints are every pairwise
    separation ``||p_i - p_j|| - 2 r`` (``i < j``, ``N (N - 1) / 2`` of them) and every
    robot's four wall distances ``L - r -+ px_i``, ``L - r -+ py_i`` (the arena is the square
    ``[-L, L]^2``); ``l(x)`` is their minimum.

    Filters, selected by ``barrier_form``:

    - ``"backup"`` (default): the backup-set CBF (:mod:`wrappers.cbf.backup`) of "every robot
      brakes": :meth:`backup_input`, ``u_i = -a_max tanh(v_i / BRAKE_SPEED)`` per axis, rolled
      out :attr:`BACKUP_STEPS` steps. The Euler brake is monotone: each velocity component
      keeps its sign and shrinks by at least the factor ``1 - c`` per step once
      ``|v| <= TERMINAL_SPEED`` (``c = dt a_max tanh(v_T / v_b) / v_T``), so from there a robot
      travels at most ``dt v_T / c`` m per axis before it rests (:meth:`rest_travel`). The
      backup set (:meth:`backup_terminal`) is "every robot slower than ``TERMINAL_SPEED`` and
      every constraint larger than the travel left" (pairs: twice the Euclidean travel;
      walls: the per-axis travel): from it the braking robots never touch each other or a
      wall again. It is not exactly invariant under one more Euler step (the constraint
      margins are constant while the travel left shrinks), but every state of it is safe
      forever under the brake, which is what the filter's induction needs
      (DECISIONS.md#multirobot-backup).
    - ``"pairwise"``: explicit barriers of relative degree 2, one per pair,
      ``b_ij = ||p_i - p_j||^2 - (2 r)^2``, and one per wall and robot, ``b = L - r -+ px_i``
      (and ``py_i``), all gains ``barrier_alpha``; :meth:`barriers` returns them whatever the form.

    Start sets of the stress suite: ``"env"`` (:meth:`initial_candidate`: the circle
    positions, each moved uniformly in a disc of radius ``start_jitter``, at rest) and
    ``"certified"`` (positions uniform in the arena, velocities uniform in
    ``[-CERTIFIED_SPEED, CERTIFIED_SPEED]`` per axis, cut to the certified set). With
    ``start_jitter = 0`` every start is the exact symmetric swap (every robot's straight
    path crosses the centre at the same time).

    Args:
        n_robots: ``N >= 1``.
        robot_radius: ``r > 0`` in m.
        arena_half_width: ``L`` in m; the start circle must fit: ``start_radius + start_jitter + r < L``.
        start_radius: Radius of the start circle in m.
        start_jitter: Radius of the disc each start is drawn in around its circle point, m (``>= 0``).
        a_max: Acceleration bound per axis in m/s^2.
        dt: Euler step in s.
        barrier_form: ``"backup"`` (default) or ``"pairwise"``.
        barrier_alpha: The class-K gains ``(alpha_1, alpha_2)`` of the pairwise and wall barriers.

    Raises:
        ValueError: ``n_robots`` not an int ``>= 1``, a non-positive length, gain or bound, a start
            circle that does not fit the arena, neighbouring starts that could overlap, or an
            unknown ``barrier_form``.
    """

    barrier_forms = ("backup", "pairwise")
    #: The brake's speed scale ``v_b`` (m/s): below it the brake is linear in the velocity.
    BRAKE_SPEED = 0.1
    #: The backup set's speed bound ``v_T`` per robot (m/s), see :meth:`backup_terminal`.
    TERMINAL_SPEED = 0.1
    #: Backup rollout: 1.5 s (brakes from 1.3 m/s per axis), sampled every 5 steps; gain 1/s,
    #: tightening m (DECISIONS.md#multirobot-backup).
    BACKUP_STEPS = 30
    BACKUP_SAMPLE_EVERY = 5
    BACKUP_ALPHA = 10.0
    BACKUP_TIGHTENING = 0.01
    #: Velocity bound per axis of :meth:`certified_box`, m/s.
    CERTIFIED_SPEED = 1.0

    def __init__(
        self,
        n_robots: int = 4,
        robot_radius: float = 0.1,
        arena_half_width: float = 1.5,
        start_radius: float = 1.0,
        start_jitter: float = 0.05,
        a_max: float = 1.0,
        dt: float = 0.05,
        barrier_form: MultiRobotBarrierForm = "backup",
        barrier_alpha: float | tuple[float, float] = (3.0, 3.0),
    ) -> None:
        if isinstance(n_robots, bool) or not isinstance(n_robots, int | np.integer) or n_robots < 1:
            raise ValueError(f"n_robots must be an int >= 1, got {n_robots!r}")
        self.n_robots = int(n_robots)
        self.nx, self.nu = 4 * self.n_robots, 2 * self.n_robots
        self.position_indices = tuple(k for i in range(self.n_robots) for k in (4 * i, 4 * i + 1))
        self.disturbance_dims = tuple(k for i in range(self.n_robots) for k in (4 * i + 2, 4 * i + 3))
        self.state_names = tuple(f"{c}_{i}" for i in range(self.n_robots) for c in ("px", "py", "vx", "vy"))
        self.robot_radius = _positive("robot_radius", robot_radius)
        self.arena_half_width = _positive("arena_half_width", arena_half_width)
        self.start_radius = _positive("start_radius", start_radius)
        self.start_jitter = float(start_jitter)
        if not (math.isfinite(self.start_jitter) and self.start_jitter >= 0):
            raise ValueError(f"start_jitter must be finite and >= 0, got {start_jitter!r}")
        if self.start_radius + self.start_jitter + self.robot_radius >= self.arena_half_width:
            raise ValueError(
                "the start circle does not fit the arena: start_radius + start_jitter + robot_radius = "
                f"{self.start_radius + self.start_jitter + self.robot_radius} >= arena_half_width "
                f"{self.arena_half_width}"
            )
        if self.n_robots > 1:
            gap = 2 * self.start_radius * math.sin(math.pi / self.n_robots)  # neighbours on the circle
            if gap - 2 * self.start_jitter <= 2 * self.robot_radius:
                raise ValueError(
                    f"{self.n_robots} robots of radius {self.robot_radius} m with start_jitter {self.start_jitter} m "
                    f"can overlap on a start circle of radius {self.start_radius} m (neighbour gap {gap:.3f} m)"
                )
        self.a_max = _positive("a_max", a_max)
        angles = 2 * math.pi * np.arange(self.n_robots) / self.n_robots
        self.start_positions = self.start_radius * np.stack((np.cos(angles), np.sin(angles)), -1)  # (N, 2)
        super().__init__(
            dt, (-self.a_max,) * self.nu, (self.a_max,) * self.nu, tuple((-self.start_positions).reshape(-1))
        )
        self._check_barrier_form(barrier_form)
        self.barrier_form: MultiRobotBarrierForm = barrier_form
        self.barrier_alpha = _two_gains(barrier_alpha)
        pairs = [(i, j) for i in range(self.n_robots) for j in range(i + 1, self.n_robots)]
        self._pair_i = torch.tensor([i for i, _ in pairs], dtype=torch.long)
        self._pair_j = torch.tensor([j for _, j in pairs], dtype=torch.long)
        walls = ("right", "left", "top", "bottom")
        self.constraint_names = tuple(f"pair_{i}_{j}" for i, j in pairs) + tuple(
            f"wall_{w}_{i}" for i in range(self.n_robots) for w in walls
        )
        self.check_goal(self.goal)

    @property
    def n_pairs(self) -> int:
        """``N (N - 1) / 2``: the number of pair constraints (the first entries of :meth:`constraints`)."""
        return self.n_robots * (self.n_robots - 1) // 2

    def check_goal(self, goal: Tensor) -> None:
        """Every robot's goal ``(2 N,)`` inside the arena and clear of the walls; goals pairwise ``> 2 r`` apart."""
        g = goal.reshape(self.n_robots, 2)
        reach = self.arena_half_width - self.robot_radius
        if bool((g.abs() >= reach).any()):
            raise ValueError(
                f"goal {goal.tolist()}: every robot's goal must lie within {reach} m of the centre, per axis"
            )
        if self.n_robots > 1:
            gap = torch.linalg.vector_norm(g[self._pair_i] - g[self._pair_j], dim=-1)
            if bool((gap <= 2 * self.robot_radius).any()):
                raise ValueError(f"goal {goal.tolist()}: two robots' goals overlap (closer than 2 r)")

    # --- dynamics -----------------------------------------------------------
    def f(self, x: Tensor) -> Tensor:
        xr = x.reshape(*x.shape[:-1], self.n_robots, 4)
        return torch.cat((xr[..., 2:], torch.zeros_like(xr[..., 2:])), -1).reshape(x.shape)

    def g(self, x: Tensor) -> Tensor:
        # Constant: dv_i / du_i = I_2. Built from x so it carries x's dtype, device and batch shape.
        eye = torch.eye(self.nu, dtype=x.dtype, device=x.device)
        rows = torch.zeros(self.n_robots, 4, self.nu, dtype=x.dtype, device=x.device)
        rows[:, 2:] = eye.reshape(self.n_robots, 2, self.nu)
        return rows.reshape(self.nx, self.nu).expand(*x.shape[:-1], self.nx, self.nu)

    def positions(self, x: Tensor) -> Tensor:
        """Every robot's position: ``(..., nx) -> (..., N, 2)``."""
        return x.reshape(*x.shape[:-1], self.n_robots, 4)[..., :2]

    def velocities(self, x: Tensor) -> Tensor:
        """Every robot's velocity: ``(..., nx) -> (..., N, 2)``."""
        return x.reshape(*x.shape[:-1], self.n_robots, 4)[..., 2:]

    # --- costs --------------------------------------------------------------
    def robot_distances(self, x: Tensor) -> Tensor:
        """Every robot's distance to its goal: ``(..., nx) -> (..., N)`` in m.

        ``goal`` is ``(2 N,)`` or, for per-env goals of a vector env, ``(..., 2 N)`` broadcasting against ``x``.
        """
        goal = self.goal.to(x).reshape(*self.goal.shape[:-1], self.n_robots, 2)
        return torch.linalg.vector_norm(self.positions(x) - goal, dim=-1)

    def running_cost(self, x: Tensor, u: Tensor) -> Tensor:
        """The mean distance of the robots to their goals, ``(...)`` in m."""
        del u
        return self.robot_distances(x).mean(-1)

    def distance_to_goal(self, x: Tensor) -> Tensor:
        """The largest distance of a robot to its goal, ``(...)`` in m: within ``goal_radius``, every robot is there."""
        return self.robot_distances(x).amax(-1)

    # --- safety -------------------------------------------------------------
    def constraints(self, x: Tensor) -> Tensor:
        """``(..., nx) -> (..., N (N - 1) / 2 + 4 N)``: the pair separations, then each robot's four walls, in m."""
        p = self.positions(x)
        reach = self.arena_half_width - self.robot_radius
        walls = torch.stack((reach - p[..., 0], reach + p[..., 0], reach - p[..., 1], reach + p[..., 1]), -1)
        walls = walls.reshape(*x.shape[:-1], 4 * self.n_robots)
        if self.n_robots == 1:
            return walls
        gap = torch.linalg.vector_norm(p[..., self._pair_i, :] - p[..., self._pair_j, :], dim=-1)
        return torch.cat((gap - 2 * self.robot_radius, walls), -1)

    def barriers(self) -> list[Barrier]:
        alpha = self.barrier_alpha
        out = [Barrier(self._pair_barrier(i, j), 2, alpha, name=f"pair_{i}_{j}") for i, j in self._pairs()]
        for i in range(self.n_robots):
            for k, (axis, sign) in enumerate(((0, -1.0), (0, 1.0), (1, -1.0), (1, 1.0))):
                name = f"wall_{('right', 'left', 'top', 'bottom')[k]}_{i}"
                out.append(Barrier(self._wall_barrier(4 * i + axis, sign), 2, alpha, name=name))
        return out

    def _pairs(self) -> list[tuple[int, int]]:
        return list(zip(self._pair_i.tolist(), self._pair_j.tolist(), strict=True))

    def _pair_barrier(self, i: int, j: int) -> Callable[[Tensor], Tensor]:
        threshold = (2 * self.robot_radius) ** 2

        def h(x: Tensor) -> Tensor:
            d = x[..., 4 * i : 4 * i + 2] - x[..., 4 * j : 4 * j + 2]
            return (d * d).sum(-1) - threshold

        return h

    def _wall_barrier(self, k: int, sign: float) -> Callable[[Tensor], Tensor]:
        reach = self.arena_half_width - self.robot_radius
        return lambda x: reach + sign * x[..., k]

    # --- the backup-set CBF ---------------------------------------------------
    def backup_input(self, x: Tensor) -> Tensor:
        """Every robot brakes, ``u_i = -a_max tanh(v_i / BRAKE_SPEED)`` per axis: ``(..., nx) -> (..., nu)``."""
        v = self.velocities(x).reshape(*x.shape[:-1], self.nu)
        return -self.a_max * torch.tanh(v / self.BRAKE_SPEED)

    def rest_travel(self) -> float:
        """The distance (m) a robot braking from ``|v| <= TERMINAL_SPEED`` per axis still moves along that axis.

        Along one axis the Euler brake maps ``v -> v - dt a_max tanh(v / v_b)``: monotone (its slope
        ``1 - dt a_max / v_b sech^2 >= 0`` for ``dt a_max <= v_b``), sign-keeping, and shrinking
        ``|v|`` by at least ``c |v|`` with ``c = dt a_max tanh(v_T / v_b) / v_T`` (``tanh(s) / s``
        decreases), so the travel ``sum_k |v_k| dt`` is at most ``dt v_T / c``.
        """
        v_t, v_b = self.TERMINAL_SPEED, self.BRAKE_SPEED
        c = self.dt * self.a_max * math.tanh(v_t / v_b) / v_t
        return self.dt * v_t / min(c, 1.0)

    def backup_terminal(self, x: Tensor) -> Tensor:
        """The backup set's rows ``(..., N + nc)``: each robot's speed row, then every constraint minus the travel left.

        Speed rows ``(v_T^2 - ||v_i||^2) / (2 v_T)`` (m/s; ``>= 0`` iff ``||v_i|| <= v_T``), then
        :meth:`constraints` minus ``2 sqrt(2) d`` (pairs: both robots' Euclidean travel) or ``d``
        (walls), ``d`` = :meth:`rest_travel`.
        """
        v_t = self.TERMINAL_SPEED
        v = self.velocities(x)
        speed = (v_t * v_t - (v * v).sum(-1)) / (2 * v_t)
        travel = self.rest_travel()
        margin = torch.cat(
            (torch.full((self.n_pairs,), 2 * math.sqrt(2) * travel), torch.full((4 * self.n_robots,), travel))
        )
        return torch.cat((speed, self.constraints(x) - margin.to(x)), -1)

    # --- starts and stress-test inputs --------------------------------------
    def initial_candidate(self, rng: np.random.Generator) -> np.ndarray:
        """The start: each robot at rest, uniform in the disc of radius ``start_jitter`` about its circle point."""
        radius = self.start_jitter * np.sqrt(rng.uniform(size=self.n_robots))
        angle = rng.uniform(-math.pi, math.pi, size=self.n_robots)
        p = self.start_positions + radius[:, None] * np.stack((np.cos(angle), np.sin(angle)), -1)
        return np.concatenate((p, np.zeros_like(p)), -1).reshape(-1)

    def initial_accepted(self, x: Tensor) -> Tensor:
        """Every start the constructor admits is safe and at rest; it is cut to :meth:`start_certified` only."""
        return self.start_certified(x)

    def certified_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions in the arena, velocities ``|v| <= CERTIFIED_SPEED`` per axis: ``(low (nx,), high (nx,))``."""
        reach = self.arena_half_width - self.robot_radius
        one = np.array([reach, reach, self.CERTIFIED_SPEED, self.CERTIFIED_SPEED])
        high = np.tile(one, self.n_robots)
        return -high, high

    def adversarial_input(self, x: Tensor, w: Tensor | None = None) -> Tensor:
        """Every robot at full acceleration towards its nearest hazard (robot or wall): ``(..., nx) -> (..., nu)``.

        Per robot the nearest of its constraints (its pairs and its walls); towards a robot the
        acceleration is ``a_max sign(p_j - p_i)`` per axis, towards a wall ``a_max`` into it.
        """
        del w
        n = self.n_robots
        p = self.positions(x)  # (..., N, 2)
        reach = self.arena_half_width - self.robot_radius
        # Each robot's walls: distance and the push that closes it, (..., N, 4) and (4, 2).
        walls = torch.stack((reach - p[..., 0], reach + p[..., 0], reach - p[..., 1], reach + p[..., 1]), -1)
        pushes = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype=x.dtype)
        best = walls.argmin(-1)  # (..., N)
        push = pushes[best]
        if n > 1:
            diff = p.unsqueeze(-2) - p.unsqueeze(-3)  # (..., N, N, 2): [i, j] = p_i - p_j
            gap = torch.linalg.vector_norm(diff, dim=-1) - 2 * self.robot_radius
            gap = gap + torch.diag(torch.full((n,), math.inf, dtype=x.dtype))
            nearest = gap.argmin(-1)  # (..., N)
            toward = -torch.take_along_dim(diff, nearest[..., None, None].expand(*nearest.shape, 1, 2), -2).squeeze(-2)
            use_robot = (gap.amin(-1) < walls.amin(-1)).unsqueeze(-1)
            push = torch.where(use_robot, torch.sign(toward), push)
        return (self.a_max * push).reshape(*x.shape[:-1], self.nu)
