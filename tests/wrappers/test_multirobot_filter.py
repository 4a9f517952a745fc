"""``CBFSafetyFilter`` on ``SafeNav/MultiRobot-v0``: head-on robots kept apart, no NaN at N = 16, the exact swap."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch

from safe_nav_envs import MultiRobotEnv, MultiRobotTask
from wrappers import CBFSafetyFilter

torch.set_num_threads(1)

Nominal = Callable[[np.ndarray, np.random.Generator], np.ndarray]
_FILTERS: dict[tuple[tuple[str, Any], ...], CBFSafetyFilter] = {}


def _filtered(**kwargs: Any) -> CBFSafetyFilter:
    """``CBFSafetyFilter(MultiRobotEnv(terminate_on_collision=False, **kwargs))``, built once per module (seconds at
    N = 8); every episode here starts with a reset."""
    key = tuple(sorted(kwargs.items()))
    if key not in _FILTERS:
        _FILTERS[key] = CBFSafetyFilter(MultiRobotEnv(terminate_on_collision=False, **kwargs))
    return _FILTERS[key]


def _nominals(task: MultiRobotTask) -> dict[str, Nominal]:
    """Random in the box, the task's adversarial input, and every robot straight at its goal at full acceleration."""
    direction = (task.goal.numpy() - task.start_positions.reshape(-1)) / (2 * task.start_radius)
    return {
        "random": lambda x, rng: rng.uniform(-task.a_max, task.a_max, task.nu),
        "adversarial": lambda x, rng: task.adversarial_input(torch.as_tensor(x)).numpy(),
        "to_goal": lambda x, rng: task.a_max * direction,
    }


def _check_action(task: MultiRobotTask, info: dict) -> None:
    action = info["action_filtered"]
    assert action.shape == (task.nu,) and np.all(np.isfinite(action)), info["cbf_status"]
    assert np.all(np.abs(action) <= task.a_max + 1e-9)


def _episode(env: CBFSafetyFilter, nominal: Nominal, start: np.ndarray | None, seed: int, steps: int) -> list[dict]:
    options = None if start is None else {"initial_state": start}
    _, info = env.reset(seed=seed, options=options)
    rng = np.random.default_rng(seed)
    infos = [info]
    for _ in range(steps):
        info = env.step(nominal(infos[-1]["state"], rng))[4]
        _check_action(env.unwrapped.task, info)
        infos.append(info)
    return infos


@pytest.mark.parametrize(("half_gap", "speed"), [(0.5, 0.5), (0.75, 1.0)])
def test_two_robots_head_on_are_kept_apart(half_gap: float, speed: float) -> None:
    """On the x-axis, moving at each other, nominal full acceleration at each other: exactly the symmetry line.

    The filter brakes both (the pair's gradient is along x, so nothing moves in y), they come to rest apart and
    mirror images of each other; the separation never drops below the backup's 0.01 m tightening.
    """
    env = CBFSafetyFilter(MultiRobotEnv(n_robots=2, terminate_on_collision=False))
    task = env.unwrapped.task
    start = np.array([-half_gap, 0.0, speed, 0.0, half_gap, 0.0, -speed, 0.0])
    assert bool(task.certified(torch.as_tensor(start)))
    infos = _episode(env, lambda x, rng: np.array([1.0, 0.0, -1.0, 0.0]), start, 0, 100)
    states = np.stack([i["state"] for i in infos])
    margins = np.array([i["safety_margin"] for i in infos])
    assert margins.min() >= task.BACKUP_TIGHTENING - 1e-9
    assert np.all(states[:, [1, 3, 5, 7]] == 0.0)  # no sideways motion
    np.testing.assert_allclose(states[:, 4], -states[:, 0], rtol=0, atol=1e-9)  # mirror images
    assert np.abs(states[-1, [2, 6]]).max() < 1e-3  # at rest at the end
    assert sum(i.get("cbf_active", False) for i in infos[1:]) > 0
    env.close()


# The default tier at the registered N = 4; N = 8 (~10 s to build and run) and 16 (~1 min to build) in the slow one.
@pytest.mark.parametrize(
    "n_robots", [4, pytest.param(8, marks=pytest.mark.slow), pytest.param(16, marks=pytest.mark.slow)]
)
def test_many_robots_never_nan(n_robots: int) -> None:
    """Env starts, the states of an adversarial filtered episode (the certified set's edge) and near-collision
    states (not certified); random, adversarial and huge nominal inputs: the input is finite and in the box."""
    env = _filtered(n_robots=n_robots)
    task = env.unwrapped.task
    nominals = _nominals(task)
    episode = _episode(env, nominals["adversarial"], None, 1, 30)
    assert min(i["safety_margin"] for i in episode) >= task.BACKUP_TIGHTENING - 1e-9
    rng = np.random.default_rng(0)
    states = [env.reset(seed=k)[1]["state"] for k in range(3)] + [i["state"] for i in episode[5::5]]
    for base in list(states):
        near = base.copy()  # robot 1 just clear of robot 0 (5 mm), closing at 1 m/s
        offset = rng.normal(size=2)
        offset *= (2 * task.robot_radius + 0.005) / np.linalg.norm(offset)
        near[4:6] = near[0:2] + offset
        near[6:8] = -offset / np.linalg.norm(offset)
        states.append(near)
    assert not bool(task.certified(torch.as_tensor(np.stack(states[len(states) // 2 :]))).any())
    for k, x in enumerate(states):
        for nominal in (nominals["random"](x, rng), nominals["adversarial"](x, rng), rng.choice([-1e3, 1e3], task.nu)):
            env.reset(seed=k, options={"initial_state": x})
            _check_action(task, env.step(nominal)[4])


@pytest.mark.parametrize(
    ("n_robots", "nominal"),
    [(4, "random"), (4, "adversarial"), (4, "to_goal"), pytest.param(8, "to_goal", marks=pytest.mark.slow)],
)  # N = 8 the straight crossing only (seconds per episode), in the slow tier
def test_exact_symmetric_swap_stays_safe(n_robots: int, nominal: str) -> None:
    """``start_jitter = 0``: every straight path crosses the centre at the same time; the filter resolves it."""
    env = _filtered(n_robots=n_robots, start_jitter=0.0)
    task = env.unwrapped.task
    infos = _episode(env, _nominals(task)[nominal], None, 0, 100)
    np.testing.assert_array_equal(infos[0]["state"].reshape(n_robots, 4)[:, :2], task.start_positions)
    assert min(i["safety_margin"] for i in infos) >= task.BACKUP_TIGHTENING - 1e-9
    assert {i["cbf_fallback"] for i in infos[1:]} <= {"none", "backup", "blend"}


def test_pairwise_form_builds_and_filters_at_four_robots() -> None:
    """The explicit relative-degree-2 barriers (6 pairs + 16 walls): finite inputs in the box; random inputs safe."""
    env = CBFSafetyFilter(MultiRobotEnv(n_robots=4, barrier_form="pairwise", terminate_on_collision=False))
    task = env.unwrapped.task
    assert len(task.barriers()) == 6 + 16
    nominals = _nominals(task)
    random_run = _episode(env, nominals["random"], None, 0, 100)
    assert min(i["safety_margin"] for i in random_run) > 0
    assert any(i["cbf_active"] for i in random_run[1:])
    _episode(env, nominals["adversarial"], None, 1, 100)  # finite and in the box (checked per step)
    env.close()
