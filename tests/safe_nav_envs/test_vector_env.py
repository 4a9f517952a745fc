"""The vector env: Gymnasium's vector API, and env ``i`` seeded ``s + i`` equal to a single env seeded ``s + i``.

There is no official ``check_env`` for vector envs in Gymnasium 1.4; the checks below
are the ones of ``gymnasium.utils.env_checker`` that apply (spaces, dtypes, reset and
step return types, observations in the space, determinism under a seed), plus the
vector semantics (autoreset modes, info masks) checked against ``SyncVectorEnv`` of
``gym.make`` single envs.
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import safe_nav_envs
from safe_nav_envs import MultiRobotTask, QuadrotorRoomTask, SafeNavVectorEnv, UnicycleEnv, nested_perturbations
from safe_nav_envs.envs.starts import StartStreams

torch.set_num_threads(1)  # small batches: extra threads only contend on a shared machine

STEP_KEYS = [
    *("state", "unsafe", "cost", "safety_margin", "distance_to_goal", "action_clipped"),
    *("out_of_bounds", "step_cost"),
]
RESET_KEYS = STEP_KEYS[:6]
#: Env kwargs under which random inputs hit the failure set within a short episode: from rest in the
#: registered arena the multi-robot task's robots do not reach each other or a wall in 12 steps.
CROWDED: dict[str, dict[str, Any]] = {"SafeNav/MultiRobot-v0": {"arena_half_width": 1.16}}
#: Env kwargs of the perturbation tests: the multi-robot task with two robots (the options are task-generic,
#: and its robust start certificate costs seconds to build per env at the registered four).
SMALL: dict[str, dict[str, Any]] = {"SafeNav/MultiRobot-v0": {"n_robots": 2}}


def _vec(env_id: str, n: int, **kwargs: Any) -> SafeNavVectorEnv:
    env = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **nested_perturbations(kwargs))
    assert isinstance(env, SafeNavVectorEnv)
    return env


def _actions(env: gym.vector.VectorEnv, rng: np.random.Generator) -> np.ndarray:
    """Random actions, some outside the box (so clipping is exercised)."""
    low, high = env.single_action_space.low, env.single_action_space.high
    span = high - low
    return rng.uniform(low - 0.2 * span, high + 0.2 * span, size=(env.num_envs, low.size)).astype(np.float32)


def assert_same(a: Any, b: Any, path: str = "") -> None:
    """Equal structure, keys, dtypes and shapes; floats to 1e-12 (bitwise here), everything else exactly."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (path, sorted(set(a) ^ set(b)))
        for key in a:
            assert_same(a[key], b[key], f"{path}/{key}")
    elif isinstance(a, tuple | list) or (isinstance(a, np.ndarray) and a.dtype == object):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    elif a is None:
        assert b is None, path
    else:
        x, y = np.asarray(a), np.asarray(b)
        assert (x.dtype, x.shape) == (y.dtype, y.shape), (path, x.dtype, y.dtype, x.shape, y.shape)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-12, err_msg=path)
        else:
            np.testing.assert_array_equal(x, y, err_msg=path)


# --- spaces, types, the checker-style checks --------------------------------------------------------------------
def test_spaces_dtypes_and_return_types(env_id: str) -> None:
    n = 3
    env = _vec(env_id, n)
    single = gym.make(env_id)
    nx, nu = single.observation_space.shape[0], single.action_space.shape[0]
    assert env.single_observation_space == single.observation_space
    assert env.single_action_space == single.action_space
    assert isinstance(env.observation_space, spaces.Box) and env.observation_space.shape == (n, nx)
    assert isinstance(env.action_space, spaces.Box) and env.action_space.shape == (n, nu)
    assert env.observation_space.dtype == env.action_space.dtype == np.float32
    assert env.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert env.unwrapped.task is env.task and env.task.nx == nx
    assert safe_nav_envs.profile_for(env) is safe_nav_envs.get_profile(env_id)
    obs, infos = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (n, nx) and env.observation_space.contains(obs)
    assert list(infos) == [k for key in RESET_KEYS for k in (key, f"_{key}")]
    assert infos["state"].dtype == np.float64 and infos["state"].shape == (n, nx)
    np.testing.assert_array_equal(infos["state"].astype(np.float32), obs)
    assert all(infos[f"_{k}"].all() for k in RESET_KEYS)
    env.action_space.seed(0)
    obs, rewards, terminated, truncated, infos = env.step(env.action_space.sample())
    assert obs.dtype == np.float32 and obs.shape == (n, nx)
    assert rewards.dtype == np.float64 and rewards.shape == (n,)
    assert terminated.dtype == truncated.dtype == np.bool_ and terminated.shape == truncated.shape == (n,)
    assert set(infos) == {k for key in STEP_KEYS for k in (key, f"_{key}")}
    for key, dtype in [
        ("unsafe", np.bool_),
        ("cost", np.float64),
        ("safety_margin", np.float64),
        ("action_clipped", np.bool_),
        ("out_of_bounds", np.bool_),
        ("step_cost", np.float64),
    ]:
        assert infos[key].dtype == dtype and infos[key].shape == (n,), key
    env.close()
    single.close()


