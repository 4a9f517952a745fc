"""Several backups (wrappers.cbf.backup_choice): known answers, the choice's hysteresis, the union's guarantee."""

from __future__ import annotations

import itertools
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
from safe_nav_envs.tasks.unicycle import UnicycleTask
from wrappers import CBFSafetyFilter, MultiBackupConditions, SafetyFilterConfig, VectorCBFSafetyFilter
from wrappers.cbf.backup import BackupConditions
from wrappers.cbf.batch import BatchSafetyFilter


def _task() -> UnicycleTask:
    return UnicycleTask()


def _circle_certificates(task: UnicycleTask, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """By hand: each turn's Euler polygon lies on a circle about ``c(x)``, so the lowest value along the
    rollout is the circle's clearance ``||c - c_obs|| - rho - r_obs`` (triangle inequality at every
    vertex), minus the margin."""
    rho, half = task.turning_radius(), float(task.u_high[0]) * task.dt / 2
    px, py, th = x[:, 0], x[:, 1], x[:, 2]
    left = np.stack((px - rho * np.sin(th - half), py + rho * np.cos(th - half)), 1)
    right = np.stack((px + rho * np.sin(th + half), py - rho * np.cos(th + half)), 1)
    r, margin = task.obstacle_radius, task.BACKUP_TIGHTENING
    clear = [np.linalg.norm(c, axis=1) - rho - r - margin for c in (left, right)]
    return clear[0], clear[1]


def test_right_of_the_head_on_line_the_right_turn_certifies_where_the_left_cannot() -> None:
    """(-0.42, -0.02, 0): the car 2 cm right of the line through the obstacle centre, heading along it.

    By hand (rho = v dt / (2 sin(u_max dt / 2)) = 0.250417 m, u_max dt / 2 = 0.1): the left circle's
    centre (-0.42 + rho sin 0.1, -0.02 + rho cos 0.1) = (-0.39500, 0.22917) lies 0.45667 m from the
    obstacle centre, short of rho + r_obs + margin = 0.46042 m: -0.00375 m; the right one's,
    (-0.39500, -0.26917), lies 0.47799 m away: +0.01757 m.
    """
    task = _task()
    x = np.array([[-0.42, -0.02, 0.0]])
    cert = task.certifier()
    assert isinstance(cert, MultiBackupConditions)
    assert cert.backup_names == ("left", "right", "straight")
    values = cert.certificates(x)[0]
    assert values[0] == pytest.approx(-0.0037530467, abs=1e-9)
    assert values[1] == pytest.approx(0.0175738457, abs=1e-9)
    assert values[2] < 0  # heading at the obstacle: straight on hits it
    assert not bool(task.certified(torch.as_tensor(x), backups="primary")[0])
    assert bool(task.certified(torch.as_tensor(x))[0])
    assert cert.select(x, remember=False).tolist() == [1]
    # The filter: the left-turn nominal cannot be kept; the applied input leads to a certified state.
    env = gym.make("SafeNav/Unicycle-v0")
    flt = CBFSafetyFilter(env).filter
    for u_nom in (4.0, 0.0, -4.0):
        flt.reset_episode()
        u, res = flt.filter(x[0], np.array([u_nom]))
        assert res.backup == "right"
        assert cert.accepts(x[0], u)
    env.close()


def test_each_turns_certificate_is_its_circles_clearance_on_random_states() -> None:
    task = _task()
    low, high = task.certified_box()
    x = np.random.default_rng(3).uniform(low, high, size=(500, 3))
    left, right = _circle_certificates(task, x)
    cert = task.certifier()
    values = cert.certificates(x)
    np.testing.assert_allclose(values[:, 0], left, atol=1e-9)
    np.testing.assert_allclose(values[:, 1], right, atol=1e-9)
    np.testing.assert_allclose(cert.lowest(x), values.max(1))
    # Straight on, heading away: the distance grows, so the lowest value is the start's distance or the
    # backup set's value at the rollout's end, where the heading component has grown by v dt steps.
    rel = x[:, :2] - task.obstacle_center.numpy()
    away = rel[:, 0] * np.cos(x[:, 2]) + rel[:, 1] * np.sin(x[:, 2])
    heading_away = away > 0
    travelled = task.speed * task.dt * task.BACKUP_STEPS
    expected = np.minimum(np.linalg.norm(rel, axis=1) - task.obstacle_radius, away + travelled) - task.BACKUP_TIGHTENING
    np.testing.assert_allclose(values[heading_away, 2], expected[heading_away], atol=1e-9)


def test_the_straight_backup_certifies_a_car_leaving_the_obstacle_close_by() -> None:
    """(0.25, 0, 0): 5 cm behind the obstacle heading away; both turning circles touch it."""
    task = _task()
    values = task.certifier().certificates(np.array([[0.25, 0.0, 0.0]]))[0]
    assert values[0] < 0 and values[1] < 0
    assert values[2] == pytest.approx(0.05 - task.BACKUP_TIGHTENING, abs=1e-9)


def test_the_choice_keeps_its_backup_within_the_hysteresis_and_switches_beyond_it() -> None:
    task = _task()
    cert = task.certifier()
    assert isinstance(cert, MultiBackupConditions)
    # Alternating 0.1 mm either side of the head-on line: left and right differ by ~1e-4 m.
    states = np.array([[-0.8, 1e-4 * (-1) ** k, 0.0] for k in range(12)])
    for hysteresis, switches in ((cert.hysteresis, 0), (0.0, 11)):
        choice = MultiBackupConditions(cert.members, cert.backup_names, hysteresis)
        picks = [int(choice.select(s[None], (0,))[0]) for s in states]
        assert sum(a != b for a, b in itertools.pairwise(picks)) == switches
    # Far to the right of the line the right turn certifies by more than the hysteresis: the choice moves.
    choice = MultiBackupConditions(cert.members, cert.backup_names, 0.01)
    assert choice.select(np.array([[-0.8, 0.0, 0.0]]), (0,)).tolist() == [0]
    assert choice.select(np.array([[-0.8, -0.2, 0.0]]), (0,)).tolist() == [1]
    # Another key has its own memory; reset_choice forgets.
    assert choice.select(np.array([[-0.8, 1e-4, 0.0]]), (1,)).tolist() == [0]
    choice.reset_choice([0])
    assert choice.chosen(0) is None and choice.chosen(1) == "left"


@pytest.mark.parametrize("distance", [1.0, 0.6, 0.45])
def test_no_chattering_on_a_straight_head_on_approach(distance: float) -> None:
    """Driving straight at the obstacle along the head-on line, where left and right tie: one backup throughout."""
    env = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0"))
    _, info = env.reset(seed=0, options={"initial_state": np.array([-distance, 0.0, 0.0])})
    chosen, states = [], []
    for _ in range(40):
        _, _, term, trunc, info = env.step(np.array([0.0], dtype=np.float32))
        chosen.append(info["cbf_backup"])
        states.append(info["state"])
        if term or trunc:
            break
    switches = sum(a != b for a, b in itertools.pairwise(chosen))
    assert chosen[0] == "left" and switches <= 1, chosen
    assert (_task().constraints(torch.as_tensor(np.array(states))).numpy() >= 0).all()
    env.close()


def test_the_union_stays_certified_under_random_and_adversarial_nominals() -> None:
    """Every state certified by some backup, every nominal: the next state is again certified and safe."""
    task = _task()
    low, high = task.certified_box()
    x = np.random.default_rng(5).uniform(low, high, size=(3000, 3))
    cert = task.certifier()
    x = x[cert.certified(x)][:400]
    env = gym.make("SafeNav/Unicycle-v0")
    flt = BatchSafetyFilter(CBFSafetyFilter(env).filter)
    rng = np.random.default_rng(6)
    keys = np.arange(x.shape[0])
    for step in range(40):
        xt = torch.as_tensor(x)
        if step % 2:
            u_nom = task.adversarial_input(xt).numpy()
        else:
            u_nom = rng.uniform(task.u_low.numpy(), task.u_high.numpy(), size=(x.shape[0], 1))
        u, _ = flt.filter(x, u_nom, keys=keys)
        x = task.step(xt, torch.as_tensor(u)).numpy()
        assert cert.certified(x).all()
        assert (task.constraints(torch.as_tensor(x)).numpy() >= 0).all()
    env.close()


def test_the_vector_wrapper_reports_the_choice_per_env_as_the_single_wrappers_do() -> None:
    n = 4
    venv = VectorCBFSafetyFilter(gym.make_vec("SafeNav/Unicycle-v0", n, vectorization_mode="vector_entry_point"))
    singles = [CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0")) for _ in range(n)]
    venv.reset(seed=11)
    for i, env in enumerate(singles):
        env.reset(seed=11 + i)
    rng = np.random.default_rng(2)
    for _ in range(15):
        actions = rng.uniform(-4, 4, size=(n, 1)).astype(np.float32)
        _, _, _, _, infos = venv.step(actions)
        for i, env in enumerate(singles):
            _, _, _, _, info = env.step(actions[i])
            assert infos["cbf_backup"][i] == info["cbf_backup"]
    venv.close()


def test_a_users_own_list_of_backup_specs_is_filtered_as_their_union() -> None:
    task = _task()
    specs = task.make_backup_specs()
    env = gym.make("SafeNav/Unicycle-v0")
    named = CBFSafetyFilter(env, backup_set=dict(specs), state_dim=3)
    listed = CBFSafetyFilter(env, backup_set=list(specs.values()), state_dim=3)
    one = CBFSafetyFilter(env, backup_set=specs["left"], state_dim=3)
    x, u_nom = np.array([-0.42, -0.02, 0.0]), np.array([4.0])
    assert named.filter.filter(x, u_nom)[1].backup == "right"
    assert listed.filter.filter(x, u_nom)[1].backup == "backup1"
    assert one.filter.filter(x, u_nom)[1].backup is None
    env.close()


def test_bad_backup_sets_are_refused_by_name() -> None:
    task = _task()
    members = [BackupConditions(None, None, s, 3, 1, [-4.0], [4.0]) for s in task.make_backup_specs().values()]
    with pytest.raises(ValueError, match="at least one backup"):
        MultiBackupConditions([])
    with pytest.raises(ValueError, match="backup 1 must be a BackupConditions"):
        MultiBackupConditions([members[0], object()])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="distinct names"):
        MultiBackupConditions(members[:2], ["a", "a"])
    with pytest.raises(ValueError, match="hysteresis"):
        MultiBackupConditions(members[:2], hysteresis=-1.0)
    other = BackupConditions(None, None, task.make_backup_spec(), 3, 1, [-2.0], [2.0])
    with pytest.raises(ValueError, match="same input box"):
        MultiBackupConditions([members[0], other])
    spec = task.make_backup_spec()
    longer = BackupConditions(None, None, type(spec)(**{**spec.__dict__, "steps": 12}), 3, 1, [-4.0], [4.0])
    with pytest.raises(ValueError, match="same m"):
        MultiBackupConditions([members[0], longer])
    with pytest.raises(ValueError, match="backup_hysteresis"):
        SafetyFilterConfig(backup_hysteresis=math.nan)
    env = gym.make("SafeNav/Unicycle-v0")
    with pytest.raises(ValueError, match=r"backup_set\['b'\] must be a BackupSpec"):
        CBFSafetyFilter(env, backup_set={"a": spec, "b": 3}, state_dim=3)  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="holds no BackupSpec"):
        CBFSafetyFilter(env, backup_set=[], state_dim=3)
    with pytest.raises(ValueError, match="unknown backup 'up'"):
        task.make_backup_spec(backup="up")
    env.close()
