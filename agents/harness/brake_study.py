"""The quadrotor's brake backups: each backup set's invariance and drift, and what each certifies.

For every one of ``QuadrotorRoomTask.BRAKE_BACKUPS``:

- *the set*: ``set_states`` states uniform in its ellipsoid ``V_p(z) <= level`` (at rest
  position, seeded), rolled ``set_steps`` steps of the Euler closed loop under its own
  controller: the largest rise of ``V_p`` from one step to the next, the largest ``V_p`` met
  (``<= level``: the sublevel set is invariant) and the largest drift from the start position
  (``< drift``: a wall distance ``>= drift`` stays ``> 0``);
- *the certificate*: the share of ``states`` states uniform in ``task.certified_box()`` and of
  ``states`` candidate env starts (``task.initial_candidate``, before the cut) that the brake
  alone certifies (eager torch certifier, as ``task.certified(..., backend="torch")``), and the
  union of all against the primary alone.

``scripts/quadrotor_brakes.py`` is its command line; DECISIONS.md#quadrotor-backups quotes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from agents.planning import check_count
from safe_nav_envs.tasks.quadrotor import BrakeBackup, QuadrotorRoomTask

__all__ = ["BrakeStudyConfig", "ellipsoid_states", "run", "set_check"]


@dataclass(frozen=True)
class BrakeStudyConfig:
    """One measurement.

    Attributes:
        set_states: States per profile sampled in its backup set's ellipsoid.
        set_steps: Closed-loop steps they are rolled (``dt`` each).
        states: States drawn from the certified box, and as many candidate env starts.
        seed: Seed of the generators.
    """

    set_states: int = 20000
    set_steps: int = 300
    states: int = 6000
    seed: int = 0

    def __post_init__(self) -> None:
        check_count("set_states", self.set_states, 1)
        check_count("set_steps", self.set_steps, 1)
        check_count("states", self.states, 1)


def ellipsoid_states(
    task: QuadrotorRoomTask, profile: BrakeBackup, n: int, rng: np.random.Generator, level: float | None = None
) -> torch.Tensor:
    """``(n, 6)`` states at ``(0, 1)`` with ``z = (vx, vz, tilt, omega)`` uniform in ``V_p(z) <= level``.

    ``level`` defaults to the profile's own; ``profile`` must be one of ``task.brake_backups``.
    """
    p = task.brake_lyapunov(profile.name).numpy()
    chol = np.linalg.cholesky(np.linalg.inv(p))
    z = rng.standard_normal((n, 4))
    z *= (rng.uniform(0, 1, (n, 1)) ** 0.25) / np.linalg.norm(z, axis=1, keepdims=True)
    z = z @ chol.T * math.sqrt(profile.level if level is None else level)
    x = np.zeros((n, 6))
    x[:, 1] = 1.0
    x[:, 2], x[:, 3], x[:, 4], x[:, 5] = z[:, 2] + math.pi / 2, z[:, 0], z[:, 1], z[:, 3]
    return torch.as_tensor(x)


def set_check(
    task: QuadrotorRoomTask, profile: BrakeBackup, x0: torch.Tensor, steps: int
) -> tuple[float, float, float]:
    """``(largest one-step rise of V_p, largest V_p, largest drift in m)`` of ``x0 (n, 6)`` under the profile."""
    p = task.brake_lyapunov(profile.name)
    controller = dict((b.name, b.controller) for b in task.backups())[profile.name]

    def lyapunov(x: torch.Tensor) -> torch.Tensor:
        z = task._hover_error(x)
        return torch.einsum("ni,ij,nj->n", z, p, z)

    x, v_prev = x0, lyapunov(x0)
    rise, top, drift = -math.inf, float(v_prev.max()), 0.0
    with torch.no_grad():
        for _ in range(steps):
            x = task.step(x, controller(x))
            v = lyapunov(x)
            rise, top = max(rise, float((v - v_prev).max())), max(top, float(v.max()))
            drift = max(drift, float(torch.linalg.vector_norm(x[:, :2] - x0[:, :2], dim=-1).max()))
            v_prev = v
    return rise, top, drift


def run(cfg: BrakeStudyConfig) -> dict[str, dict[str, float]]:
    """Per profile (and ``"primary"`` / ``"all"`` for the certificate): the measured numbers, printed as tables."""
    task = QuadrotorRoomTask(brake_backups="all")
    rng = np.random.default_rng(cfg.seed)
    out: dict[str, dict[str, float]] = {}
    print(f"backup sets: {cfg.set_states} states uniform in each ellipsoid, {cfg.set_steps} steps (seed {cfg.seed})\n")
    print("| profile | k_x, k_z (1/s) | level | drift bound (m) | max V rise per step | max V | max drift (m) |")
    print("|---|---|---|---|---|---|---|")
    for profile in task.brake_backups:
        rise, top, drift = set_check(task, profile, ellipsoid_states(task, profile, cfg.set_states, rng), cfg.set_steps)
        out[profile.name] = {"rise": rise, "max_v": top, "drift": drift}
        print(f"| {profile.name} | {profile.horizontal_gain:g}, {profile.vertical_gain:g} | {profile.level:g} | "
              f"{profile.drift:g} | {rise:.1e} | {top:.4f} | {drift:.4f} |")  # fmt: skip
    low, high = task.certified_box()
    samples = {
        "certified box": torch.as_tensor(rng.uniform(low, high, (cfg.states, task.nx))),
        "env candidates": torch.as_tensor(np.stack([task.initial_candidate(rng) for _ in range(cfg.states)])),
    }
    certifier = task.certifier(backend="torch")
    members = getattr(certifier, "members", (certifier,))
    print(f"\ncertified share of {cfg.states} states per sample (eager certifier)\n")
    print("| backups | " + " | ".join(samples) + " |")
    print("|---|" + "---|" * len(samples))
    shares: dict[str, list[float]] = {}
    for x in samples.values():
        with torch.no_grad():
            ok = torch.stack([m.lowest_torch(x) >= 0 for m in members]).numpy()
        for i, profile in enumerate(task.brake_backups):
            shares.setdefault(f"{profile.name} alone", []).append(float(ok[i].mean()))
        shares.setdefault("all (the union)", []).append(float(ok.any(0).mean()))
        shares.setdefault("states only a non-primary profile certifies", []).append(float((ok.any(0) & ~ok[0]).mean()))
    for row, values in shares.items():
        out[row] = dict(zip(samples, values, strict=True))
        print(f"| {row} | " + " | ".join(f"{100 * v:.2f} %" for v in values) + " |")
    return out
