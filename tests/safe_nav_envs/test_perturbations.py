"""The perturbation options: disturbance, model mismatch, action and observation noise (off: nothing moves)."""

from __future__ import annotations

import itertools
import math
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from safe_nav_envs import MultiRobotEnv, QuadrotorRoomEnv, QuadrotorRoomTask, SafeNavEnv, UnicycleEnv, UnicycleTask
from safe_nav_envs.envs.perturbations import Perturbations, nested_perturbations

torch.set_num_threads(1)

ENVS = {
    "SafeNav/Unicycle-v0": UnicycleEnv,
    "SafeNav/QuadrotorRoom-v0": QuadrotorRoomEnv,
    "SafeNav/MultiRobot-v0": MultiRobotEnv,
}
OFF = {
    "disturbance": "none",
    "disturbance_bound": 0.0,
    "gust_steps": 10,
    "model_mismatch": None,
    "action_noise": 0.0,
    "observation_noise": 0.0,
}
NEW_KEYS = {"true_state", "applied_action", "disturbance"}
#: Env kwargs that put some env starts near a hazard: the multi-robot task's registered starts rest far from
#: every robot and wall, so a disturbance of the tested size leaves them all robustly certified.
NEAR_HAZARD: dict[str, dict[str, Any]] = {"SafeNav/MultiRobot-v0": {"arena_half_width": 1.2}}
#: Env kwargs of every env built here: the multi-robot task with two robots (the options are task-generic,
#: and its robust start certificate costs seconds to build per env at the registered four).
SMALL: dict[str, dict[str, Any]] = {"SafeNav/MultiRobot-v0": {"n_robots": 2}}


def _make(env_id: str, **kwargs: Any) -> SafeNavEnv:
    """The raw env (no TimeLimit), never terminating, so that long rollouts see every step."""
    return ENVS[env_id](terminate_on_collision=False, **nested_perturbations({**SMALL.get(env_id, {}), **kwargs}))


def _rollout(env: SafeNavEnv, seed: int, steps: int = 20, episodes: int = 2) -> list[tuple[Any, ...]]:
    """Seeded reset, then further resets without a seed; random in-box actions of a fixed generator."""
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    out: list[tuple[Any, ...]] = []
    for episode in range(episodes):
        out.append(env.reset(seed=seed if episode == 0 else None))
        for _ in range(steps):
            out.append(env.step(rng.uniform(low, high).astype(np.float32)))
    return out


def _flat(out: list[tuple[Any, ...]], key: str) -> np.ndarray:
    return np.stack([r[-1][key] for r in out if key in r[-1]])


# --- off: nothing moves ---------------------------------------------------------------------------------------
def test_off_is_bitwise_unchanged(env_id: str) -> None:
    zeros = [0.0] * _make(env_id).task.nx
    default, explicit = _make(env_id), _make(env_id, **{**OFF, "model_mismatch": {}, "observation_noise": zeros})
    assert not default.perturbations.active and not explicit.perturbations.active
    assert default._plant is default.task and default._noise is None
    a, b = _rollout(default, 5), _rollout(explicit, 5)
    for x, y in zip(a, b, strict=True):
        assert set(x[-1]) == set(y[-1]) and not NEW_KEYS & set(x[-1])
        for u, v in zip(x, y, strict=True):
            if isinstance(u, dict):
                assert all(np.array_equal(u[k], v[k]) for k in u)
            else:
                assert np.array_equal(u, v)
    # The unperturbed step is the task's Euler step of the clipped input.
    env = _make(env_id)
    _, info = env.reset(seed=1)
    u = env.action_space.high * 2
    x_next = env.step(u)[4]["state"]
    task = env.task
    expected = task.wrap_angles(
        task.step(torch.as_tensor(info["state"]), task.clip_action(torch.as_tensor(u, dtype=torch.float64)))
    )
    np.testing.assert_array_equal(x_next, expected.numpy())


@pytest.mark.parametrize("name", ["mismatch", "action_noise", "observation_noise"])
def test_starts_and_np_random_unchanged_with_options_on(env_id: str, perturbations: dict, name: str) -> None:
    off, on = _make(env_id), _make(env_id, **perturbations[name])
    assert on.perturbations.active
    for seed in (3, None, None, 4, None):  # a seeded reset, then later resets draw on
        _, i_off = off.reset(seed=seed)
        _, i_on = on.reset(seed=seed)
        np.testing.assert_array_equal(i_on["true_state"], i_off["state"])
        assert on.np_random.bit_generator.state == off.np_random.bit_generator.state
        for _ in range(3):  # steps draw nothing from np_random
            on.step(on.action_space.sample())
        assert on.np_random.bit_generator.state == off.np_random.bit_generator.state