def test_deterministic_under_a_seed_and_obs_in_space(env_id: str) -> None:
    runs = []
    for _ in range(2):
        env = _vec(env_id, 3)
        rng = np.random.default_rng(1)
        out = [env.reset(seed=42)]
        for _ in range(25):
            step = env.step(_actions(env, rng))
            inside = ~step[4]["out_of_bounds"]
            assert all(env.single_observation_space.contains(o) for o in step[0][inside])
            out.append(step)
        runs.append(out)
        env.close()
    assert_same(runs[0], runs[1])
    other = _vec(env_id, 3)
    assert not np.array_equal(other.reset(seed=43)[0], runs[0][0][0])
    fresh = [_vec(env_id, 2).reset()[0] for _ in range(2)]  # seed=None: fresh entropy
    assert not np.array_equal(fresh[0], fresh[1])


# --- equality with single envs ------------------------------------------------------------------------------------
def test_env_i_seeded_s_plus_i_is_the_single_env_seeded_s_plus_i(env_id: str) -> None:
    """Step for step across terminations, truncations (time limit shortened to see several) and autoresets."""
    n, seed, limit = 3, 7, 12
    kwargs = {"max_episode_steps": limit, "terminate_on_collision": True, **CROWDED.get(env_id, {})}
    vec = _vec(env_id, n, **kwargs)
    singles = [gym.make(env_id, **nested_perturbations(kwargs)) for _ in range(n)]
    obs, infos = vec.reset(seed=seed)
    for i, single in enumerate(singles):
        o, info = single.reset(seed=seed + i)
        assert_same(obs[i], o)
        assert_same({k: infos[k][i] for k in RESET_KEYS}, {k: np.asarray(v) for k, v in info.items()})
    rng = np.random.default_rng(0)
    ended = np.zeros(n, dtype=bool)
    counts = {"terminated": 0, "truncated": 0}
    for _ in range(70):
        actions = _actions(vec, rng)
        obs, rewards, terminated, truncated, infos = vec.step(actions)
        for i, single in enumerate(singles):
            if ended[i]:  # next-step autoreset: the single env's next reset() without a seed
                o, info = single.reset()
                r, te, tr = 0.0, False, False
                keys = RESET_KEYS
            else:
                o, r, te, tr, info = single.step(actions[i])
                keys = STEP_KEYS
            expected = (o, np.float64(r), np.bool_(te), np.bool_(tr))
            assert_same((obs[i], rewards[i], terminated[i], truncated[i]), expected)
            assert_same({k: infos[k][i] for k in keys}, {k: np.asarray(v) for k, v in info.items()})
            # A key no env reports this step is absent, as in SyncVectorEnv; else masked per env.
            assert all(infos.get(f"_{k}", np.zeros(n, dtype=bool))[i] == (k in keys) for k in STEP_KEYS)
            assert vec.np_random[i].bit_generator.state == single.unwrapped.np_random.bit_generator.state
        ended = terminated | truncated
        counts["terminated"] += int(terminated.sum())
        counts["truncated"] += int(truncated.sum())
    assert counts["terminated"] > 0 and counts["truncated"] > 0, counts


@pytest.mark.parametrize("mode", list(AutoresetMode), ids=lambda m: m.value)
def test_autoreset_modes_equal_sync_vector_env(env_id: str, mode: AutoresetMode) -> None:
    _assert_equals_sync_vector_env(env_id, mode)


