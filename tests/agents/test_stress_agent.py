"""The stress-test stress controllers as agents: known answers, seeding, batching, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents import Agent, StressAgent, StressAgentConfig
from safe_nav_envs import QuadrotorRoomTask, TaskModel, UnicycleTask


def test_random_is_uniform_in_the_box_and_seeded() -> None:
    task = QuadrotorRoomTask()
    agent = StressAgent(task, StressAgentConfig("random"))
    assert isinstance(agent, Agent)
    agent.reset(seed=3)
    x = torch.as_tensor(np.tile(task.sample_initial_state(np.random.default_rng(0)), (4000, 1)))
    u = agent.plan(x).numpy()
    low, high = task.u_low.numpy(), task.u_high.numpy()
    assert np.all(u >= low) and np.all(u <= high)
    # Uniform: the mean sits at the box centre, the spread is (high - low) / sqrt(12).
    assert np.allclose(u.mean(0), (low + high) / 2, atol=0.03 * (high - low))
    assert np.allclose(u.std(0), (high - low) / math.sqrt(12), rtol=0.05)
    agent.reset(seed=3)
    assert np.array_equal(agent.plan(x).numpy(), u)


def test_unicycle_adversarial_turns_towards_the_obstacle() -> None:
    task = UnicycleTask()
    agent = StressAgent(task, StressAgentConfig("adversarial"))
    # Heading +x with the obstacle (at the origin) below-right: turn right (negative rate), and vice versa.
    above = agent.act(np.zeros(3), {"state": np.array([-0.5, 0.1, 0.0])})
    below = agent.act(np.zeros(3), {"state": np.array([-0.5, -0.1, 0.0])})
    assert above.tolist() == [-4.0] and below.tolist() == [4.0]
    # The generic rule of the base class (the corner that lowers the nearest constraint most) agrees here.
    x = torch.tensor([[-0.5, 0.1, 0.0], [-0.5, -0.1, 0.0]], dtype=torch.float64)
    assert torch.equal(TaskModel.adversarial_input(task, x), task.adversarial_input(x))


def test_quadrotor_hold_controllers() -> None:
    task = QuadrotorRoomTask()
    hover = np.array([0.0, 1.0, math.pi / 2, 0.0, 0.0, 0.0])
    hold = StressAgent(task, StressAgentConfig("hold_random"))
    hold.reset(seed=0)
    u = hold.act(hover, {"state": hover})
    assert u[1] == pytest.approx(0.0, abs=1e-12) and 0.0 <= u[0] <= float(task.u_high[0])
    # Tilted right of hover (theta < pi/2): J theta_ddot = -M, so turning back needs a negative torque.
    tilted = hover + np.array([0, 0, -0.2, 0, 0, 0])
    assert hold.act(tilted, {"state": tilted})[1] < 0
    push = StressAgent(task, StressAgentConfig("hold_adversarial"))
    near_floor = np.array([0.0, 0.15, math.pi / 2, 0.0, 0.0, 0.0])
    assert push.act(near_floor, {"state": near_floor})[0] == 0.0  # no thrust above the floor


def test_unknown_controller_is_named() -> None:
    with pytest.raises(ValueError, match=r"UnicycleTask has no stress controller 'hold_random'; it has: adversarial"):
        StressAgent(UnicycleTask(), StressAgentConfig("hold_random"))


def test_per_problem_seeds_match_single_problems() -> None:
    task = UnicycleTask()
    xs = torch.as_tensor(np.stack([task.sample_initial_state(np.random.default_rng(i)) for i in range(3)]))
    batch = StressAgent(task)
    batch.reset(seed=[10, 11, 12])
    together = batch.plan(xs)
    for b, s in enumerate((10, 11, 12)):
        single = StressAgent(task)
        single.reset(seed=s)
        assert torch.equal(single.plan(xs[b]), together[b : b + 1])
    with pytest.raises(ValueError, match="per-problem seeds"):
        batch.plan(xs[:2])


def test_the_names_before_the_glossary_rename_warn_and_still_work() -> None:
    """The old names of the stress controllers (agent, config, class attribute, method): deprecated aliases."""
    import agents
    import agents.nominal
    from safe_nav_envs.tasks.base import TaskModel
    from safe_nav_envs.tasks.unicycle import UnicycleTask

    with pytest.warns(DeprecationWarning, match="use agents.StressAgent"):
        assert agents.NominalAgent is agents.StressAgent
    with pytest.warns(DeprecationWarning, match="use agents.StressAgentConfig"):
        assert agents.nominal.NominalConfig is agents.StressAgentConfig
    with pytest.warns(DeprecationWarning, match="STRESS_CONTROLLERS"):
        assert UnicycleTask.NOMINAL_INPUTS == TaskModel.STRESS_CONTROLLERS
    task = UnicycleTask()
    with pytest.warns(DeprecationWarning, match="stress_controllers"):
        assert set(task.nominal_inputs()) == set(task.stress_controllers())
    with pytest.raises(AttributeError):
        agents.NoSuchAgent  # noqa: B018


def test_a_task_written_against_the_old_class_attribute_keeps_its_controllers() -> None:
    from safe_nav_envs.tasks.unicycle import UnicycleTask

    with pytest.warns(DeprecationWarning, match="OldTask.NOMINAL_INPUTS is deprecated"):

        class OldTask(UnicycleTask):
            NOMINAL_INPUTS = {"random": "uniform_input", "spin": "adversarial_input"}  # noqa: RUF012

    assert set(OldTask().stress_controllers()) == {"random", "spin"}
    assert set(OldTask.STRESS_CONTROLLERS) == {"random", "spin"}