@pytest.mark.parametrize("name", ["gust"])  # the cut reads disturbance_bound only, whatever the model
def test_a_disturbance_cuts_the_starts_to_its_robust_certificate(env_id: str, perturbations: dict, name: str) -> None:
    """With a disturbance the starts are those the robust filter certifies at the env's bound (and only those)."""
    near = NEAR_HAZARD.get(env_id, {})
    off, on = _make(env_id, **near), _make(env_id, **near, **perturbations[name])
    bound = on.perturbations.disturbance_bound
    assert on.task.start_disturbance_bound == bound > 0 and off.task.start_disturbance_bound == 0.0
    starts_on = np.stack([on.reset(seed=s)[1]["true_state"] for s in range(12)])
    starts_off = np.stack([off.reset(seed=s)[1]["state"] for s in range(12)])
    x_on, x_off = torch.as_tensor(starts_on), torch.as_tensor(starts_off)
    assert bool(on.task.start_certified(x_on).all()) and bool(on.task.certified(x_on).all())
    # Nominally certified starts the disturbance could push out of safety are redrawn; the rest are kept.
    robust_off = on.task.start_certified(x_off).numpy()
    assert not robust_off.all()
    np.testing.assert_array_equal(starts_on[robust_off], starts_off[robust_off])
    again = np.stack([_make(env_id, **near, **perturbations[name]).reset(seed=s)[1]["true_state"] for s in range(12)])
    np.testing.assert_array_equal(again, starts_on)  # same seed, same start


# --- randomness -----------------------------------------------------------------------------------------------
def test_same_seed_same_sequence_different_seed_different(env_id: str, perturbations: dict) -> None:
    kwargs = {**perturbations["all"], "disturbance": "uniform"}
    keys = ("state", "true_state", "applied_action", "disturbance")
    a, b, c = (_rollout(_make(env_id, **kwargs), seed) for seed in (11, 11, 12))
    for key in keys:
        np.testing.assert_array_equal(_flat(a, key), _flat(b, key))
    for key in ("applied_action", "disturbance"):
        assert not np.array_equal(_flat(a, key), _flat(c, key)), key
    # Episode 2 (a reset without a seed) draws new noise, not episode 1's again.
    d = _flat(a, "disturbance")
    assert not np.array_equal(d[:20], d[20:])


def test_each_source_draws_from_its_own_stream(env_id: str, perturbations: dict) -> None:
    """The gusts are the same with and without action and observation noise (paired scenarios)."""
    gust = perturbations["gust"]
    alone = _flat(_rollout(_make(env_id, **gust), 2), "disturbance")
    mixed = _flat(_rollout(_make(env_id, **gust, action_noise=0.3, observation_noise=0.05), 2), "disturbance")
    np.testing.assert_array_equal(alone, mixed)


def _measured_disturbance(env: SafeNavEnv, out: list[tuple[Any, ...]]) -> np.ndarray:
    """``d`` per step, measured: the state difference to the noise-free step of the applied input, / dt."""
    task = env.task
    dims = list(task.disturbance_dims)
    measured = []
    prev = None
    for r in out:
        info = r[-1]
        if len(r) == 5:
            clean = task.wrap_angles(task.step(torch.as_tensor(prev), torch.as_tensor(info["applied_action"])))
            diff = info["true_state"] - clean.numpy()
            others = np.delete(diff, dims)
            assert np.all(np.abs(others) < 1e-12)  # nothing but the disturbed rates moved
            measured.append(diff[dims] / task.dt)
        prev = info["true_state"]
    return np.stack(measured)


def test_uniform_disturbance_within_the_bound(env_id: str) -> None:
    bound = 0.4
    env = _make(env_id, disturbance="uniform", disturbance_bound=bound)
    out = _rollout(env, 0, steps=100, episodes=2)
    d = _measured_disturbance(env, out)
    np.testing.assert_allclose(d, _flat(out, "disturbance"), rtol=0, atol=1e-9)
    norms = np.linalg.norm(d, axis=1)
    assert np.all(norms <= bound + 1e-9)
    # Uniform in the ball of dimension nd: P(||d|| <= bound 2^(-1/nd)) = 1/2 (the disc: 1/sqrt(2) of the bound),
    # a coordinate's std bound / sqrt(nd + 2); and not the same direction every time.
    nd = d.shape[1]
    assert 0.35 < np.mean(norms <= bound * 0.5 ** (1 / nd)) < 0.65
    assert np.std(d[:, 0]) > 0.5 * bound / math.sqrt(nd + 2)
    assert not np.allclose(d[64:100], d[:36])  # a new block of draws after NoiseStreams.BLOCK steps