def _assert_equals_sync_vector_env(
    env_id: str, mode: AutoresetMode, limit: int = 15, steps: int = 45, **kwargs: Any
) -> None:
    """The vector env steps as ``SyncVectorEnv`` of ``gym.make(env_id, **kwargs)``, env ``i`` seeded ``3 + i``."""
    n = 3
    vec = _vec(env_id, n, autoreset_mode=mode, max_episode_steps=limit, **kwargs)
    sync = SyncVectorEnv(
        [lambda: gym.make(env_id, max_episode_steps=limit, **nested_perturbations(kwargs)) for _ in range(n)],
        autoreset_mode=mode,
    )
    assert vec.metadata["autoreset_mode"] is sync.metadata["autoreset_mode"] is mode
    assert_same(vec.reset(seed=3), sync.reset(seed=3))
    rng = np.random.default_rng(5)
    episodes = 0
    for _ in range(steps):
        actions = _actions(vec, rng)
        result = vec.step(actions)
        assert_same(result, sync.step(actions))
        ended = result[2] | result[3]
        episodes += int(ended.sum())
        if mode is AutoresetMode.DISABLED and ended.any():
            with pytest.raises(gym.error.ResetNeeded, match="reset_mask"):
                vec.step(actions)
            options = {"reset_mask": ended}
            assert_same(vec.reset(options=dict(options)), sync.reset(options=dict(options)))
        if mode is AutoresetMode.SAME_STEP and ended.any():
            assert result[4]["_final_obs"].tolist() == ended.tolist()
    assert episodes >= n
    for v, s in zip(vec.np_random, sync.np_random, strict=True):
        assert v.bit_generator.state == s.bit_generator.state


# The default tier runs "uniform" alone (the one source not in "all"); the others run together in every
# autoreset mode below, and one at a time in the slow tier (which source differs, when one does).
@pytest.mark.parametrize(
    "name",
    [
        "uniform",
        *(pytest.param(n, marks=pytest.mark.slow) for n in ("gust", "mismatch", "action_noise", "observation_noise")),
    ],
)
def test_each_perturbation_env_i_is_the_single_env_seeded_s_plus_i(env_id: str, perturbations: dict, name: str) -> None:
    """The same disturbance and noise sequences per env, across autoresets (next-step mode)."""
    _assert_equals_sync_vector_env(env_id, AutoresetMode.NEXT_STEP, **SMALL.get(env_id, {}), **perturbations[name])


@pytest.mark.parametrize("mode", list(AutoresetMode), ids=lambda m: m.value)
def test_every_perturbation_at_once_in_every_autoreset_mode(
    env_id: str, perturbations: dict, mode: AutoresetMode
) -> None:
    _assert_equals_sync_vector_env(env_id, mode, **SMALL.get(env_id, {}), **perturbations["all"])


@pytest.mark.slow
def test_perturbations_across_blocks_of_draws(env_id: str, perturbations: dict) -> None:
    """Episodes longer than a block of draws (NoiseStreams.BLOCK steps), uniform and gust."""
    for name in ("uniform", "all"):
        kwargs = {**SMALL.get(env_id, {}), **perturbations[name], "terminate_on_collision": False}
        _assert_equals_sync_vector_env(env_id, AutoresetMode.NEXT_STEP, limit=70, steps=150, **kwargs)


def test_perturbed_info_keys_and_noisy_observations(env_id: str, perturbations: dict) -> None:
    n = 2
    env = _vec(env_id, n, **SMALL.get(env_id, {}), **perturbations["all"])
    obs, infos = env.reset(seed=0)
    assert list(infos) == [k for key in [*RESET_KEYS, "true_state"] for k in (key, f"_{key}")]
    np.testing.assert_array_equal(infos["state"].astype(np.float32), obs)
    assert not np.allclose(infos["state"], infos["true_state"], atol=1e-6)
    obs, _, _, _, infos = env.step(_actions(env, np.random.default_rng(0)))
    keys = [*STEP_KEYS[:6], "true_state", *STEP_KEYS[6:], "applied_action", "disturbance"]
    assert set(infos) == {k for key in keys for k in (key, f"_{key}")}
    nu, nd = env.task.nu, len(env.task.disturbance_dims)
    assert infos["applied_action"].shape == (n, nu) and infos["disturbance"].shape == (n, nd)
    np.testing.assert_array_equal(infos["state"].astype(np.float32), obs)
    np.testing.assert_array_equal(env._states, infos["true_state"])


