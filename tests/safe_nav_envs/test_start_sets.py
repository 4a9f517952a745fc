"""The stress suite's start sets: certified, inside their documented boxes, covering them, with known edges."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from safe_nav_envs import TaskModel

torch.set_num_threads(1)  # batched rollouts of small tensors: extra threads only contend on a shared machine

#: The head-on edge of the backup form's certified set (bisected, DECISIONS.md#stress-suite).
HEAD_ON_EDGE = 0.41217


def _task(env_id: str, **kwargs: object) -> TaskModel:
    return gym.make(env_id, **kwargs).unwrapped.task


def test_every_task_names_its_start_sets(env_id: str) -> None:
    task = _task(env_id)
    sets = task.start_sets()
    assert list(sets)[:2] == ["env", "certified"]
    assert sets["env"] == task.sample_initial_state
    assert set(sets) == set(type(task).START_SETS)


def test_start_set_draws_are_certified_safe_and_deterministic(env_id: str) -> None:
    env = gym.make(env_id)
    task = env.unwrapped.task
    for name, sampler in task.start_sets().items():
        xs = np.stack([sampler(np.random.default_rng(i)) for i in range(40)])
        x = torch.as_tensor(xs)
        assert bool(task.filter_certifies(x).all()), name
        assert bool(task.certified(x).all()), name  # the default form is the backup CBF
        assert bool((task.safety(x) > 0).all()), name
        assert all(env.observation_space.contains(s.astype(np.float32)) for s in xs), name
        np.testing.assert_array_equal(sampler(np.random.default_rng(3)), xs[3])


def test_certified_draws_lie_in_the_box_and_cover_it(env_id: str) -> None:
    """Every coordinate but the angles reaches both ends of the box; every cell of a 4 x 4 position grid is visited.

    (The angles span the whole circle in the box; the certified set does not: the quadrotor is certified
    only up to about 1.8 rad from hover.)
    """
    task = _task(env_id)
    low, high = task.certified_box()
    rng = np.random.default_rng(0)
    xs = np.stack([task.sample_certified_state(rng) for _ in range(600)])
    assert bool(np.all(xs >= low) and np.all(xs < high))
    span = high - low
    free = [i for i in range(task.nx) if i not in task.angle_indices]
    np.testing.assert_array_less((xs.min(0) - low)[free], 0.1 * span[free])
    np.testing.assert_array_less((high - xs.max(0))[free], 0.1 * span[free])
    cells = np.floor(4 * (xs[:, :2] - low[:2]) / span[:2]).astype(int)
    assert len({tuple(c) for c in cells}) == 16


@pytest.mark.parametrize(
    ("env_id", "fraction", "primary"), [("SafeNav/Unicycle-v0", 0.95, 0.85), ("SafeNav/QuadrotorRoom-v0", 0.10, 0.10)]
)
def test_certified_fraction_of_the_box_is_as_documented(env_id: str, fraction: float, primary: float) -> None:
    """DECISIONS.md#stress-suite and #multiple-backups: the union of the backups, and the primary alone."""
    task = _task(env_id)
    low, high = task.certified_box()
    x = torch.as_tensor(np.random.default_rng(1).uniform(low, high, size=(4000, task.nx)))
    assert float(task.filter_certifies(x).double().mean()) == pytest.approx(fraction, abs=0.02)
    assert float(task.certified(x, backups="primary").double().mean()) == pytest.approx(primary, abs=0.02)