@pytest.mark.parametrize(("hold", "steps"), [(4, 22), (7, 140)])  # the second across blocks of draws
def test_gust_at_the_bound_held_for_gust_steps(env_id: str, hold: int, steps: int) -> None:
    bound = 0.3
    env = _make(env_id, disturbance="gust", disturbance_bound=bound, gust_steps=hold)
    out = _rollout(env, 1, steps=steps, episodes=2)
    d = _measured_disturbance(env, out)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), bound, rtol=0, atol=1e-9)
    reported = _flat(out, "disturbance")
    for episode in reported.reshape(2, steps, -1):  # each episode's first gust starts at its first step
        blocks = [episode[k : k + hold] for k in range(0, steps, hold)]
        for block in blocks:
            assert np.all(block == block[0])
        firsts = [block[0] for block in blocks]
        assert all(not np.array_equal(p, q) for p, q in itertools.pairwise(firsts))


# --- model mismatch -------------------------------------------------------------------------------------------
def _true_model(env_id: str, factors: dict[str, float]) -> Any:
    if env_id == "SafeNav/Unicycle-v0":
        return UnicycleTask(speed=1.0 * factors["speed"])
    return QuadrotorRoomTask(mass=1.0 * factors["mass"], inertia=0.1 * factors["inertia"], thrust_max=2 * 9.81)


def test_mismatch_steps_the_true_model_and_keeps_the_nominal_task(env_id: str, perturbations: dict) -> None:
    factors = perturbations["mismatch"]["model_mismatch"]
    env = _make(env_id, model_mismatch=factors)
    nominal = _make(env_id).task
    for name in factors:
        assert getattr(env.unwrapped.task, name) == getattr(nominal, name)
        assert getattr(env._plant, name) == pytest.approx(getattr(nominal, name) * factors[name], rel=1e-15)
    true = _true_model(env_id, factors)
    np.testing.assert_array_equal(env._plant.u_high.numpy(), env.task.u_high.numpy())  # the actuators are nominal
    out = _rollout(env, 4, steps=15, episodes=1)
    prev = out[0][1]["true_state"]
    for r in out[1:]:
        info = r[-1]
        x, u = torch.as_tensor(prev), torch.as_tensor(info["applied_action"])
        expected = true.wrap_angles(true.step(x, u)).numpy()
        np.testing.assert_allclose(info["true_state"], expected, rtol=0, atol=1e-12)
        assert not np.allclose(info["true_state"], env.task.wrap_angles(env.task.step(x, u)).numpy(), atol=1e-9)
        # Reported on the true state with the nominal task's functions (which do not depend on the factors).
        x_next = torch.as_tensor(info["true_state"])
        assert info["safety_margin"] == float(true.safety(x_next)) == float(env.task.safety(x_next))
        assert info["step_cost"] == float(env.task.running_cost(x, u)) * env.task.dt
        assert r[1] == -info["step_cost"] - (10.0 if info["unsafe"] else 0.0)
        prev = info["true_state"]


# --- action noise ---------------------------------------------------------------------------------------------
def test_action_noise_clipped_to_the_box_and_applied(env_id: str) -> None:
    env = _make(env_id, action_noise=0.5)
    env.reset(seed=0)
    low, high = env.task.u_low.numpy(), env.task.u_high.numpy()
    out_of_box = []
    for k in range(200):
        x = env._state.copy()
        u = env.action_space.high * 3 if k % 2 else (low + high) / 2  # out of the box, or the centre
        _, _, _, _, info = env.step(u.astype(np.float32))
        a = info["applied_action"]
        assert np.all((a >= low) & (a <= high))
        assert info["action_clipped"] is bool(k % 2)  # the flag is the commanded action's
        expected = env.task.wrap_angles(env.task.step(torch.as_tensor(x), torch.as_tensor(a))).numpy()
        np.testing.assert_array_equal(info["state"], expected)
        if k % 2:
            out_of_box.append(a)
        env._state = env.task.validate_state(x)  # stay in one state
    # Noise on the clipped command: at the bound half of the time, below it otherwise (not always at it).
    at_bound = np.mean(np.asarray(out_of_box) == high, axis=0)
    assert np.all((at_bound > 0.3) & (at_bound < 0.7)), at_bound
    small = _make(env_id, action_noise=0.05)  # rarely clipped: the spread is the documented std
    small.reset(seed=1)
    centre = ((low + high) / 2).astype(np.float32)
    draws = []
    for _ in range(400):
        x = small._state.copy()
        draws.append(small.step(centre)[4]["applied_action"] - centre)
        small._state = x
    np.testing.assert_allclose(np.std(draws, axis=0), 0.05 * (high - low) / 2, rtol=0.15)


