"""``SafeNav/MultiRobot-v0`` and its task model: known answers, Gymnasium's checker per N, determinism, errors."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from safe_nav_envs import MultiRobotEnv, MultiRobotTask

torch.set_num_threads(1)

ENV_ID = "SafeNav/MultiRobot-v0"


def _two_robots() -> tuple[MultiRobotTask, torch.Tensor]:
    """N = 2 and the state p_0 = (0.3, -0.2), v_0 = (0.5, 0.1), p_1 = (-0.4, 0.6), v_1 = (-0.2, 0.3)."""
    task = MultiRobotTask(n_robots=2)
    return task, torch.tensor([0.3, -0.2, 0.5, 0.1, -0.4, 0.6, -0.2, 0.3], dtype=torch.float64)


# --- the task model against hand computation --------------------------------------------------------------------
def test_dynamics_and_one_euler_step_known_answer() -> None:
    task, x = _two_robots()
    assert (task.nx, task.nu, task.dt) == (8, 4, 0.05)
    np.testing.assert_array_equal(task.f(x).numpy(), [0.5, 0.1, 0, 0, -0.2, 0.3, 0, 0])
    g = np.zeros((8, 4))
    g[2, 0] = g[3, 1] = g[6, 2] = g[7, 3] = 1.0
    np.testing.assert_array_equal(task.g(x).numpy(), g)
    assert task.g(torch.zeros(5, 3, 8, dtype=torch.float64)).shape == (5, 3, 8, 4)  # batch first
    u = torch.tensor([1.0, -0.5, 0.25, 0.0], dtype=torch.float64)
    expected = [0.3 + 0.025, -0.2 + 0.005, 0.5 + 0.05, 0.1 - 0.025, -0.4 - 0.01, 0.6 + 0.015, -0.2 + 0.0125, 0.3]
    np.testing.assert_allclose(task.step(x, u).numpy(), expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(task.positions(x).numpy(), [[0.3, -0.2], [-0.4, 0.6]])
    np.testing.assert_array_equal(task.velocities(x).numpy(), [[0.5, 0.1], [-0.2, 0.3]])
    assert task.position_indices == (0, 1, 4, 5) and task.disturbance_dims == (2, 3, 6, 7)
    assert task.state_names == ("px_0", "py_0", "vx_0", "vy_0", "px_1", "py_1", "vx_1", "vy_1")


def test_constraints_costs_and_names_known_answer() -> None:
    task, x = _two_robots()
    reach = 1.5 - 0.1
    gap = math.hypot(0.7, 0.8) - 0.2
    walls = [reach - 0.3, reach + 0.3, reach + 0.2, reach - 0.2, reach + 0.4, reach - 0.4, reach - 0.6, reach + 0.6]
    np.testing.assert_allclose(task.constraints(x).numpy(), [gap, *walls], rtol=0, atol=1e-15)
    assert task.constraint_names == (
        "pair_0_1",
        *("wall_right_0", "wall_left_0", "wall_top_0", "wall_bottom_0"),
        *("wall_right_1", "wall_left_1", "wall_top_1", "wall_bottom_1"),
    )
    assert float(task.safety(x)) == pytest.approx(min(gap, *walls), abs=1e-15)
    # Goals: the antipodal points of the start circle (robot 0 at angle 0, robot 1 at pi).
    np.testing.assert_allclose(task.goal.numpy(), [-1.0, 0.0, 1.0, 0.0], atol=1e-15)
    d0, d1 = math.hypot(1.3, -0.2), math.hypot(-1.4, 0.6)
    np.testing.assert_allclose(task.robot_distances(x).numpy(), [d0, d1], rtol=1e-15)
    assert float(task.running_cost(x, torch.zeros(4))) == pytest.approx((d0 + d1) / 2, rel=1e-15)
    assert float(task.distance_to_goal(x)) == pytest.approx(max(d0, d1), rel=1e-15)
    # Pairs in order (0,1), (0,2), (1,2) at N = 3, then the walls robot by robot.
    three = MultiRobotTask(n_robots=3)
    assert three.constraint_names[:3] == ("pair_0_1", "pair_0_2", "pair_1_2") and three.n_pairs == 3
    assert len(three.constraint_names) == 3 + 12 and len(MultiRobotTask(n_robots=16).constraint_names) == 120 + 64
    assert MultiRobotTask(n_robots=1).constraint_names == ("wall_right_0", "wall_left_0", "wall_top_0", "wall_bottom_0")


def test_pairwise_barriers_known_answer() -> None:
    task, x = _two_robots()
    barriers = task.barriers()
    assert [b.name for b in barriers] == list(task.constraint_names)
    assert all(b.relative_degree == 2 and tuple(b.alphas) == (3.0, 3.0) for b in barriers)
    assert float(barriers[0].h(x)) == pytest.approx(0.7**2 + 0.8**2 - 0.2**2, rel=1e-14)
    assert float(barriers[1].h(x)) == pytest.approx(1.4 - 0.3, rel=1e-14)  # wall_right_0


def test_adversarial_input_pushes_each_robot_at_its_nearest_hazard() -> None:
    task = MultiRobotTask(n_robots=3)
    # Robots 0 and 1 close together (0.3 apart, on a diagonal); robot 2 alone near the top wall.
    x = torch.zeros(12, dtype=torch.float64)
    x[0:2] = torch.tensor([0.0, 0.0])
    x[4:6] = torch.tensor([0.2, -0.2])
    x[8:10] = torch.tensor([-0.5, 1.3])
    u = task.adversarial_input(x).numpy()
    np.testing.assert_array_equal(u, [1.0, -1.0, -1.0, 1.0, 0.0, 1.0])
    assert task.adversarial_input(x.expand(4, 12)).shape == (4, 6)


# --- the backup -------------------------------------------------------------------------------------------------
def test_rest_travel_known_answer() -> None:
    """``d = dt v_T / c`` with ``c = dt a_max tanh(v_T / v_b) / v_T``: ``v_T^2 / (a_max tanh(1))`` at v_T = v_b."""
    task = MultiRobotTask()
    assert task.rest_travel() == pytest.approx(0.1**2 / math.tanh(1.0), rel=1e-14)
    assert MultiRobotTask(a_max=2.0).rest_travel() == pytest.approx(0.1**2 / (2 * math.tanh(1.0)), rel=1e-14)


# --- the env: Gymnasium's checker, rendering, determinism ------------------------------------------------------
@pytest.mark.parametrize("n_robots", [1, 2, 3, 8, 16])
def test_check_env_per_n(n_robots: int) -> None:
    env = gym.make(ENV_ID, n_robots=n_robots).unwrapped
    assert env.observation_space.shape == (4 * n_robots,) and env.action_space.shape == (2 * n_robots,)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    _, info = env.reset(seed=0)
    assert info["state"].shape == (4 * n_robots,) and info["safety_margin"] > 0


def test_rgb_frame_draws_every_robot() -> None:
    n = 5
    env = gym.make(ENV_ID, n_robots=n, render_mode="rgb_array").unwrapped
    _, info = env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    # One disc of the robot radius per robot, at its position, each in its own colour.
    ax = Figure().add_subplot()
    env.draw_scene(ax, info["state"][None])
    discs = [p for p in ax.patches if isinstance(p, Circle)]
    assert len(discs) == n and all(d.get_radius() == env.task.robot_radius for d in discs)
    np.testing.assert_allclose([d.center for d in discs], info["state"].reshape(n, 4)[:, :2])
    assert len({d.get_facecolor() for d in discs}) == n
    # Moving one robot changes the frame.
    moved = info["state"].copy()
    moved[4:6] *= 0.5
    env.reset(options={"initial_state": moved})
    assert not np.array_equal(env.render(), frame)
    env.close()


@pytest.mark.parametrize("n_robots", [2, 5])
def test_same_seed_same_starts_and_trajectories(n_robots: int) -> None:
    def run(seed: int) -> np.ndarray:
        env = gym.make(ENV_ID, n_robots=n_robots)
        states = [env.reset(seed=seed)[1]["state"]]
        rng = np.random.default_rng(seed)
        for _ in range(30):
            states.append(env.step(rng.uniform(-1, 1, 2 * n_robots).astype(np.float32))[4]["state"])
        return np.stack(states)

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], c[0])  # another seed, another start
    # Starts: at rest, within start_jitter of the circle points.
    task = MultiRobotTask(n_robots=n_robots)
    p = a[0].reshape(n_robots, 4)
    assert np.all(p[:, 2:] == 0)
    assert np.all(np.linalg.norm(p[:, :2] - task.start_positions, axis=1) <= task.start_jitter + 1e-12)


def test_vector_env_equals_single_envs() -> None:
    n, seed = 3, 11
    vec = gym.make_vec(ENV_ID, num_envs=n, n_robots=3)
    singles = [gym.make(ENV_ID, n_robots=3) for _ in range(n)]
    obs, infos = vec.reset(seed=seed)
    for i, single in enumerate(singles):
        np.testing.assert_array_equal(obs[i], single.reset(seed=seed + i)[0])
    rng = np.random.default_rng(0)
    for _ in range(40):
        actions = rng.uniform(-1, 1, (n, 6)).astype(np.float32)
        obs, rewards, terminated, truncated, infos = vec.step(actions)
        for i, single in enumerate(singles):
            o, r, te, tr, info = single.step(actions[i])
            np.testing.assert_array_equal(obs[i], o)
            np.testing.assert_array_equal(infos["state"][i], info["state"])
            assert rewards[i] == r and terminated[i] == te and truncated[i] == tr
    vec.close()


def test_a_symmetric_swap_without_jitter() -> None:
    """``start_jitter = 0``: every start is the exact circle, every robot at rest on it, whatever the seed."""
    env = gym.make(ENV_ID, n_robots=6, start_jitter=0.0)
    starts = np.stack([env.reset(seed=s)[1]["state"] for s in range(3)])
    task = env.unwrapped.task
    expected = np.concatenate((task.start_positions, np.zeros((6, 2))), 1).reshape(-1)
    np.testing.assert_array_equal(starts, np.tile(expected, (3, 1)))
    np.testing.assert_allclose(task.goal.numpy(), -task.start_positions.reshape(-1))


# --- bad input ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_robots": 0}, r"n_robots must be an int >= 1, got 0"),
        ({"n_robots": 2.5}, r"n_robots must be an int >= 1, got 2.5"),
        ({"n_robots": True}, r"n_robots must be an int >= 1, got True"),
        ({"robot_radius": -0.1}, r"robot_radius"),
        ({"start_jitter": -0.01}, r"start_jitter must be finite and >= 0"),
        ({"start_radius": 1.4}, r"the start circle does not fit the arena"),
        ({"n_robots": 40}, r"40 robots of radius 0.1 m with start_jitter 0.05 m can overlap"),
        ({"barrier_form": "exact"}, r"barrier_form must be one of 'backup', 'pairwise', got 'exact'"),
        ({"barrier_alpha": (1.0, 2.0, 3.0)}, r"barrier_alpha must hold 2 gains"),
        ({"a_max": 0.0}, r"a_max"),
    ],
)
def test_bad_arguments_raise_clear_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MultiRobotEnv(**kwargs)


def test_bad_goals_raise_clear_errors() -> None:
    env = gym.make(ENV_ID, n_robots=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="goal"):
        env.reset(options={"goal": [1.0, 0.0]})  # one robot's goal for two robots
    with pytest.raises(ValueError, match="two robots' goals overlap"):
        env.reset(options={"goal": [0.5, 0.0, 0.6, 0.0]})
    with pytest.raises(ValueError, match=r"within 1\.4 m of the centre"):
        env.reset(options={"goal": [1.45, 0.0, -1.0, 0.0]})
    env.reset(options={"goal": [0.5, 0.0, -0.5, 0.0]})  # a valid one is taken
    np.testing.assert_array_equal(env.unwrapped.task.goal.numpy(), [0.5, 0.0, -0.5, 0.0])
