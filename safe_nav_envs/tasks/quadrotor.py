"""The planar quadrotor in a closed room task model."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import ClassVar, Literal

import numpy as np
import scipy.linalg
import scipy.optimize
import torch
from torch import Tensor

from safe_nav_envs.tasks.base import TaskModel, _positive, check_finite_vector
from safe_nav_envs.tasks.brake_backups import BrakeBackup, BrakeSelection, select_brakes
from safe_nav_envs.tasks.certification import NamedBackup
from wrappers.cbf.barrier import Barrier

__all__ = ["START_ALPHA", "BarrierForm", "BrakeBackup", "BrakeSelection", "QuadrotorRoomTask"]

#: Default class-K gain of the wall barriers; the start distribution is cut to their safe set.
START_ALPHA: float = 3.0

BarrierForm = Literal["backup", "exact", "paper", "torque_aware"]


class QuadrotorRoomTask(TaskModel):
    """Planar quadrotor inside a box-shaped room (paper section IV-B).

    State ``x = (px, pz, theta, vx, vz, omega)``, inputs ``u = (F, M)``, with the
    paper's equations exactly::

        m vx_dot = F cos(theta),   m vz_dot = F sin(theta) - m g,   J omega_dot = -M

    In this convention the thrust points along ``theta``, so **hover is at
    theta = pi/2** (with ``F = m g``), and a positive torque turns the body
    clockwise.

    Costs: ``r(x, u) = ||(px, pz) - goal||``, ``phi = 0``. Safety:
    ``l(x) = min(z_max - pz, pz - z_min, x_max - px, px - x_min)`` with the
    paper's room ``z in [0.1, 1.9]``, ``x in [-0.9, 0.9]``.

    Filters, selected by ``barrier_form``:

    - ``"backup"`` (default): the backup-set CBF (:mod:`wrappers.cbf.backup`) of
      the brake-and-hover controller :meth:`backup_input` over
      :attr:`BACKUP_STEPS` steps (2 s), the walls sampled every
      :attr:`BACKUP_SAMPLE_EVERY` steps, and the backup set "nearly at rest at
      the hover attitude, clear of the walls" of :meth:`backup_terminal`: a
      sublevel set ``V(z) <= eps`` of a quadratic Lyapunov function of the
      closed loop's Euler linearisation at hover (``z = (vx, vz, theta - pi/2,
      omega)``), inside which the vehicle drifts less than
      :attr:`BACKUP_DRIFT` m, plus every wall distance ``>= BACKUP_DRIFT``
      (DECISIONS.md#backup-cbf-defaults). Unlike the barriers below it acts on
      both inputs, holds for every nominal input from a certified state, and
      :meth:`barriers` returns the ``"exact"`` walls for it. With ``brake_backups="all"``
      (an opt-in) the filter certifies by any of several brake-and-hover profiles
      (:attr:`BRAKE_BACKUPS`: other velocity gains, each with its own backup set; :meth:`backups`),
      the primary first (DECISIONS.md#quadrotor-backups).

    The explicit barriers, on each wall distance ``b_w``:

    - ``"paper"``: eq. 10, relative degree 3 with the thrust held constant over
      the derivatives (``F_dot = 0``), all gains ``alpha``; the condition is
      affine in ``F`` and free of ``M``. The printed eq. 10 has two sign slips
      (the ceiling row's ``3 alpha (g - F sin(theta))`` term is printed with a
      minus, and the left-wall row has a sign slip too); the autograd
      construction has neither, and the tests check it against the corrected
      closed form.
    - ``"exact"``: the exact HOCBF of relative degree 2 in ``F`` (the task profile's
      ``hocbf_form``, the comparison's ``-HOCBF`` rows); it
      loses authority when ``cos`` (side walls) or ``sin`` (floor, ceiling) of
      ``theta`` vanishes.
    - ``"torque_aware"``: eight barriers, the four of ``"exact"`` (named after
      the walls) and, per wall, one of relative degree 4 in ``M``
      (``"<wall>_torque"``) with the input held constant over the derivatives
      (``F_dot = M_dot = 0``); its condition is bilinear in ``F M`` and is
      linearised at the nominal input (``frozen_input``). Gains: one
      ``barrier_alpha`` serves every order of every barrier (the default 3.0
      gives the set the filter benchmark built by hand before this form
      shipped, so its numbers reproduce); a 4-tuple ``(a1, a2, a3, a4)``
      gives the torque rows' four orders and the walls the first two, so a
      torque row's ``psi_2`` is its wall's ``"exact"`` condition at the held
      input; other lengths are refused.

    Of the explicit forms, ``"exact"`` is the paper-barrier choice because, under
    the filter, it is much safer than ``"paper"`` when the nominal input pushes at a wall, about as safe (within a
    few episodes in 200) otherwise, infeasible on fewer steps and cheaper per
    call (DECISIONS.md#quadrotor-barrier-form). Neither ``"paper"`` nor
    ``"exact"`` is safe on its own: both conditions act on ``F`` only, so they
    cannot undo a torque that tips the vehicle, nor stop a horizontal drift at
    the hover attitude, where ``cos(theta) = 0``. ``"torque_aware"`` fixes
    most of that, with eight conditions per QP instead of four and still without
    a guarantee (the safety rates: DECISIONS.md#quadrotor-torque-aware-walls). The paper's MPC nominal,
    which plans the attitude, is what its 100 % relies on; the default
    ``"backup"`` holds for every nominal input (DECISIONS.md#backup-cbf-defaults).

    Initial states (``sample_initial_state``): position uniform in the room
    shrunk by ``start_margin``, ``theta = pi/2 + U(-0.3, 0.3)``, a velocity of
    speed ``U(0.5, max_start_speed)`` in a uniformly random direction, and
    ``omega ~ U(-1, 1)``; draws outside the barrier safe set (``b_w > 0`` and
    ``psi_1 = b_w_dot + alpha_1 b_w >= 0`` for every wall) of the default gain
    ``START_ALPHA`` are redrawn (independent of ``barrier_alpha``, so that a
    sweep over the gains keeps the starts), and so are draws that are not
    :meth:`~safe_nav_envs.tasks.base.TaskModel.certified` (the brake-and-hover
    backup hits a wall within ``BACKUP_STEPS`` or does not end in its backup
    set): the HOCBF safe set alone admits starts that no controller can save
    under the input bounds, and every certified start is saved by the default
    filter, so a failure is the controller's, not the start's
    (DECISIONS.md#quadrotor-start-distribution).

    Start sets of the stress suite (:attr:`START_SETS`, ``agents.harness.stress``), each
    cut to the set the filter of ``barrier_form`` certifies (:meth:`filter_certifies`):
    ``"env"`` (the distribution above) and ``"certified"``
    (:meth:`sample_certified_state`: uniform in :meth:`certified_box`, position anywhere
    in the room, any attitude ``theta in [-pi, pi)``, ``vx, vz`` in
    ``[-CERTIFIED_SPEED, CERTIFIED_SPEED]`` m/s and ``omega`` in
    ``[-CERTIFIED_OMEGA, CERTIFIED_OMEGA]`` rad/s, both 2; how much of that box the backup
    form certifies: DECISIONS.md#stress-suite). It reaches what
    the env's starts do not: tilted and inverted attitudes, spin, and every state near a
    wall from which the brake-and-hover backup still recovers.

    Args:
        goal: Goal position ``(2,)``; must lie strictly inside the room. The
            paper's ``(0, 0)`` lies in its own floor, so the default is the
            room centre ``(0, 1)``.
        mass: ``m`` in kg.
        inertia: ``J`` in kg m^2.
        gravity: ``g`` in m/s^2.
        thrust_max: Thrust bound, ``0 <= F <= thrust_max`` (default ``2 m g``).
        torque_max: Torque bound, ``|M| <= torque_max`` in N m.
        room: ``(x_min, x_max, z_min, z_max)``.
        dt: Euler step in s.
        barrier_form: One of :attr:`barrier_forms`: ``"backup"`` (default),
            ``"exact"``, ``"paper"`` or ``"torque_aware"``, see above.
        barrier_alpha: Class-K gain(s): one gain for every order, or one per
            order (``"torque_aware"``: four, see above).
        start_margin: Distance from the walls within which no start is drawn.
        max_start_speed: Largest initial speed in m/s.
        brake_backups: The brake-and-hover backups of :meth:`backups`: ``"primary"`` (default:
            :meth:`backup_input` alone, the filter of DECISIONS.md#backup-cbf-defaults), ``"all"``
            (every one of :attr:`BRAKE_BACKUPS`: an opt-in, DECISIONS.md#quadrotor-backups), or a
            sequence of profiles or names of :attr:`BRAKE_BACKUPS` whose first is the primary
            (the env's start cut and the robust backup use the primary alone).

    Raises:
        ValueError: a bad argument, naming it; for ``brake_backups``: an unknown name, a first
            profile other than the primary, repeated names, a gain, level or drift that is not finite
            and ``> 0`` (drift ``>= 0``), a drift that leaves no room, or gains whose closed loop
            does not stabilise hover.
    """

    nx = 6
    nu = 2
    angle_indices = (2,)
    #: A disturbance force (wind) acts on the translational accelerations ``(vx_dot, vz_dot)``, in m/s^2.
    disturbance_dims = (3, 4)
    #: The env's ``model_mismatch`` may scale ``m`` and ``J`` (``g`` reads them; the input box stays nominal).
    MISMATCH_PARAMETERS: ClassVar[tuple[str, ...]] = ("mass", "inertia")
    barrier_forms = ("backup", "exact", "paper", "torque_aware")
    #: The base controllers plus two that hold the attitude (the walls' conditions act on the thrust only).
    STRESS_CONTROLLERS: ClassVar[Mapping[str, str]] = MappingProxyType(
        {
            **TaskModel.STRESS_CONTROLLERS,
            "hold_random": "hold_random_input",
            "hold_adversarial": "hold_adversarial_input",
        }
    )
    state_names = ("x", "z", "theta", "x_dot", "z_dot", "theta_dot")
    constraint_names = ("ceiling", "floor", "right", "left")

    def __init__(
        self,
        goal: Sequence[float] = (0.0, 1.0),
        mass: float = 1.0,
        inertia: float = 0.1,
        gravity: float = 9.81,
        thrust_max: float | None = None,
        torque_max: float = 1.0,
        room: tuple[float, float, float, float] = (-0.9, 0.9, 0.1, 1.9),
        dt: float = 0.05,
        barrier_form: BarrierForm = "backup",
        barrier_alpha: float | tuple[float, ...] = START_ALPHA,
        start_margin: float = 0.25,
        max_start_speed: float = 2.0,
        brake_backups: BrakeSelection = "primary",
    ) -> None:
        self.mass = _positive("mass", mass)
        self.inertia = _positive("inertia", inertia)
        self.gravity = _positive("gravity", gravity)
        thrust_max = 2.0 * self.mass * self.gravity if thrust_max is None else _positive("thrust_max", thrust_max)
        torque_max = _positive("torque_max", torque_max)
        room_arr = check_finite_vector("room", room, 4)
        if not (room_arr[0] < room_arr[1] and room_arr[2] < room_arr[3]):
            raise ValueError(
                f"room must be (x_min, x_max, z_min, z_max) with x_min < x_max and z_min < z_max, got {room}"
            )
        self.room = tuple(float(v) for v in room_arr)
        super().__init__(dt, (0.0, -torque_max), (thrust_max, torque_max), goal)
        self._check_barrier_form(barrier_form)
        self.barrier_form: BarrierForm = barrier_form
        self.barrier_alpha = barrier_alpha
        self.barriers()  # validates the gains
        x_min, x_max, z_min, z_max = self.room
        self.start_margin = float(start_margin)
        if not (0 <= self.start_margin < min(x_max - x_min, z_max - z_min) / 2):
            raise ValueError(f"start_margin must be >= 0 and leave room to start in, got {start_margin}")
        self.max_start_speed = float(max_start_speed)
        if not (self.max_start_speed >= 0.5 and math.isfinite(self.max_start_speed)):
            raise ValueError(f"max_start_speed must be finite and >= 0.5, got {max_start_speed}")
        self.check_goal(self.goal)
        self.brake_backups: tuple[BrakeBackup, ...] = select_brakes(brake_backups, self.BRAKE_BACKUPS, self.room)
        self._lyapunov = self._hover_lyapunov()
        self._lyapunovs = {self.brake_backups[0].name: self._lyapunov}
        for profile in self.brake_backups[1:]:
            try:
                self._lyapunovs[profile.name] = self._hover_lyapunov(self._brake_backup_input(profile))
            except ValueError as err:
                raise ValueError(f"brake_backups: profile {profile.name!r}: {err}") from None

    def check_goal(self, goal: Tensor) -> None:
        x_min, x_max, z_min, z_max = self.room
        if not (x_min < float(goal[0]) < x_max and z_min < float(goal[1]) < z_max):
            raise ValueError(f"goal {goal.tolist()} lies outside the room {self.room}")

    def f(self, x: Tensor) -> Tensor:
        zero = torch.zeros_like(x[..., 0])
        return torch.stack((x[..., 3], x[..., 4], x[..., 5], zero, zero - self.gravity, zero), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        # Built out of place so that torch.func transforms (vmap, jacrev) work.
        theta = x[..., 2]
        zero = torch.zeros_like(theta)
        thrust = torch.stack((zero, zero, zero, torch.cos(theta) / self.mass, torch.sin(theta) / self.mass, zero), -1)
        torque = torch.stack((zero, zero, zero, zero, zero, zero - 1.0 / self.inertia), -1)
        return torch.stack((thrust, torque), dim=-1)

    def constraints(self, x: Tensor) -> Tensor:
        x_min, x_max, z_min, z_max = self.room
        px, pz = x[..., 0], x[..., 1]
        return torch.stack((z_max - pz, pz - z_min, x_max - px, px - x_min), dim=-1)

    def _wall(self, index: int):
        def h(x: Tensor) -> Tensor:
            return self.constraints(x)[..., index]

        return h

    def barriers(self) -> list[Barrier]:
        return self._barriers(self.barrier_alpha)

    def _barriers(self, alphas: float | tuple[float, ...]) -> list[Barrier]:
        if self.barrier_form == "torque_aware":
            # The exact walls, then one row of relative degree 4 in M per wall; a 4-tuple of gains serves the
            # torque rows and its first two the walls, so that a torque row's psi_2 is its wall's condition.
            if isinstance(alphas, tuple) and len(alphas) != 4:
                raise ValueError(
                    "barrier_form='torque_aware' takes one class-K gain or four (one per order of the torque rows, "
                    f"the walls use the first two), got {len(alphas)}"
                )
            wall_alphas = alphas[:2] if isinstance(alphas, tuple) else alphas
            walls = [Barrier(self._wall(i), 2, wall_alphas, name=name) for i, name in enumerate(self.constraint_names)]
            return walls + [
                Barrier(self._wall(i), 4, alphas, name=f"{name}_torque", frozen_input=True)
                for i, name in enumerate(self.constraint_names)
            ]
        rho = 3 if self.barrier_form == "paper" else 2
        frozen = self.barrier_form == "paper"
        return [
            Barrier(self._wall(i), rho, alphas, name=name, frozen_input=frozen)
            for i, name in enumerate(self.constraint_names)
        ]

    # --- the backup-set CBF: brake and hover -------------------------------------------------------------------------
    #: Backup rollout length (2 s), sampling of the walls, the conditions' gain in 1/s, the
    #: tightening in m, the backup set's level ``eps`` and drift bound in m (DECISIONS.md#backup-cbf-defaults).
    BACKUP_STEPS = 40
    BACKUP_SAMPLE_EVERY = 5
    BACKUP_ALPHA = 10.0
    BACKUP_TIGHTENING = 0.01
    BACKUP_LEVEL = 0.2
    BACKUP_DRIFT = 0.08
    #: Gains of the backup: velocity (1/s), attitude (rad/s^2 per rad, per rad/s); smoothing of the thrust clip (N).
    _BACKUP_GAINS = (4.0, 150.0, 30.0)
    _THRUST_SMOOTHING = 0.5
    #: The brake-and-hover backups that ``brake_backups="all"`` selects, the primary first (:meth:`backup_input`,
    #: :attr:`BACKUP_LEVEL`, :attr:`BACKUP_DRIFT`), then a brake firmer vertically (and gentler horizontally)
    #: and a gentler one, each with the level and drift bound measured for its own closed loop
    #: (DECISIONS.md#quadrotor-backups).
    BRAKE_BACKUPS: ClassVar[tuple[BrakeBackup, ...]] = (
        BrakeBackup("brake", _BACKUP_GAINS[0], _BACKUP_GAINS[0], BACKUP_LEVEL, BACKUP_DRIFT),
        BrakeBackup("firm_vertical", 3.0, 8.0, 0.4, BACKUP_DRIFT),
        BrakeBackup("gentle", 2.5, 2.5, 0.1, BACKUP_DRIFT),
    )

    def backup_input(self, x: Tensor) -> Tensor:
        """Brake to rest and hover: a smooth controller inside the input box, ``(..., nx) -> (..., nu)``.

        It wants the acceleration ``a = -k_v v + (0, g)``; the thrust is the wanted force's
        component along the body axis, ``m a . (cos theta, sin theta)``, through a smooth clip
        into ``[0, F_max]`` (no thrust while the body points away from ``a``), and the torque
        turns the body axis to ``a`` by a PD law on the angle between them, through
        ``M_max tanh(. / M_max)``. Smooth everywhere except where ``a`` points exactly opposite
        the body axis (the angle's branch cut), so the rollout's sensitivity exists. The primary
        of :meth:`backups` (``k_v`` the first of :attr:`_BACKUP_GAINS`).
        """
        kv = self._BACKUP_GAINS[0]
        return self._brake_input(x, kv, kv)

    def _brake_input(self, x: Tensor, kx: float, kz: float) -> Tensor:
        """:meth:`backup_input` with the velocity gains ``kx`` (horizontal), ``kz`` (vertical) in 1/s: ``(..., nu)``."""
        _, kp, kd = self._BACKUP_GAINS
        vx, vz = x[..., 3], x[..., 4]
        return self._steer(x, -kx * vx, self.gravity - kz * vz, kp, kd)

    def backups(self) -> tuple[NamedBackup, ...]:
        """Brake and hover under each of :attr:`brake_backups`, the primary (:meth:`backup_input`) first.

        The primary's controller and set are :meth:`backup_input` and :meth:`backup_terminal`
        themselves. Each other profile's backup set is the sublevel set ``V_p <= level`` of its own
        closed loop's hover Lyapunov function (:meth:`brake_lyapunov`), its row scaled by
        ``BACKUP_LEVEL / level`` (so every profile's row is ``BACKUP_LEVEL`` at hover and the filter's
        choice compares like with like), with every wall distance ``>= drift``: invariant under its
        own controller (DECISIONS.md#quadrotor-backups).
        """
        return tuple(NamedBackup(p.name, *self._brake_backup(p)) for p in self.brake_backups)

    def brake_lyapunov(self, name: str) -> Tensor:
        """``P (4, 4)`` of the hover Lyapunov function ``V_p(z) = z^T P z`` of the selected profile ``name``.

        Raises:
            ValueError: ``name`` is not one of :attr:`brake_backups`.
        """
        if name not in self._lyapunovs:
            raise ValueError(f"unknown backup profile {name!r}; this task has {list(self._lyapunovs)}")
        return self._lyapunovs[name]

    def _brake_backup_input(self, profile: BrakeBackup) -> Callable[[Tensor], Tensor]:
        """The controller ``(..., nx) -> (..., nu)`` of one profile (the primary's: :meth:`backup_input`)."""
        if profile == self.BRAKE_BACKUPS[0]:
            return self.backup_input
        kx, kz = profile.horizontal_gain, profile.vertical_gain

        def controller(x: Tensor) -> Tensor:
            return self._brake_input(x, kx, kz)

        return controller

    def _brake_backup(self, profile: BrakeBackup) -> tuple[Callable[[Tensor], Tensor], Callable[[Tensor], Tensor]]:
        """The controller and backup set ``(..., nx) -> (..., nu)``, ``(..., 5)`` of one profile."""
        if profile == self.BRAKE_BACKUPS[0]:
            return self.backup_input, self.backup_terminal
        lyapunov, level, drift = self._lyapunovs[profile.name], profile.level, profile.drift
        scale = self.BACKUP_LEVEL / level

        def terminal(x: Tensor) -> Tensor:
            return self._hover_terminal(x, lyapunov, level, drift, scale)

        return self._brake_backup_input(profile), terminal

    def _steer(self, x: Tensor, ax: Tensor, az: Tensor, kp: float, kd: float) -> Tensor:
        """The thrust and torque realising the wanted acceleration ``(ax, az)``, ``(..., nu)``: :meth:`backup_input`."""
        theta, omega = x[..., 2], x[..., 5]
        c, s = torch.cos(theta), torch.sin(theta)
        w = self._THRUST_SMOOTHING
        # Smooth max / min, (a + b +- sqrt((a - b)^2 + w^2)) / 2, kept w / 2 inside the box so they stay in it.
        wanted = self.mass * (ax * c + az * s)
        low = (wanted + w / 2 + torch.sqrt((wanted - w / 2) ** 2 + w * w)) / 2
        top = float(self.u_high[0]) - w / 2
        thrust = (low + top - torch.sqrt((low - top) ** 2 + w * w)) / 2
        error = torch.atan2(c * az - s * ax, c * ax + s * az)
        m_max = float(self.u_high[1])
        # J theta_ddot = -M: a positive angular acceleration needs a negative torque.
        torque = m_max * torch.tanh(-self.inertia * (kp * error - kd * omega) / m_max)
        return torch.stack((thrust, torque), -1)

    # --- the robust backup: brake, hover and return to the room's mid-height (a parameter box) -----------------------
    #: Gains of :meth:`robust_backup_input`: velocity (1/s), altitude (1/s^2), attitude (as the backup's); the
    #: backup set's level; the rollout length (4 s): DECISIONS.md#parameter-box.
    _ROBUST_BACKUP_GAINS = (3.5, 4.0, 150.0, 30.0)
    ROBUST_BACKUP_LEVEL = 0.2
    ROBUST_BACKUP_STEPS = 80

    def robust_backup_input(self, x: Tensor) -> Tensor:
        """Brake, hover and return to the room's mid-height ``z_c``: ``(..., nx) -> (..., nu)``, smooth, in the box.

        :meth:`backup_input` with an altitude term, ``a = -k_v v + (0, g - k_z (z - z_c))``. The hover
        thrust of :meth:`backup_input` is the model's ``m g``: a vehicle of another mass, under it,
        sinks or climbs for ever. With the altitude term a vehicle of mass ``m'`` settles at rest at
        ``z* = z_c + g (1 - m' / m) / k_z`` (:meth:`robust_backup_terminal`), inside the room for every
        mass of the parameter box: the static form of integral action, as the backup is a function
        of the state only.
        """
        kv, kz, kp, kd = self._ROBUST_BACKUP_GAINS
        mid = (self.room[2] + self.room[3]) / 2
        vx, vz = x[..., 3], x[..., 4]
        return self._steer(x, -kv * vx, self.gravity - kv * vz - kz * (x[..., 1] - mid), kp, kd)

    def robust_rest(self, plant: TaskModel) -> tuple[float, Tensor]:
        """``(z*, P)``: ``plant``'s rest altitude under :meth:`robust_backup_input`, ``P (5, 5)`` of ``V(e) = e^T P e``.

        ``e = (vx, vz, tilt, omega, z - z*)``; ``A^T P A - P = -I`` for the Euler closed loop's Jacobian ``A``
        at the rest point (:meth:`robust_backup_terminal`).

        Raises:
            ValueError: no rest point in the room, or the controller does not stabilise it.
        """
        assert isinstance(plant, QuadrotorRoomTask)
        controller = self.robust_backup_input

        def climb(z: float) -> float:
            x = torch.tensor([0.0, z, math.pi / 2, 0.0, 0.0, 0.0], dtype=torch.float64)
            with torch.no_grad():
                return float(plant.step(x, controller(x))[4])

        low, high = plant.room[2], plant.room[3]
        if climb(low) * climb(high) > 0:
            raise ValueError(f"the robust backup has no rest point in the room for mass {plant.mass}")
        rest = float(scipy.optimize.brentq(climb, low, high, xtol=1e-13))
        hover = torch.tensor([0.0, rest, math.pi / 2, 0.0, 0.0, 0.0], dtype=torch.float64)

        def e_map(e: Tensor) -> Tensor:
            x = hover + torch.stack((e[0] * 0, e[4], e[2], e[0], e[1], e[3]))
            y = plant.step(x, controller(x))
            return torch.cat((self._hover_error(y), (y[..., 1] - rest).unsqueeze(-1)), -1)

        a = torch.autograd.functional.jacobian(e_map, torch.zeros(5, dtype=torch.float64)).numpy()
        if np.max(np.abs(np.linalg.eigvals(a))) >= 1.0:
            raise ValueError(f"the robust backup does not stabilise mass {plant.mass}, inertia {plant.inertia}")
        return rest, torch.as_tensor(scipy.linalg.solve_discrete_lyapunov(a.T, np.eye(5)))

    def robust_backup_terminal(self, plant: TaskModel) -> Callable[[Tensor], Tensor]:
        """The backup set of :meth:`robust_backup_input` on ``plant`` (this task at other mass and inertia).

        Rows ``(..., 5)``: ``level - V(e)`` and every wall distance minus :attr:`BACKUP_DRIFT`, where
        ``e = (vx, vz, tilt, omega, z - z*)`` is the deviation from the plant's own rest point ``z*``
        under this (the model's) controller, and ``V(e) = e^T P e`` the Lyapunov function of its
        Euler linearisation there (``A^T P A - P = -I``).

        Raises:
            ValueError: as :meth:`robust_rest`.
        """
        rest, lyapunov = self.robust_rest(plant)

        def error(x: Tensor) -> Tensor:
            return torch.cat((self._hover_error(x), (x[..., 1] - rest).unsqueeze(-1)), -1)

        level, drift = self.ROBUST_BACKUP_LEVEL, self.BACKUP_DRIFT

        def terminal(x: Tensor) -> Tensor:
            e = error(x)
            v = (e.unsqueeze(-1) * e.unsqueeze(-2) * lyapunov.to(e)).sum((-2, -1))  # no matmul: SymPy traces it
            return torch.cat(((level - v).unsqueeze(-1), self.constraints(x) - drift), dim=-1)

        return terminal

    def _hover_error(self, x: Tensor) -> Tensor:
        """``z = (vx, vz, theta - pi/2 wrapped, omega) -> (..., 4)``: the deviation from hover at rest."""
        tilt = torch.atan2(-torch.cos(x[..., 2]), torch.sin(x[..., 2]))
        return torch.stack((x[..., 3], x[..., 4], tilt, x[..., 5]), -1)

    def _hover_lyapunov(self, controller: Callable[[Tensor], Tensor] | None = None) -> Tensor:
        """``P (4, 4)``, ``A^T P A - P = -I`` for ``A = dz_{k+1} / dz_k`` of ``controller``'s Euler loop at hover.

        Args:
            controller: A backup ``(..., nx) -> (..., nu)``; default :meth:`backup_input`.

        Raises:
            ValueError: ``controller`` does not stabilise hover (``A`` has an eigenvalue of modulus ``>= 1``).
        """
        controller = self.backup_input if controller is None else controller
        hover = torch.tensor([0.0, 1.0, math.pi / 2, 0.0, 0.0, 0.0], dtype=torch.float64)

        def z_map(z: Tensor) -> Tensor:
            x = hover + torch.stack((z[0] * 0, z[0] * 0, z[2], z[0], z[1], z[3]))
            return self._hover_error(self.step(x, controller(x)))

        a = torch.autograd.functional.jacobian(z_map, torch.zeros(4, dtype=torch.float64)).numpy()
        if np.max(np.abs(np.linalg.eigvals(a))) >= 1.0:
            raise ValueError("the backup controller does not stabilise hover for these parameters (mass, dt, ...)")
        return torch.as_tensor(scipy.linalg.solve_discrete_lyapunov(a.T, np.eye(4)))

    def backup_terminal(self, x: Tensor) -> Tensor:
        """The backup set's conditions ``(..., 5)``: ``eps - V(z)`` and every wall distance minus the drift bound.

        ``V(z) = z^T P z`` (:meth:`_hover_lyapunov`) decreases along the linearised Euler closed
        loop; inside ``V <= eps`` the measured drift to rest stays below :attr:`BACKUP_DRIFT`.
        """
        return self._hover_terminal(x, self._lyapunov, self.BACKUP_LEVEL, self.BACKUP_DRIFT)

    def _hover_terminal(self, x: Tensor, lyapunov: Tensor, level: float, drift: float, scale: float = 1.0) -> Tensor:
        """``(..., 5)``: ``scale (level - z^T P z)`` (``P = lyapunov``) and every wall distance minus ``drift`` (m)."""
        z = self._hover_error(x)
        v = (z.unsqueeze(-1) * z.unsqueeze(-2) * lyapunov.to(z)).sum((-2, -1))  # no matmul: SymPy traces it
        row = level - v if scale == 1.0 else scale * (level - v)  # the primary's as it was (its kernel's source too)
        return torch.cat((row.unsqueeze(-1), self.constraints(x) - drift), dim=-1)

    #: Velocity and angular-rate bounds of :meth:`certified_box`, in m/s and rad/s.
    CERTIFIED_SPEED: ClassVar[float] = 2.0
    CERTIFIED_OMEGA: ClassVar[float] = 2.0

    def certified_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The room, every attitude, ``|vx|, |vz| <= CERTIFIED_SPEED``, ``|omega| <= CERTIFIED_OMEGA``: ``(low, high)``.

        The attitude spans the whole circle, so the draws are uniform in the certified set itself within
        those rate bounds (how far the certified tilts reach: DECISIONS.md#stress-suite).
        """
        x_min, x_max, z_min, z_max = self.room
        v, w = self.CERTIFIED_SPEED, self.CERTIFIED_OMEGA
        return np.array([x_min, z_min, -math.pi, -v, -v, -w]), np.array([x_max, z_max, math.pi, v, v, w])

    # Gains of the attitude PD law of the stress-test controllers (rad/s^2 per rad, per rad/s).
    _HOLD_GAINS = (40.0, 10.0)

    def attitude_torque(self, x: Tensor, target: Tensor | float) -> Tensor:
        """A saturated PD torque that turns the thrust direction ``theta`` to ``target``: ``(..., nx) -> (...)``."""
        error = torch.remainder(target - x[..., 2] + math.pi, 2 * math.pi) - math.pi
        kp, kd = self._HOLD_GAINS
        # J theta_ddot = -M: a positive angular acceleration needs a negative torque.
        torque = -self.inertia * (kp * error - kd * x[..., 5])
        return torque.clamp(float(self.u_low[1]), float(self.u_high[1]))

    def adversarial_input(self, x: Tensor, w: Tensor | None = None) -> Tensor:
        """Full thrust with the thrust turned at the nearest wall: ``(..., nx) -> (..., nu)`` (``w`` unused)."""
        del w
        targets = torch.tensor([math.pi / 2, -math.pi / 2, 0.0, math.pi], dtype=x.dtype)  # ceiling, floor, right, left
        target = targets[self.constraints(x).argmin(-1)]
        thrust = torch.full_like(x[..., 0], float(self.u_high[0]))
        return torch.stack((thrust, self.attitude_torque(x, target)), -1)

    def hold_random_input(self, x: Tensor, w: Tensor) -> Tensor:
        """Torque holding the hover attitude, uniformly random thrust ``w[..., 0] F_max``: ``(..., nu)``."""
        thrust = w[..., 0] * float(self.u_high[0])
        return torch.stack((thrust, self.attitude_torque(x, math.pi / 2)), -1)

    def hold_adversarial_input(self, x: Tensor, w: Tensor | None = None) -> Tensor:
        """Torque holding the hover attitude, thrust pushing at the nearest wall: ``(..., nu)`` (``w`` unused).

        The attitude is tilted 0.3 rad towards a side wall when that is the nearest; the
        thrust is zero when the floor is the nearest wall, full otherwise.
        """
        del w
        nearest = self.constraints(x).argmin(-1)
        tilt = torch.tensor([0.0, 0.0, -0.3, 0.3], dtype=x.dtype)[nearest]
        thrust = torch.where(nearest == 1, 0.0, float(self.u_high[0])).to(x.dtype)
        return torch.stack((thrust, self.attitude_torque(x, math.pi / 2 + tilt)), -1)

    def initial_candidate(self, rng: np.random.Generator) -> np.ndarray:
        """One draw of the start distribution before its cut (class docstring): ``(6,)``."""
        x_min, x_max, z_min, z_max = self.room
        m = self.start_margin
        px = rng.uniform(x_min + m, x_max - m)
        pz = rng.uniform(z_min + m, z_max - m)
        theta = math.pi / 2 + rng.uniform(-0.3, 0.3)
        speed = rng.uniform(0.5, self.max_start_speed)
        direction = rng.uniform(-math.pi, math.pi)
        omega = rng.uniform(-1.0, 1.0)
        return np.array([px, pz, theta, speed * math.cos(direction), speed * math.sin(direction), omega])

    def initial_accepted(self, x: Tensor) -> Tensor:
        """The cut of the start distribution: the barrier safe set of ``START_ALPHA``, and :meth:`start_certified`."""
        barriers = self._barriers(START_ALPHA)
        return self.accepted_by_all(x, (lambda s: self.in_barrier_safe_set(s, barriers), self.start_certified))