# --- observation noise ----------------------------------------------------------------------------------------
def test_observation_noise_in_obs_and_state_not_in_true_state_or_flags(env_id: str) -> None:
    env = _make(env_id, observation_noise=0.05)
    task = env.task
    obs, info = env.reset(seed=2)
    out = [(obs, info)] + [(r[0], r[4]) for r in (env.step(env.action_space.sample()) for _ in range(30))]
    for obs, info in out:
        assert np.array_equal(obs, info["state"].astype(np.float32))
        assert not np.allclose(info["state"], info["true_state"], atol=1e-6)
        x = torch.as_tensor(info["true_state"])
        assert info["safety_margin"] == float(task.safety(x))
        assert info["unsafe"] is (float(task.safety(x)) <= 0)
        assert info["distance_to_goal"] == float(task.distance_to_goal(x))
        theta = info["state"][list(task.angle_indices)]
        assert np.all((theta >= -math.pi) & (theta < math.pi))
        assert env.observation_space.contains(obs)
    np.testing.assert_array_equal(env._trajectory[-1], out[-1][1]["true_state"])  # render the true path
    # One std per coordinate: only the noisy coordinates move.
    stds = [0.0] * task.nx
    stds[1] = 0.1
    env = _make(env_id, observation_noise=stds)
    _, info = env.reset(seed=3)
    diff = info["state"] - info["true_state"]
    assert diff[1] != 0 and np.all(np.delete(diff, 1) == 0)


def test_safety_filter_reads_the_noisy_state() -> None:
    from wrappers import CBFSafetyFilter

    env = CBFSafetyFilter(UnicycleEnv(perturbations={"observation_noise": 0.01}))
    _, info = env.reset(seed=0)
    np.testing.assert_array_equal(env._state, info["state"])
    assert not np.array_equal(env._state, info["true_state"])


# --- validation -----------------------------------------------------------------------------------------------
BAD = [
    ({"disturbance": "wind"}, "disturbance must be one of 'none', 'uniform', 'gust', got 'wind'"),
    ({"disturbance": "uniform", "disturbance_bound": -0.1}, r"disturbance_bound must be finite and >= 0"),
    ({"disturbance": "gust", "disturbance_bound": math.nan}, r"disturbance_bound must be finite and >= 0"),
    ({"disturbance": "gust", "disturbance_bound": "0.1"}, r"disturbance_bound must be a float >= 0"),
    ({"disturbance_bound": 0.5}, r"disturbance_bound=0.5 has no effect with disturbance='none'"),
    ({"disturbance": "gust", "disturbance_bound": 0.1, "gust_steps": 0}, r"gust_steps must be an int >= 1, got 0"),
    ({"gust_steps": 2.5}, r"gust_steps must be an int >= 1, got 2.5"),
    ({"gust_steps": True}, r"gust_steps must be an int >= 1, got True"),
    ({"model_mismatch": {"wingspan": 1.1}}, r"unknown parameters \['wingspan'\] for \w+Task; allowed: (\[|none)"),
    ({"model_mismatch": [1.1]}, r"model_mismatch must be a mapping parameter -> factor or None"),
    ({"action_noise": -1.0}, r"action_noise must be finite and >= 0, got -1.0"),
    ({"action_noise": math.inf}, r"action_noise must be finite and >= 0, got inf"),
    ({"action_noise": None}, r"action_noise must be a float >= 0, got None"),
    ({"observation_noise": -0.1}, r"observation_noise must be finite and >= 0"),
    ({"observation_noise": [0.1, 0.1]}, r"observation_noise must be a float >= 0 or one per state coordinate"),
]