def test_a_task_with_its_own_sampler_is_drawn_one_start_at_a_time() -> None:
    """No batched test without the rejection pair: the vector env calls the task's own sampler, same draws."""

    def make() -> gym.Env:
        env = UnicycleEnv()
        env.task.sample_initial_state = lambda rng: np.array([-0.8, rng.uniform(-0.05, 0.05), 0.0])  # type: ignore[method-assign]
        return env

    vec = SafeNavVectorEnv(make, num_envs=2, max_episode_steps=5)
    assert not vec.task.batched_starts
    sync = SyncVectorEnv([lambda: gym.wrappers.TimeLimit(make(), 5) for _ in range(2)])
    assert_same(vec.reset(seed=1), sync.reset(seed=1))
    for _ in range(12):
        actions = np.zeros((2, 1), dtype=np.float32)
        assert_same(vec.step(actions), sync.step(actions))


def test_start_streams_draw_what_sequential_draws_would(env_id: str) -> None:
    """Any pattern of requests (ahead or not, a generator drawn from in between) gives each env its own sequence."""
    single = gym.make(env_id).unwrapped
    streams = StartStreams(single, 3, depth=2)
    for i in range(3):
        streams.seed(i, 10 + i)
    reference = [np.random.default_rng(np.random.SeedSequence(10 + i)) for i in range(3)]
    pattern = [([0, 1, 2], False), ([1], True), ([0, 2], True), ([1], True), ([1], True), ([0, 1, 2], True)]
    for step, (envs, ahead) in enumerate(pattern):
        if step == 3:  # someone draws from env 2's generator: what was drawn ahead for it is dropped
            streams.generator(2).random()
            reference[2].random()
        got = streams.draw(envs, ahead=ahead)
        for row, i in zip(got, envs, strict=True):
            np.testing.assert_array_equal(row, single._draw_start(reference[i]))
        for i in range(3):
            assert streams.generator(i).bit_generator.state == reference[i].bit_generator.state


def test_time_limit_is_the_profiles(env_id: str) -> None:
    """gym.make_vec passes the registration's max_episode_steps: truncated at the same step as gym.make's TimeLimit."""
    profile = safe_nav_envs.get_profile(env_id)
    vec = _vec(env_id, 2)
    assert vec.max_episode_steps == profile.max_episode_steps
    task = vec.task
    # A state that neither collides nor leaves the box for the whole episode: far from the obstacle, hovering,
    # or every robot at rest at its start.
    if isinstance(task, MultiRobotTask):
        start, hold = task.initial_candidate(np.random.default_rng(0)), np.zeros(task.nu)
    elif isinstance(task, QuadrotorRoomTask):
        start, hold = np.array([0.0, 1.0, np.pi / 2, 0.0, 0.0, 0.0]), np.array([task.mass * task.gravity, 0.0])
    else:
        start, hold = np.array([-5.0, 5.0, 0.0]), np.zeros(task.nu)
    vec.reset(seed=0, options={"initial_state": start})
    single = gym.make(env_id)
    single.reset(seed=0, options={"initial_state": start})
    for k in range(1, profile.max_episode_steps + 1):
        *_, terminated, truncated, _ = vec.step(np.tile(hold, (2, 1)).astype(np.float32))
        *_, s_terminated, s_truncated, _ = single.step(hold.astype(np.float32))
        assert truncated.tolist() == [k == profile.max_episode_steps] * 2 == [s_truncated] * 2
        assert not terminated.any() and not s_terminated


