"""Fault suite of the envs: hostile but realistic inputs, each a ``ValueError`` (or Gymnasium error) naming the input.

Every case is one a user could type: unphysical perturbation factors, strings and numbers
where a flag belongs, complex or ``None`` actions, malformed reset options. The cases that
held before issue 27 are here too, so none of them regresses. Assertions are on the
exception type and the names in its message, never on the full text.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from safe_nav_envs import nested_perturbations
from safe_nav_envs.ranges import ACTION_NOISE_RANGE, DISTURBANCE_BOUND_RANGE, MISMATCH_FACTOR_RANGE

UNI, QUAD, MULTI = "SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0", "SafeNav/MultiRobot-v0"


def _case(case_id: str, *values: Any) -> Any:
    """One parametrised case, named ``case_id``."""
    return pytest.param(*values, id=case_id)


def _make(env_id: str, **kwargs: Any) -> Callable[[], object]:
    return lambda: gym.make(env_id, **nested_perturbations(kwargs))


def _vec(**kwargs: Any) -> Callable[[], object]:
    return lambda: gym.make_vec(UNI, num_envs=2, **nested_perturbations(kwargs))


#: ``(make, exception, what the message must name)``: every constructor argument a user gets wrong.
BAD_CONSTRUCTION = [
    # Model mismatch: factors bounded to an order of magnitude either way (issue 27, item 5).
    _case(
        "speed-1e12", _make(UNI, model_mismatch={"speed": 1e12}), ValueError, r"model_mismatch\['speed'\].*\[0\.1, 10\]"
    ),
    _case(
        "mass-1e-12", _make(QUAD, model_mismatch={"mass": 1e-12}), ValueError, r"model_mismatch\['mass'\].*\[0\.1, 10\]"
    ),
    _case("inertia-0.05", _make(QUAD, model_mismatch={"inertia": 0.05}), ValueError, r"model_mismatch\['inertia'\]"),
    _case("speed-10.5", _make(UNI, model_mismatch={"speed": 10.5}), ValueError, r"model_mismatch\['speed'\].*10\.5"),
    _case("speed-str", _make(UNI, model_mismatch={"speed": "1.1"}), ValueError, r"model_mismatch\['speed'\].*'1\.1'"),
    _case("speed-nan", _make(UNI, model_mismatch={"speed": math.nan}), ValueError, r"model_mismatch\['speed'\].*nan"),
    _case("speed-0", _make(UNI, model_mismatch={"speed": 0.0}), ValueError, r"model_mismatch\['speed'\].*> 0"),
    _case("speed-bool", _make(UNI, model_mismatch={"speed": True}), ValueError, r"model_mismatch\['speed'\].*True"),
    _case("speed-complex", _make(UNI, model_mismatch={"speed": 1 + 1j}), ValueError, r"model_mismatch\['speed'\]"),
    _case(
        "mismatch-list", _make(UNI, model_mismatch=[("speed", 1.1)]), ValueError, r"model_mismatch must be a mapping"
    ),
    _case(
        "mismatch-unknown",
        _make(UNI, model_mismatch={"mass": 1.1}),
        ValueError,
        r"unknown parameters \['mass'\].*\['speed'\]",
    ),
    _case(
        "mismatch-multirobot",
        _make(MULTI, model_mismatch={"a_max": 1.1}),
        ValueError,
        r"unknown parameters \['a_max'\].*none",
    ),
    # Disturbance: kind, bound in its range, a bound without a disturbance, gust length.
    _case(
        "bound-1e9",
        _make(UNI, disturbance="uniform", disturbance_bound=1e9),
        ValueError,
        r"disturbance_bound.*\[0, 10\]",
    ),
    _case(
        "bound-10.01",
        _make(QUAD, disturbance="gust", disturbance_bound=10.01),
        ValueError,
        r"disturbance_bound.*10\.01",
    ),
    _case(
        "bound-negative",
        _make(UNI, disturbance="uniform", disturbance_bound=-1.0),
        ValueError,
        r"disturbance_bound.*>= 0",
    ),
    _case(
        "bound-str",
        _make(UNI, disturbance="uniform", disturbance_bound="0.1"),
        ValueError,
        r"disturbance_bound.*'0\.1'",
    ),
    _case(
        "bound-inf", _make(UNI, disturbance="gust", disturbance_bound=math.inf), ValueError, r"disturbance_bound.*inf"
    ),
    _case("bound-without-kind", _make(UNI, disturbance_bound=0.5), ValueError, r"disturbance_bound=0\.5 has no effect"),
    _case("kind-unknown", _make(UNI, disturbance="wind"), ValueError, r"disturbance must be one of"),
    _case("kind-none", _make(UNI, disturbance=None), ValueError, r"disturbance must be one of.*None"),
    _case("gust-0", _make(UNI, disturbance="gust", disturbance_bound=0.1, gust_steps=0), ValueError, r"gust_steps"),
    _case("gust-float", _make(UNI, gust_steps=2.5), ValueError, r"gust_steps.*2\.5"),
    _case("gust-bool", _make(UNI, gust_steps=True), ValueError, r"gust_steps.*True"),
    # Noise: the action noise a fraction of the half-range, the observation noise within the box.
    _case("action-noise-2", _make(UNI, action_noise=2.0), ValueError, r"action_noise.*\[0, 1\]"),
    _case("action-noise-1e6", _make(UNI, action_noise=1e6), ValueError, r"action_noise"),
    _case("action-noise-negative", _make(UNI, action_noise=-0.1), ValueError, r"action_noise.*>= 0"),
    _case("action-noise-none", _make(UNI, action_noise=None), ValueError, r"action_noise.*None"),
    _case("obs-noise-20", _make(UNI, observation_noise=20.0), ValueError, r"observation_noise.*half-width of 'x'"),
    _case(
        "obs-noise-theta",
        _make(UNI, observation_noise=(0.01, 0.01, 4.0)),
        ValueError,
        r"observation_noise\[2\].*'theta'",
    ),
    _case(
        "obs-noise-length",
        _make(UNI, observation_noise=(0.1, 0.1)),
        ValueError,
        r"observation_noise.*one per state coordinate",
    ),
    _case("obs-noise-str", _make(UNI, observation_noise="0.1"), ValueError, r"observation_noise"),
    _case(
        "obs-noise-inf", _make(UNI, observation_noise=(0.1, 0.1, math.inf)), ValueError, r"observation_noise\[2\].*inf"
    ),
    # Flags are booleans; the penalty a number.
    _case("terminate-no", _make(UNI, terminate_on_collision="no"), ValueError, r"terminate_on_collision.*'no'"),
    _case("terminate-False-str", _make(QUAD, terminate_on_collision="False"), ValueError, r"terminate_on_collision"),
    _case("terminate-0", _make(UNI, terminate_on_collision=0), ValueError, r"terminate_on_collision.*0"),
    _case("terminate-none", _make(MULTI, terminate_on_collision=None), ValueError, r"terminate_on_collision.*None"),
    _case("penalty-str", _make(UNI, collision_penalty="10"), ValueError, r"collision_penalty.*'10'"),
    _case("penalty-bool", _make(UNI, collision_penalty=True), ValueError, r"collision_penalty.*True"),
    _case("penalty-negative", _make(UNI, collision_penalty=-1.0), ValueError, r"collision_penalty.*>= 0"),
    _case("penalty-nan", _make(UNI, collision_penalty=math.nan), ValueError, r"collision_penalty.*nan"),
    # The tasks' own arguments (held before issue 27).
    _case("speed-negative", _make(UNI, speed=-1.0), ValueError, r"speed"),
    _case("dt-0", _make(UNI, dt=0.0), ValueError, r"dt"),
    _case("u_max-nan", _make(UNI, u_max=math.nan), ValueError, r"u_max"),
    _case("goal-nan", _make(UNI, goal=(math.nan, 0.0)), ValueError, r"goal must be finite"),
    # Strings, complex numbers and bools where a number belongs (issue 27, item 5).
    _case("dt-str", _make(UNI, dt="0.05"), ValueError, r"dt must be a real number.*'0\.05'"),
    _case("dt-bool", _make(UNI, dt=True), ValueError, r"dt must be a real number.*True"),
    _case("mass-complex", _make(QUAD, mass=1 + 0j), ValueError, r"mass must be a real number"),
    _case("goal-str", _make(UNI, goal="ab"), ValueError, r"goal must be real numbers.*'ab'"),
    _case("goal-complex", _make(UNI, goal=[1j, 0.0]), ValueError, r"goal must be real numbers.*complex"),
    _case("goal-bool", _make(UNI, goal=[True, False]), ValueError, r"goal must be real numbers.*bool"),
    _case("room-str", _make(QUAD, room=("a", "b", "c", "d")), ValueError, r"room must be real numbers"),
    _case("goal-in-obstacle", _make(UNI, goal=(0.0, 0.0)), ValueError, r"goal.*inside the obstacle"),
    _case("alpha-negative", _make(UNI, barrier_alpha=-1.0), ValueError, r"barrier_alpha\[0\]"),
    _case("form-unknown", _make(UNI, barrier_form="foo"), ValueError, r"barrier_form must be one of"),
    _case("robots-0", _make(MULTI, n_robots=0), ValueError, r"n_robots"),
    _case("robots-float", _make(MULTI, n_robots=2.5), ValueError, r"n_robots"),
    _case("robots-bool", _make(MULTI, n_robots=True), ValueError, r"n_robots"),
    # The vector env's own arguments, and the single env's errors through it.
    _case("vec-mode", _vec(autoreset_mode="later"), ValueError, r"autoreset_mode"),
    _case("vec-num-envs-0", lambda: gym.make_vec(UNI, num_envs=0), ValueError, r"num_envs"),
    _case("vec-human", _vec(render_mode="human"), ValueError, r"HumanRendering"),
    _case("vec-mismatch", _vec(model_mismatch={"speed": 50.0}), ValueError, r"model_mismatch\['speed'\]"),
    _case("vec-terminate", _vec(terminate_on_collision="yes"), ValueError, r"terminate_on_collision"),
]


@pytest.mark.parametrize(("make", "error", "names"), BAD_CONSTRUCTION)
def test_bad_construction_is_refused_by_name(make: Callable[[], object], error: type, names: str) -> None:
    with pytest.raises(error, match=names):
        make()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"model_mismatch": {"speed": MISMATCH_FACTOR_RANGE[0]}},
        {"model_mismatch": {"speed": MISMATCH_FACTOR_RANGE[1]}},
        {"disturbance": "gust", "disturbance_bound": 0.5},
        {"action_noise": ACTION_NOISE_RANGE[1]},
        {"observation_noise": (10.0, 10.0, math.pi)},  # the box's half-widths
        {"terminate_on_collision": np.bool_(False)},
        {"collision_penalty": 0},
    ],
    ids=[
        "mismatch-low",
        "mismatch-high",
        "bound-survivable",
        "action-noise-high",
        "obs-noise-box",
        "np-bool",
        "penalty-int",
    ],
)
def test_the_ends_of_every_range_are_accepted_and_step_finite(kwargs: dict[str, Any]) -> None:
    env = gym.make(UNI, **nested_perturbations(kwargs))
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, reward, *_, info = env.step(env.action_space.high)
        assert np.all(np.isfinite(obs)) and math.isfinite(float(reward)) and math.isfinite(info["safety_margin"])


@pytest.mark.parametrize("env_id", [UNI, QUAD])
def test_a_disturbance_no_start_survives_is_refused_not_a_hang(env_id: str) -> None:
    """Inside the documented range, but stronger than the vehicle: no start is certified, so reset would spin."""
    with pytest.raises(ValueError, match=r"disturbance_bound=10: none of \d+ candidate starts"):
        gym.make(env_id, perturbations={"disturbance": "gust", "disturbance_bound": DISTURBANCE_BOUND_RANGE[1]})


def _stepped(env_id: str, action: Any, **kwargs: Any) -> Callable[[], object]:
    def run() -> object:
        env = gym.make(env_id, **nested_perturbations(kwargs))
        env.reset(seed=0)
        return env.step(action)

    return run


def _vec_stepped(action: Any) -> Callable[[], object]:
    def run() -> object:
        env = gym.make_vec(UNI, num_envs=2)
        env.reset(seed=0)
        return env.step(action)

    return run


#: Actions no controller should send: each refused with what it was, never silently converted.
BAD_ACTIONS = [
    _case("complex-list", _stepped(UNI, [1 + 2j]), r"action must be real.*complex"),
    _case("complex-array", _stepped(UNI, np.array([1 + 0j])), r"action must be real.*complex"),
    _case("none", _stepped(UNI, None), r"action must be real.*got None"),
    _case("string", _stepped(UNI, "1"), r"action must be real.*strings"),
    _case("string-list", _stepped(UNI, ["a"]), r"action must be real.*strings"),
    _case("bool", _stepped(UNI, [True]), r"action must be real.*booleans"),
    _case("dict", _stepped(UNI, {"u": 1.0}), r"action must be real.*objects"),
    _case("none-list", _stepped(UNI, [None]), r"action must be real.*objects"),
    _case("nan", _stepped(UNI, [math.nan]), r"action must be finite"),
    _case("inf", _stepped(UNI, [math.inf]), r"action must be finite"),
    _case("extra-axis", _stepped(UNI, [[1.0]]), r"action must have shape \(1,\)"),
    _case("too-short", _stepped(QUAD, [1.0]), r"action must have shape \(2,\)"),
    _case("too-long", _stepped(QUAD, [1.0, 2.0, 3.0]), r"action must have shape \(2,\)"),
    _case("complex-perturbed", _stepped(UNI, [1 + 2j], model_mismatch={"speed": 1.1}), r"complex"),
    _case("vec-complex", _vec_stepped(np.array([[1j], [0.0]])), r"action must be real.*complex"),
    _case("vec-none", _vec_stepped(None), r"action must be real.*got None"),
    _case("vec-nan-row", _vec_stepped(np.array([[0.0], [math.nan]])), r"envs \[1\]"),
    _case("vec-shape", _vec_stepped(np.zeros((3, 1))), r"shape \(2, 1\)"),
]


@pytest.mark.parametrize(("step", "names"), BAD_ACTIONS)
def test_bad_actions_are_refused_by_name(step: Callable[[], object], names: str) -> None:
    with pytest.raises(ValueError, match=names):
        step()


@pytest.mark.parametrize(
    "action",
    [[1], np.array([0.5], dtype=np.float32), np.float64(0.5), 0.5, [1e308]],
    ids=["int-list", "float32", "np-scalar", "scalar", "huge-clipped"],
)
def test_real_actions_of_any_numeric_type_still_step(action: Any) -> None:
    env = gym.make(UNI)
    env.reset(seed=0)
    obs, *_, info = env.step(action)
    assert np.all(np.isfinite(obs)) and info["action_clipped"] == (np.max(np.abs(action)) > 4.0)


@pytest.mark.parametrize(
    ("options", "error", "names"),
    [
        ({"foo": 1}, ValueError, r"unknown reset options \['foo'\]"),
        ({"initial_state": [math.nan, 0.0, 0.0]}, ValueError, r"initial_state must be finite"),
        ({"initial_state": None}, ValueError, r"initial_state must be real numbers.*None"),
        ({"initial_state": np.array([0.5, 0.0, 1j])}, ValueError, r"initial_state must be real numbers.*complex"),
        ({"initial_state": ["0.5", "0", "0"]}, ValueError, r"initial_state must be real numbers"),
        ({"initial_state": [50.0, 0.0, 0.0]}, ValueError, r"initial_state.*outside the observation space"),
        ({"goal": (0.05, 0.0)}, ValueError, r"goal.*inside the obstacle"),
    ],
    ids=["unknown", "start-nan", "start-none", "start-complex", "start-str", "start-outside", "goal-in-obstacle"],
)
def test_bad_reset_options_are_refused_by_name(options: dict[str, Any], error: type, names: str) -> None:
    env = gym.make(UNI)
    with pytest.raises(error, match=names):
        env.reset(seed=0, options=options)


def test_a_negative_reset_seed_is_gymnasiums_error() -> None:
    with pytest.raises(gym.error.Error, match="Seed must be greater or equal to zero"):
        gym.make(UNI).reset(seed=-1)


@pytest.mark.parametrize(
    ("mask", "error", "names"),
    [
        ([True, False], TypeError, r"reset_mask.*numpy array"),
        (np.zeros(2, dtype=bool), ValueError, r"reset_mask.*at least one True"),
        (np.ones(3, dtype=bool), ValueError, r"reset_mask.*shape"),
        (np.array([1, 0]), TypeError, r"reset_mask.*dtype"),
    ],
    ids=["list", "none-set", "shape", "int-dtype"],
)
def test_bad_reset_masks_are_refused_by_name(mask: Any, error: type, names: str) -> None:
    env = gym.make_vec(UNI, num_envs=2, autoreset_mode=AutoresetMode.DISABLED)
    env.reset(seed=0)
    with pytest.raises(error, match=names):
        env.reset(options={"reset_mask": mask})


@pytest.mark.parametrize("mode", list(AutoresetMode), ids=lambda m: m.value)
def test_a_reset_mask_is_honoured_in_every_autoreset_mode(mode: AutoresetMode) -> None:
    """Not refused outside ``DISABLED`` (``SyncVectorEnv`` takes it in every mode), not ignored either.

    The masked env restarts from its seeded start, the other keeps its state.
    """
    env = gym.make_vec(UNI, num_envs=2, autoreset_mode=mode)
    start, _ = env.reset(seed=0)
    for _ in range(3):
        moved, *_ = env.step(np.zeros((2, 1)))
    obs, infos = env.reset(seed=0, options={"reset_mask": np.array([True, False])})
    np.testing.assert_array_equal(obs[0], start[0])
    np.testing.assert_array_equal(obs[1], moved[1])
    assert infos["_state"].tolist() == [True, False]