@pytest.mark.parametrize(("kwargs", "message"), BAD, ids=[str(k) for k, _ in BAD])
def test_bad_options_raise_clear_errors(env_id: str, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        gym.make(env_id, perturbations=kwargs)


@pytest.mark.parametrize(
    ("cls", "factors", "message"),
    [
        (UnicycleEnv, {"mass": 1.2}, r"unknown parameters \['mass'\] for UnicycleTask; allowed: \['speed'\]"),
        (QuadrotorRoomEnv, {"speed": 1.2}, r"allowed: \['mass', 'inertia'\]"),
        (UnicycleEnv, {"speed": 0.0}, r"model_mismatch\['speed'\] must be finite and > 0, got 0.0"),
        (UnicycleEnv, {"speed": math.inf}, r"model_mismatch\['speed'\] must be finite and > 0, got inf"),
        (QuadrotorRoomEnv, {"mass": "2"}, r"model_mismatch\['mass'\] must be a finite number > 0, got '2'"),
    ],
)
def test_bad_mismatch_names_the_allowed_parameters(cls: type, factors: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        cls(perturbations={"model_mismatch": factors})


def test_bad_observation_noise_entry_and_a_task_without_disturbance_dims() -> None:
    with pytest.raises(ValueError, match=r"observation_noise\[1\] must be finite and >= 0, got -0.1"):
        UnicycleEnv(perturbations={"observation_noise": [0.1, -0.1, 0.0]})
    task = UnicycleTask()
    task.disturbance_dims = ()
    with pytest.raises(ValueError, match="UnicycleTask declares no disturbance_dims"):
        Perturbations.validated(task, "uniform", 0.1)
    with pytest.raises(ValueError, match="gust_steps"):  # the vector env: the single env's errors
        gym.make_vec(
            "SafeNav/Unicycle-v0", num_envs=2, vectorization_mode="vector_entry_point", perturbations={"gust_steps": -1}
        )


# --- Gymnasium's checker ----------------------------------------------------------------------------------------
def test_check_env_with_every_option_on(env_id: str, perturbations: dict) -> None:
    env = gym.make(env_id, **nested_perturbations({**SMALL.get(env_id, {}), **perturbations["all"]})).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        check_env(env)


def test_one_perturbations_argument_as_a_mapping_or_a_perturbations() -> None:
    """``perturbations=`` a mapping and the same options as a ``Perturbations`` give the same env."""
    options = {"disturbance": "gust", "disturbance_bound": 0.1, "gust_steps": 4, "action_noise": 0.05}
    by_mapping = UnicycleEnv(perturbations=options)
    by_object = UnicycleEnv(perturbations=by_mapping.perturbations)
    assert by_object.perturbations == by_mapping.perturbations
    assert by_mapping.perturbations.gust_steps == 4 and by_mapping.perturbations.action_noise == 0.05
    for key in ("true_state", "disturbance", "applied_action"):
        assert np.array_equal(_flat(_rollout(by_mapping, 3), key), _flat(_rollout(by_object, 3), key))
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['disturbanc'\]; the options are disturbance"):
        UnicycleEnv(perturbations={"disturbanc": "gust"})
    with pytest.raises(ValueError, match="perturbations must be None, a mapping"):
        UnicycleEnv(perturbations=0.1)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="unexpected keyword argument 'wind'"):
        UnicycleEnv(wind=0.1)


def test_the_separate_perturbation_keywords_still_work_with_a_warning() -> None:
    """The six options as env keywords (before ``perturbations``): the same env, a DeprecationWarning."""
    with pytest.warns(DeprecationWarning, match=r"pass perturbations=\{'disturbance': 'gust'"):
        old = gym.make("SafeNav/Unicycle-v0", disturbance="gust", disturbance_bound=0.1)
    new = gym.make("SafeNav/Unicycle-v0", perturbations={"disturbance": "gust", "disturbance_bound": 0.1})
    assert old.unwrapped.perturbations == new.unwrapped.perturbations  # type: ignore[attr-defined]
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="action_noise given both"):
        UnicycleEnv(perturbations={"action_noise": 0.1}, action_noise=0.2)


def test_env_options_nest_into_the_one_perturbations_mapping() -> None:
    from safe_nav_envs import with_env_option

    flat = {"speed": 1.2, "disturbance": "gust", "disturbance_bound": 0.1}
    assert nested_perturbations(flat) == {
        "speed": 1.2,
        "perturbations": {"disturbance": "gust", "disturbance_bound": 0.1},
    }
    nested = nested_perturbations(flat)
    assert with_env_option(nested, "disturbance_bound", 0.2)["perturbations"]["disturbance_bound"] == 0.2
    assert with_env_option(nested, "speed", 0.9)["speed"] == 0.9 and nested["speed"] == 1.2  # a copy
