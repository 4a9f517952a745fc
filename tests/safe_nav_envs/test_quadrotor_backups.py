"""The quadrotor's brake-and-hover profiles (``brake_backups``): each set invariant, the primary unchanged."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from safe_nav_envs.tasks.quadrotor import BrakeBackup, QuadrotorRoomTask
from wrappers.cbf.backup import BackupConditions
from wrappers.cbf.backup_choice import MultiBackupConditions

PRIMARY = QuadrotorRoomTask.BRAKE_BACKUPS[0]


def _ellipsoid(task: QuadrotorRoomTask, profile: BrakeBackup, n: int, rng: np.random.Generator) -> torch.Tensor:
    """``(n, 6)`` states uniform in ``V_p(z) <= level`` at positions clear of the walls by more than ``drift``."""
    p = task.brake_lyapunov(profile.name).numpy()
    z = rng.standard_normal((n, 4))
    z *= (rng.uniform(0, 1, (n, 1)) ** 0.25) / np.linalg.norm(z, axis=1, keepdims=True)
    z = z @ np.linalg.cholesky(np.linalg.inv(p)).T * math.sqrt(profile.level)
    x = np.zeros((n, 6))
    x[:, 0], x[:, 1] = rng.uniform(-0.8, 0.8, n), rng.uniform(0.2, 1.8, n)
    x[:, 2], x[:, 3], x[:, 4], x[:, 5] = z[:, 2] + math.pi / 2, z[:, 0], z[:, 1], z[:, 3]
    return torch.as_tensor(x)


@pytest.mark.parametrize("profile", QuadrotorRoomTask.BRAKE_BACKUPS, ids=lambda p: p.name)
def test_each_profile_set_is_invariant_under_its_own_controller(profile: BrakeBackup) -> None:
    """From V_p <= level and every wall >= drift: V_p never rises, the vehicle drifts < drift, stays in the room.

    The rise allowed, 1e-10, is the smooth thrust clip's offset of the hover thrust, met where V_p is ~1e-11
    (DECISIONS.md#quadrotor-backups).
    """
    task = QuadrotorRoomTask(brake_backups="all")
    backup = {b.name: b for b in task.backups()}[profile.name]
    x0 = _ellipsoid(task, profile, 1000, np.random.default_rng(7))
    rows = backup.terminal(x0)
    assert rows.shape == (1000, 5)
    assert bool((rows >= -1e-12).all())  # in the set (the rows are >= 0)
    scale = task.BACKUP_LEVEL / profile.level  # the row is scale (level - V_p)
    x, v_prev = x0, profile.level - rows[:, 0] / scale
    drift = torch.zeros(1000, dtype=torch.float64)
    for _ in range(160):  # 8 s
        x = task.step(x, backup.controller(x))
        v = profile.level - backup.terminal(x)[:, 0] / scale
        assert bool((v <= v_prev + 1e-10).all())
        assert bool((task.safety(x) > 0).all())
        v_prev = v
        drift = torch.maximum(drift, torch.linalg.vector_norm(x[:, :2] - x0[:, :2], dim=-1))
    assert float(drift.max()) < profile.drift
    assert float(v_prev.max()) < 1e-6  # at rest at hover


def test_the_primary_alone_is_the_default_and_unchanged() -> None:
    """Default: one backup, backup_input / backup_terminal themselves; "all" starts with the same, to the bit."""
    task = QuadrotorRoomTask()
    assert task.brake_backups == (PRIMARY,)
    (only,) = task.backups()
    assert only.controller == task.backup_input and only.terminal == task.backup_terminal
    assert isinstance(task.certifier(backend="torch"), BackupConditions)
    every = QuadrotorRoomTask(brake_backups="all")
    assert [p.name for p in every.brake_backups] == [p.name for p in QuadrotorRoomTask.BRAKE_BACKUPS]
    assert torch.equal(every.brake_lyapunov(PRIMARY.name), task._lyapunov)
    x = torch.as_tensor(np.random.default_rng(8).uniform(*task.certified_box(), (500, 6)))
    first = every.backups()[0]
    assert first.name == PRIMARY.name
    assert torch.equal(first.controller(x), task.backup_input(x))
    assert torch.equal(first.terminal(x), task.backup_terminal(x))
    assert QuadrotorRoomTask(brake_backups=[PRIMARY.name]).brake_backups == (PRIMARY,)
    # The start cut is the primary's whatever the selection: the env draws the same starts.
    rng_a, rng_b = np.random.default_rng(9), np.random.default_rng(9)
    for _ in range(3):
        np.testing.assert_array_equal(task.sample_initial_state(rng_a), every.sample_initial_state(rng_b))


def test_known_answer_a_fast_climb_at_the_ceiling_only_the_firm_vertical_brake_stops() -> None:
    """Hover attitude, 0.45 m below the ceiling, climbing at 2 m/s.

    The primary brakes as ``vz_{k+1} = (1 - k_z dt) vz_k``: it rises ``v / k_z = 0.5`` m (the geometric
    series of the Euler steps) and hits the ceiling. ``firm_vertical`` (``k_z = 8``) wants ``g - 8 vz < 0``
    while ``vz > g / 8``: the thrust clips to ~0, the vehicle decelerates at ``g``, then brakes at 8 1/s:
    it rises ~0.3 m (``(v^2 - (g/8)^2) / 2g + g / 64`` = 0.28 m continuous, 0.305 m Euler) and ends clear of
    the ceiling by 0.145 m, more than its drift bound 0.08 m and the 0.01 m tightening. ``gentle`` rises 0.8 m.
    """
    task = QuadrotorRoomTask(brake_backups="all")
    x = torch.tensor([[0.0, task.room[3] - 0.45, math.pi / 2, 0.0, 2.0, 0.0]], dtype=torch.float64)
    certifier = task.certifier(backend="torch")
    assert isinstance(certifier, MultiBackupConditions)
    with torch.no_grad():
        members = zip(certifier.backup_names, certifier.members, strict=True)
        lowest = {n: float(m.lowest_torch(x)[0]) for n, m in members}
    tightened = task.BACKUP_DRIFT + 0.01  # the drift bound and the 0.01 m tightening (DECISIONS.md#backup-cbf-defaults)
    assert lowest["brake"] == pytest.approx(0.45 - 0.5 - tightened, abs=3e-3)  # rises 0.501 m
    assert lowest["firm_vertical"] == pytest.approx(0.45 - 0.305 - tightened, abs=3e-3)
    assert lowest["gentle"] < -0.3
    assert not bool(task.certified(x, backend="torch", backups="primary")[0])
    assert bool(task.certified(x, backend="torch")[0])
    assert not bool(QuadrotorRoomTask().certified(x, backend="torch")[0])


def test_every_profile_never_certifies_fewer_states_than_the_primary_alone() -> None:
    """The filter's certifier (generated C): the union's certificate is the primary's or larger, on every state."""
    primary, every = QuadrotorRoomTask(), QuadrotorRoomTask(brake_backups="all")
    rng = np.random.default_rng(10)
    box = rng.uniform(*primary.certified_box(), (400, 6))
    starts = np.stack([primary.initial_candidate(rng) for _ in range(400)])
    x = np.concatenate([box, starts])
    one, union = primary.certifier().lowest(x), every.certifier().lowest(x)
    assert bool((union >= one - 1e-9).all())
    assert bool((every.filter_certifies(torch.as_tensor(x)) >= primary.filter_certifies(torch.as_tensor(x))).all())
    assert float((union >= 0).mean()) > float((one >= 0).mean())  # and certifies more (DECISIONS.md#quadrotor-backups)


def test_the_env_passes_brake_backups_to_its_task() -> None:
    env = gym.make("SafeNav/QuadrotorRoom-v0", brake_backups="all")
    try:
        assert env.unwrapped.task.brake_backups == QuadrotorRoomTask.BRAKE_BACKUPS  # type: ignore[attr-defined]
    finally:
        env.close()


@pytest.mark.parametrize(
    ("selection", "message"),
    [
        ("most", "must be 'primary', 'all' or a sequence"),
        (3, "must be 'primary', 'all' or a sequence"),
        (["brake", "firmest"], "unknown profile 'firmest'"),
        (["gentle", "brake"], "must start with the primary 'brake'"),
        ([], "must start with the primary"),
        (["brake", "gentle", "gentle"], "repeated names"),
        ([PRIMARY, (1, 2)], "expected a BrakeBackup or a name"),
        ([PRIMARY, BrakeBackup("", 3.0, 3.0, 0.1, 0.08)], "name must be a non-empty string"),
        ([PRIMARY, BrakeBackup("k", -3.0, 3.0, 0.1, 0.08)], "profile 'k': horizontal_gain must be finite and > 0"),
        ([PRIMARY, BrakeBackup("k", 3.0, math.nan, 0.1, 0.08)], "profile 'k': vertical_gain must be finite"),
        ([PRIMARY, BrakeBackup("k", 3.0, 3.0, 0.0, 0.08)], "profile 'k': level must be finite and > 0"),
        ([PRIMARY, BrakeBackup("k", 3.0, 3.0, 0.1, -0.1)], "profile 'k': drift must be finite and >= 0"),
        ([PRIMARY, BrakeBackup("k", 3.0, 3.0, 0.1, "0.1")], "profile 'k': drift must be a real number"),  # type: ignore[arg-type]
        ([PRIMARY, BrakeBackup("k", 3.0, 3.0, 0.1, 0.9)], "profile 'k': drift 0.9 m leaves no room"),
        ([PRIMARY, BrakeBackup("k", 50.0, 3.0, 0.1, 0.08)], "profile 'k': the backup controller does not stabilise"),
        ([BrakeBackup("brake", 5.0, 5.0, 0.2, 0.08)], "must start with the primary"),
    ],
)
def test_bad_brake_backups_raise_a_clear_error(selection: object, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        QuadrotorRoomTask(brake_backups=selection)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown backup profile 'gentle'"):
        QuadrotorRoomTask().brake_lyapunov("gentle")