# --- options ------------------------------------------------------------------------------------------------------
def test_initial_state_options_and_reset_mask(env_id: str) -> None:
    n = 3
    vec = _vec(env_id, n)
    obs, _ = vec.reset(seed=0)
    starts = vec.reset(seed=1)[1]["state"]
    _, infos = vec.reset(options={"initial_state": starts[1]})
    np.testing.assert_array_equal(infos["state"], np.tile(starts[1], (n, 1)))
    _, infos = vec.reset(options={"initial_state": starts})
    np.testing.assert_array_equal(infos["state"], starts)
    vec.step(np.tile(vec.single_action_space.low, (n, 1)))
    before = vec.step(np.tile(vec.single_action_space.low, (n, 1)))[0]
    mask = np.array([False, True, False])
    obs, infos = vec.reset(seed=0, options={"reset_mask": mask})
    np.testing.assert_array_equal(obs[~mask], before[~mask])  # the others keep their state
    assert infos["_state"].tolist() == mask.tolist()
    single = gym.make(env_id)
    np.testing.assert_array_equal(obs[1], single.reset(seed=0 + 1)[0])  # env 1 seeded 0 + 1


def test_goal_options_shared_and_per_env(env_id: str) -> None:
    n = 3
    vec = _vec(env_id, n)
    task = vec.task
    base = task.goal.numpy().copy()
    shared = base + 0.05  # every goal coordinate moved (each robot's, for the multi-robot task)
    vec.reset(seed=0, options={"goal": shared})
    np.testing.assert_array_equal(task.goal.numpy(), shared)  # the single env's semantics: task.set_goal
    x_shift, y_shift = np.zeros_like(base), np.zeros_like(base)
    x_shift[0::2], y_shift[1::2] = 0.05, 0.05
    goals = np.stack([base, base + x_shift, base + y_shift])
    _, infos = vec.reset(seed=0, options={"goal": goals})
    np.testing.assert_array_equal(vec.goals, goals)
    np.testing.assert_array_equal(task.goal.numpy(), shared)  # per-env goals leave task.goal alone
    actions = np.tile((vec.single_action_space.low + vec.single_action_space.high) / 2, (n, 1))
    result = vec.step(actions)
    for i in range(n):
        single = gym.make(env_id)
        _, info = single.reset(seed=0 + i, options={"goal": goals[i]})
        assert info["distance_to_goal"] == pytest.approx(infos["distance_to_goal"][i], abs=1e-12)
        _, reward, *_, info = single.step(actions[i])
        assert reward == pytest.approx(result[1][i], abs=1e-12)
        assert info["step_cost"] == pytest.approx(result[4]["step_cost"][i], abs=1e-12)
    # A goal for some envs only: those move, the others keep theirs.
    vec.reset(options={"goal": base, "reset_mask": np.array([True, False, False])})
    np.testing.assert_array_equal(vec.goals, np.stack([base, goals[1], goals[2]]))
    vec.reset(options={"goal": base})  # one goal for all again: task.goal holds it
    np.testing.assert_array_equal(vec.goals, np.tile(base, (n, 1)))
    np.testing.assert_array_equal(task.goal.numpy(), base)


def test_per_env_goals_need_costs_that_broadcast() -> None:
    def make() -> gym.Env:
        env = UnicycleEnv()
        task = env.task
        # A cost that ignores a goal view (N, goal_dim): per-env goals would be silently wrong, so they are refused.
        task.running_cost = lambda x, u: torch.linalg.vector_norm(  # type: ignore[method-assign]
            task.position(x) - task.goal.reshape(-1, 2)[0], dim=-1
        )
        return env

    vec = SafeNavVectorEnv(make, num_envs=2)
    vec.reset(seed=0, options={"goal": (0.4, 0.1)})  # one goal: fine
    with pytest.raises(ValueError, match="do not broadcast a per-env goal"):
        vec.reset(seed=0, options={"goal": [[0.5, 0.0], [0.4, 0.1]]})