def test_unicycle_head_on_line_holds_the_issue_starts() -> None:
    """(-1, 0, 0) ... (-0.45, 0, 0) are certified, (-0.4, 0, 0) is not; the edge lies at 0.41217 m."""
    task = _task("SafeNav/Unicycle-v0")
    for d in (1.0, 0.8, 0.6, 0.5, 0.45, HEAD_ON_EDGE + 1e-4):
        x = torch.as_tensor(task.head_on_state(d))
        assert bool(task.certified(x)), d
        np.testing.assert_array_equal(task.head_on_state(d), [-d, 0.0, 0.0])
    for d in (0.4, HEAD_ON_EDGE - 1e-4, 0.3):
        assert not bool(task.certified(torch.as_tensor(task.head_on_state(d)))), d
    rng = np.random.default_rng(0)
    xs = np.stack([task.sample_head_on_state(rng) for _ in range(1000)])
    assert bool(np.all(xs[:, 1:] == 0.0))
    d = -xs[:, 0]
    assert HEAD_ON_EDGE <= d.min() < HEAD_ON_EDGE + 0.01 and d.max() > task.HEAD_ON_MAX_DISTANCE - 0.01
    assert d.max() <= task.HEAD_ON_MAX_DISTANCE
    assert d.mean() == pytest.approx((HEAD_ON_EDGE + task.HEAD_ON_MAX_DISTANCE) / 2, abs=0.02)  # uniform


def test_unicycle_head_on_line_follows_the_barrier_form() -> None:
    """With the paper's eq. 9 filter the line starts where ``psi_1 >= 0``: ``8 d^2 - 2 d - 0.32 >= 0``, 0.3609 m."""
    task = _task("SafeNav/Unicycle-v0", barrier_form="paper")
    edge = (2 + math.sqrt(4 + 4 * 8 * 0.32)) / 16
    rng = np.random.default_rng(0)
    d = -np.stack([task.sample_head_on_state(rng) for _ in range(500)])[:, 0]
    assert edge <= d.min() < edge + 0.01
    assert bool((d < HEAD_ON_EDGE).any())  # states the backup form would not certify


def test_unicycle_head_on_line_moves_with_the_obstacle() -> None:
    task = _task("SafeNav/Unicycle-v0", obstacle_center=(0.3, -0.2), goal=(1.0, 0.0))
    x = task.sample_head_on_state(np.random.default_rng(0))
    assert x[1] == -0.2 and x[2] == 0.0 and x[0] < 0.3 - HEAD_ON_EDGE
    low, high = task.certified_box()
    np.testing.assert_allclose(low, [-0.9, -1.2, -math.pi])
    np.testing.assert_allclose(high, [1.3, 0.8, math.pi])


def test_quadrotor_certified_states_reach_far_tilts_and_spins() -> None:
    """Uniform in the box, not just near hover: tilts beyond 1 rad and full speed occur."""
    task = _task("SafeNav/QuadrotorRoom-v0")
    rng = np.random.default_rng(2)
    xs = np.stack([task.sample_certified_state(rng) for _ in range(400)])
    tilt = np.abs(np.remainder(xs[:, 2] - math.pi / 2 + math.pi, 2 * math.pi) - math.pi)
    assert tilt.max() > 1.0
    assert np.abs(xs[:, 3:5]).max() > 1.9 and np.abs(xs[:, 5]).max() > 1.9


def test_rejection_gives_up_on_an_empty_set() -> None:
    task = _task("SafeNav/Unicycle-v0")
    task.REJECTION_ROUNDS = 2  # instance attribute: this task only
    with pytest.raises(RuntimeError, match="none of 256 candidates"):
        task.sample_accepted(np.random.default_rng(0), lambda r, n: np.zeros((n, 3)), "the obstacle centre")


def test_filter_check_agrees_with_the_eager_certified(env_id: str) -> None:
    """The compiled check the start sets use is the eager ``certified`` (on 2,000 box states; batched shapes kept)."""
    task = _task(env_id)
    low, high = task.certified_box()
    x = torch.as_tensor(np.random.default_rng(4).uniform(low, high, size=(40, 50, task.nx)))
    got = task.filter_certifies(x)
    assert got.shape == (40, 50) and got.dtype == torch.bool
    assert torch.equal(got, task.certified(x))
    assert 0 < int(got.sum()) < got.numel()
