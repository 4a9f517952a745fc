"""The quadrotor's brake backups: one brake-and-hover backup per deceleration profile, and their selection.

:class:`~safe_nav_envs.tasks.quadrotor.QuadrotorRoomTask` ships them (``BRAKE_BACKUPS``) and builds each
one's controller and backup set; this module holds what a backup is and which ones a task is asked for
(``QuadrotorRoomTask(brake_backups=...)``), checked (DECISIONS.md#quadrotor-backups).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np

from safe_nav_envs.tasks.base import _positive

__all__ = ["BrakeBackup", "BrakeSelection", "select_brakes"]


class BrakeBackup(NamedTuple):
    """One brake-and-hover backup of :class:`QuadrotorRoomTask` (:attr:`QuadrotorRoomTask.BRAKE_BACKUPS`).

    Attributes:
        name: The backup's name (:meth:`QuadrotorRoomTask.backups`, the filter's ``info["cbf_backup"]``).
        horizontal_gain: ``k_x`` in 1/s: the wanted acceleration is ``(-k_x vx, g - k_z vz)``.
        vertical_gain: ``k_z`` in 1/s.
        level: The backup set's level ``eps > 0`` of the profile's own hover Lyapunov function,
            ``V_p(z) <= eps`` (:meth:`QuadrotorRoomTask.brake_lyapunov`).
        drift: The bound in m on the drift to rest from inside ``V_p <= eps``: the set keeps every
            wall distance ``>= drift``.
    """

    name: str
    horizontal_gain: float
    vertical_gain: float
    level: float
    drift: float


#: What ``QuadrotorRoomTask(brake_backups=...)`` takes: ``"primary"``, ``"all"`` (of
#: :attr:`QuadrotorRoomTask.BRAKE_BACKUPS`), or profiles (or their names), the primary first.
BrakeSelection = Literal["primary", "all"] | Sequence[str | BrakeBackup]


def select_brakes(
    selection: BrakeSelection, shipped_brakes: tuple[BrakeBackup, ...], room: Sequence[float]
) -> tuple[BrakeBackup, ...]:
    """The brake backups ``selection`` names, checked, the primary (``shipped_brakes[0]``) first.

    Args:
        selection: ``"primary"``, ``"all"`` (of ``shipped_brakes``), or brake backups or their names.
        shipped_brakes: The task's own (:attr:`QuadrotorRoomTask.BRAKE_BACKUPS`), the primary first.
        room: ``(x_min, x_max, z_min, z_max)`` in m: a drift bound must leave room for a set.

    Raises:
        ValueError: an unknown name, a first backup other than the primary, repeated names, a gain,
            level or drift that is not finite and positive, naming the backup and the field.
    """
    shipped = {p.name: p for p in shipped_brakes}
    if isinstance(selection, str):
        if selection not in ("primary", "all"):
            raise ValueError(
                f"brake_backups must be 'primary', 'all' or a sequence of profiles, got {selection!r}"
            )
        return shipped_brakes[:1] if selection == "primary" else shipped_brakes
    if not isinstance(selection, Sequence):
        raise ValueError(f"brake_backups must be 'primary', 'all' or a sequence of profiles, got {selection!r}")
    profiles: list[BrakeBackup] = []
    for item in selection:
        if isinstance(item, str):
            if item not in shipped:
                raise ValueError(f"brake_backups: unknown profile {item!r}; the shipped ones are {list(shipped)}")
            item = shipped[item]
        if not isinstance(item, BrakeBackup):
            raise ValueError(f"brake_backups: expected a BrakeBackup or a name, got {item!r}")
        profiles.append(_check_brake(item, room))
    if not profiles or profiles[0] != shipped_brakes[0]:
        raise ValueError(
            f"brake_backups must start with the primary {shipped_brakes[0].name!r} (the start cut and "
            f"the robust backup use it), got {[p.name for p in profiles]}"
        )
    names = [p.name for p in profiles]
    if len(set(names)) != len(names):
        raise ValueError(f"brake_backups: repeated names in {names}")
    return tuple(profiles)

def _check_brake(profile: BrakeBackup, room: Sequence[float]) -> BrakeBackup:
    """``profile`` with float fields if its name, gains, level and drift are valid.

    Whether its gains stabilise hover is :meth:`QuadrotorRoomTask._hover_lyapunov`'s check, in the constructor.

    Raises:
        ValueError: naming the profile and the field.
    """
    if not (isinstance(profile.name, str) and profile.name):
        raise ValueError(f"brake_backups: a profile's name must be a non-empty string, got {profile.name!r}")
    where = f"brake_backups: profile {profile.name!r}"
    kx = _positive(f"{where}: horizontal_gain", profile.horizontal_gain)
    kz = _positive(f"{where}: vertical_gain", profile.vertical_gain)
    level = _positive(f"{where}: level", profile.level)
    drift = profile.drift
    if isinstance(drift, bool | np.bool_) or not isinstance(drift, int | float | np.integer | np.floating):
        raise ValueError(f"{where}: drift must be a real number >= 0, got {drift!r}")
    if not (math.isfinite(drift) and drift >= 0):
        raise ValueError(f"{where}: drift must be finite and >= 0, got {drift!r}")
    x_min, x_max, z_min, z_max = room
    if drift >= min(x_max - x_min, z_max - z_min) / 2:
        raise ValueError(f"{where}: drift {drift} m leaves no room for the backup set in the room {room}")
    return BrakeBackup(profile.name, kx, kz, level, float(drift))