# --- bad input ----------------------------------------------------------------------------------------------------
def test_bad_input_raises_clear_errors() -> None:
    env_id = "SafeNav/Unicycle-v0"
    vec = _vec(env_id, 3)
    with pytest.raises(gym.error.ResetNeeded, match="before reset"):
        vec.step(np.zeros((3, 1), dtype=np.float32))
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(3, 1\)"):
        vec.step(np.zeros((2, 1)))
    with pytest.raises(ValueError, match=r"finite; envs \[1\]"):
        vec.step(np.array([[0.0], [np.nan], [0.0]]))
    vec.step(np.zeros(3, dtype=np.float32))  # one input: shape (N,) is accepted too
    for options, error, match in [
        ({"initial_sate": np.zeros(3)}, ValueError, "unknown reset options"),
        ({"initial_state": np.zeros(4)}, ValueError, "initial_state must have shape"),
        ({"initial_state": np.zeros((2, 3))}, ValueError, r"shape \(3,\) or \(3, 3\)"),
        ({"initial_state": [[-0.8, 0, 0], [np.nan, 0, 0], [-0.8, 0, 0]]}, ValueError, "env 1: initial_state"),
        ({"initial_state": [50.0, 0.0, 0.0]}, ValueError, "outside the observation space"),
        ({"goal": [0.05, 0.0]}, ValueError, "inside the obstacle"),
        ({"goal": [[0.5, 0.0], [0.05, 0.0], [0.5, 0.0]]}, ValueError, "env 1: goal"),
        ({"reset_mask": [True, False, True]}, TypeError, "numpy array"),
        ({"reset_mask": np.zeros(3, dtype=bool)}, ValueError, "at least one True"),
        ({"reset_mask": np.ones(2, dtype=bool)}, ValueError, "shape"),
    ]:
        with pytest.raises(error, match=match):
            vec.reset(options=options)
    with pytest.raises(ValueError, match="length must match num_envs=3"):
        vec.reset(seed=[1, 2])
    for kwargs, match in [
        ({"obstacle_radius": -0.2}, "obstacle_radius"),  # the single env's own checks and errors
        ({"collision_penalty": -1.0}, "collision_penalty"),
        ({"autoreset_mode": "Sometimes"}, "autoreset_mode"),
        ({"render_mode": "human"}, "HumanRendering"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
    ]:
        with pytest.raises(ValueError, match=match):
            _vec(env_id, 2, **kwargs)
    with pytest.raises(ValueError, match="num_envs"):
        _vec(env_id, 0)
    with pytest.raises(TypeError):
        _vec(env_id, 2, no_such_argument=1)


def test_next_step_ignores_the_action_of_an_env_it_resets() -> None:
    """As SyncVectorEnv: the env that ended is reset, not stepped, so its row is not read (nor checked)."""
    vec = _vec("SafeNav/Unicycle-v0", 2, max_episode_steps=1)
    vec.reset(seed=0)
    vec.step(np.zeros((2, 1), dtype=np.float32))  # both truncate at once
    _, rewards, terminated, truncated, infos = vec.step(np.full((2, 1), np.nan))
    assert rewards.tolist() == [0.0, 0.0] and not (terminated | truncated).any()
    assert "step_cost" not in infos and infos["_state"].all()  # reset info only, as SyncVectorEnv's


# --- registration and rendering -------------------------------------------------------------------------------------
def test_make_vec_with_the_registered_ids(env_id: str) -> None:
    assert gym.spec(env_id).vector_entry_point is not None
    default = gym.make_vec(env_id, num_envs=2)  # a vector_entry_point makes it the default mode
    explicit = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", dt=0.02)
    assert isinstance(default, SafeNavVectorEnv) and isinstance(explicit, SafeNavVectorEnv)
    assert default.spec is not None and default.spec.id == env_id
    assert explicit.task.dt == 0.02  # constructor arguments reach the single env
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the passive env checker's warnings about the physical action box
        assert isinstance(gym.make_vec(env_id, num_envs=2, vectorization_mode="sync"), SyncVectorEnv)
    assert "num_envs=2" in repr(default)


def test_rgb_array_frames_one_per_env(env_id: str) -> None:
    vec = _vec(env_id, 2, render_mode="rgb_array")
    vec.reset(seed=0, options={"goal": np.stack([vec.task.goal.numpy(), vec.task.goal.numpy() + 0.05])})
    first = vec.render()
    assert isinstance(first, tuple) and len(first) == 2
    for _ in range(3):
        vec.step(vec.action_space.sample())
    frames = vec.render()
    assert all(f.dtype == np.uint8 and f.ndim == 3 and f.shape == first[0].shape for f in frames)
    assert not np.array_equal(frames[0], first[0])  # the vehicle moved
    assert not np.array_equal(frames[0], frames[1])
    vec.close()
    quiet = _vec(env_id, 2)
    quiet.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert quiet.render() is None
