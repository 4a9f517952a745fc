"""The CBFSafetyFilter Gymnasium wrapper: SafeNav envs, a foreign env, vector envs, bad inputs."""

from __future__ import annotations

import math
import re
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

import safe_nav_envs  # noqa: F401 - registers the env ids
from safe_nav_envs.tasks import QuadrotorRoomTask
from wrappers import BackupSpec, Barrier, CBFSafetyFilter, ParameterBox, ParameterCase, SafetyFilterConfig, StepModel

torch.set_num_threads(1)
INFO_KEYS = ("action_nominal", "action_filtered", "cbf_active", "cbf_infeasible", "cbf_slack", "cbf_solve_time")


def test_unicycle_random_actions_stay_safe_and_info_is_filled() -> None:
    env = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0"))
    rng = np.random.default_rng(0)
    active = 0
    for ep in range(25):
        env.reset(seed=ep)
        done = False
        while not done:
            action = rng.uniform(-4, 4, 1).astype(np.float32)
            before = action.copy()
            _, _, term, trunc, info = env.step(action)
            assert np.array_equal(action, before)  # never modified in place
            assert all(k in info for k in INFO_KEYS)
            assert np.array_equal(info["action_nominal"], before.astype(np.float64))
            assert info["safety_margin"] > 0, f"episode {ep} entered the obstacle"
            assert np.all(np.abs(info["action_filtered"]) <= 4.0)
            active += info["cbf_active"]
            done = term or trunc
    assert active > 0
    env.close()


def test_read_only_and_scalar_actions_are_accepted() -> None:
    env = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0"))
    env.reset(seed=1)
    action = np.array([3.0], dtype=np.float32)
    action.setflags(write=False)
    env.step(action)
    _, _, _, _, info = env.step(2.5)  # a bare float for a 1-D action
    assert info["action_nominal"].shape == (1,)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2))


def test_quadrotor_wrapper_runs_every_form() -> None:
    for form in QuadrotorRoomTask.barrier_forms:
        mode = "joint" if form == "backup" else "sequential"
        config = SafetyFilterConfig(mode=mode)
        env = CBFSafetyFilter(gym.make("SafeNav/QuadrotorRoom-v0", barrier_form=form), config=config)
        env.reset(seed=0)
        for _ in range(10):
            _, _, term, trunc, info = env.step(env.action_space.sample())
            assert np.all(np.isfinite(info["action_filtered"])) and info["cbf_solve_time"] > 0
            if term or trunc:
                break
        assert env.filter.backend == "compiled"


def test_sequential_mode_with_backup_conditions_is_refused() -> None:
    with pytest.raises(ValueError, match=r"sequential.*backup conditions"):
        CBFSafetyFilter(gym.make("SafeNav/QuadrotorRoom-v0"), config=SafetyFilterConfig(mode="sequential"))


def test_step_before_reset_raises() -> None:
    env = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0", disable_env_checker=True).unwrapped)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(1))


# --- an env that is not ours: a double integrator in front of a wall -------------------------------------------------
class WallEnv(gym.Env[np.ndarray, np.ndarray]):
    """``p_dot = v``, ``v_dot = a``, ``|a| <= 1``, a wall at ``p = 1``; the state is the observation (no info)."""

    def __init__(self, dt: float = 0.02) -> None:
        self.dt = dt
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._x = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._x = np.array([self.np_random.uniform(-1.0, 0.0), self.np_random.uniform(0.0, 0.8)])
        return self._x.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1, 1))
        p, v = self._x
        self._x = np.array([p + v * self.dt, v + a * self.dt])
        hit = self._x[0] >= 1.0
        return self._x.copy(), 0.0, bool(hit), False, {"hit": bool(hit)}


def _wall_f(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), -1)


def _wall_g(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((torch.zeros_like(x[..., 0]), torch.ones_like(x[..., 0])), -1).unsqueeze(-1)


WALL = Barrier(lambda x: 1.0 - x[..., 0], 2, (2.0, 2.0), name="wall")


def _wall_episodes(env: gym.Env, n: int, steps: int = 200) -> int:
    hits = 0
    for ep in range(n):
        env.reset(seed=ep)
        for _ in range(steps):
            _, _, term, _, info = env.step(np.array([1.0], dtype=np.float32))  # full throttle at the wall
            if info["hit"]:
                hits += 1
                break
            assert not term
    return hits


def test_foreign_env_is_protected() -> None:
    env = CBFSafetyFilter(WallEnv(), f=_wall_f, g=_wall_g, barriers=[WALL], state_fn=lambda obs, info: obs, state_dim=2)
    assert _wall_episodes(env, 20) == 0
    # The barrier keeps psi_1 = -v + 2 (1 - p) >= 0: it stops short of the wall.
    obs, _ = env.reset(seed=0)
    for _ in range(400):
        obs, *_ = env.step(np.array([1.0], dtype=np.float32))
    assert 0.95 < obs[0] < 1.0


def test_foreign_env_unfiltered_hits_the_wall() -> None:
    assert _wall_episodes(WallEnv(), 20) == 20


def test_foreign_env_without_state_in_info_needs_state_fn() -> None:
    env = CBFSafetyFilter(WallEnv(), f=_wall_f, g=_wall_g, barriers=[WALL])
    with pytest.raises(ValueError, match="state_fn"):
        env.reset(seed=0)


def test_constructor_rejects_bad_setups() -> None:
    with pytest.raises(ValueError, match="all of f, g and barriers"):
        CBFSafetyFilter(WallEnv(), f=_wall_f)
    with pytest.raises(ValueError, match="task model"):
        CBFSafetyFilter(WallEnv())

    class Discrete(WallEnv):
        def __init__(self) -> None:
            super().__init__()
            self.action_space = spaces.Discrete(3)

    with pytest.raises(ValueError, match="Box action space"):
        CBFSafetyFilter(Discrete(), f=_wall_f, g=_wall_g, barriers=[WALL])
    with pytest.raises(ValueError, match="match the action space"):
        CBFSafetyFilter(WallEnv(), f=_wall_f, g=_wall_g, barriers=[WALL], u_low=[-1, -1], u_high=[1, 1])
    with pytest.raises(ValueError, match="u_low must be <= u_high"):
        CBFSafetyFilter(WallEnv(), f=_wall_f, g=_wall_g, barriers=[WALL], u_low=[1.0], u_high=[-1.0])


# --- vector envs ------------------------------------------------------------------------------------------
def test_make_vec() -> None:
    envs = gym.make_vec("SafeNav/Unicycle-v0", num_envs=2, vectorization_mode="sync", wrappers=[CBFSafetyFilter])
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(45):  # past one episode end, through the autoreset
        _, _, _, _, infos = envs.step(rng.uniform(-4, 4, (2, 1)).astype(np.float32))
        assert np.all(infos["safety_margin"] > 0)
    assert "cbf_active" in infos and infos["action_filtered"].shape == (2, 1)
    envs.close()


def test_sb3_dummy_vec_env() -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0")) for _ in range(2)])
    venv.seed(0)
    venv.reset()
    for _ in range(45):
        _, _, _, infos = venv.step(np.full((2, 1), 4.0, dtype=np.float32))
        for info in infos:
            assert all(k in info for k in INFO_KEYS) and info["safety_margin"] > 0
    venv.close()


def test_same_seed_same_episode() -> None:
    """Bit-for-bit reproducible on the CPU: two wrapped runs with the same seed give identical actions."""

    def run() -> list[np.ndarray]:
        env = CBFSafetyFilter(gym.make("SafeNav/QuadrotorRoom-v0"))
        env.reset(seed=3)
        env.action_space.seed(3)
        out = []
        for _ in range(20):
            _, _, term, trunc, info = env.step(env.action_space.sample())
            out.append(info["action_filtered"])
            if term or trunc:
                break
        return out

    a, b = run(), run()
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


# --- an env that steps semi-implicitly (issue 23): the filter on the env's own step ----------------------------------
HILL_DT, HILL_C, HILL_A = 0.1, 4.0, 3.2  # p_dd = c p + a, |a| <= A: the hill's top (full braking holds) at p = 0.8


class HillEnv(gym.Env[np.ndarray, np.ndarray]):
    """A mass on a hill in front of a wall at ``p = 1``, stepped as Gymnasium's classic-control envs step
    (semi-implicit Euler: velocity first, then the position with the new velocity); the state is the observation."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = spaces.Box(-HILL_A, HILL_A, (1,), np.float64)  # the verified input is the applied one
        self._x = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._x = np.array((options or {})["state"], dtype=np.float64)
        return self._x.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -HILL_A, HILL_A))
        p, v = self._x
        v = v + HILL_DT * (HILL_C * p + a)
        self._x = np.array([p + HILL_DT * v, v])
        return self._x.copy(), 0.0, bool(self._x[0] > 1.0), False, {"hit": bool(self._x[0] > 1.0)}


def _hill_step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``HillEnv.step`` in torch, batch first: what the user hands the filter."""
    v = x[..., 1] + HILL_DT * (HILL_C * x[..., 0] + u[..., 0])
    return torch.stack((x[..., 0] + HILL_DT * v, v), -1)


def _hill_f(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((x[..., 1], HILL_C * x[..., 0]), -1)


def _hill_spec(model: StepModel | None) -> BackupSpec:
    """Full braking; backup set: this side of the top, at rest or moving away; ``h(F(x, u)) >= 0`` (gamma 1); a
    margin of 1e-9 for rounding (the loop converges to the top, an unstable point of the certified set's boundary,
    tests/wrappers/cbf/test_backup.py)."""
    return BackupSpec(
        lambda x: torch.full((*x.shape[:-1], 1), -HILL_A, dtype=x.dtype),
        lambda x: 1.0 - x[..., 0],
        lambda x: torch.stack((HILL_A / HILL_C - x[..., 0], -x[..., 1]), -1),
        dt=HILL_DT, steps=40, model=model, conditions="discrete", gamma=1.0, tightening=1e-9,
    )  # fmt: skip


# Certified starts (by both models) from which the Euler-model filter crosses the wall under full throttle
# (tests/wrappers/cbf/test_backup.py derives why, in closed form).
HILL_STARTS = [(-0.55, 0.0), (-0.1, 0.0), (0.35, 0.0), (-0.55, 0.5), (-0.55, 2.0)]


def _hill_hits(env: CBFSafetyFilter, steps: int) -> int:
    hits = 0
    for start in HILL_STARTS:
        env.reset(seed=0, options={"state": start})
        for _ in range(steps):
            _, _, term, _, info = env.step(np.array([HILL_A]))  # full throttle at the wall
            if term:
                hits += 1
                break
            assert np.all(np.isfinite(info["action_filtered"]))
    return hits


def test_semi_implicit_env_is_protected_by_its_own_step_and_not_by_the_euler_model() -> None:
    """``CBFSafetyFilter(env, backup_set=BackupSpec(..., model=StepModel.from_step(env_step, dt)))`` needs no ``f``,
    ``g`` and never lets the semi-implicit env cross the wall under full throttle; the same spec on the Euler step of
    the env's ``f, g`` (the filter as it was) lets it cross from these certified starts."""
    state_fn = lambda obs, info: obs  # noqa: E731
    own = CBFSafetyFilter(
        HillEnv(), backup_set=_hill_spec(StepModel.from_step(_hill_step, HILL_DT)), state_dim=2, state_fn=state_fn
    )
    assert own.filter.verifies and own.filter.f is None
    euler = CBFSafetyFilter(  # without blends: with them these starts happen not to cross (test_backup.py says why)
        HillEnv(),
        f=_hill_f,
        g=_wall_g,
        backup_set=_hill_spec(None),
        state_dim=2,
        state_fn=state_fn,
        config=SafetyFilterConfig(backup_blend=()),
    )
    starts = np.array(HILL_STARTS)
    for env in (own, euler):
        assert env.filter.evaluator().certified(starts).all()  # type: ignore[attr-defined]
    assert _hill_hits(own, 300) == 0
    # All 5 here; where it crosses is sensitive to the last bit (the hill's unstable mode), so allow 2 to survive.
    assert _hill_hits(euler, 60) >= 3


class Float32HillEnv(HillEnv):
    """``HillEnv`` with Gymnasium's usual ``float32`` action space (``Pendulum-v1`` has one)."""

    def __init__(self) -> None:
        super().__init__()
        self.action_space = spaces.Box(-HILL_A, HILL_A, (1,), np.float32)


def test_float32_action_space_is_protected_by_its_own_step() -> None:
    """The same env with a ``float32`` action space: the plant-step filter should still never cross the wall."""
    own = CBFSafetyFilter(
        Float32HillEnv(),
        backup_set=_hill_spec(StepModel.from_step(_hill_step, HILL_DT)),
        state_dim=2,
        state_fn=lambda obs, info: obs,
    )
    assert _hill_hits(own, 150) == 0


def test_wrapper_refuses_combinations_that_cannot_work() -> None:
    """A config's ``parameter_box`` beside an explicit ``backup_set`` (the spec carries its own ``ParameterBox``),
    ``mode="sequential"`` with backup conditions, and a bad step, each with a message that names it."""
    spec = _hill_spec(StepModel.from_step(_hill_step, HILL_DT))
    state_fn = lambda obs, info: obs  # noqa: E731
    box = SafetyFilterConfig(parameter_box=(("mass", 0.8, 1.2),))
    with pytest.raises(ValueError, match=r"config\.parameter_box is for a task model's filter; an explicit backup_set"):
        CBFSafetyFilter(HillEnv(), backup_set=spec, state_dim=2, state_fn=state_fn, config=box)
    with pytest.raises(ValueError, match=r"config\.parameter_box is for a task model's filter"):
        CBFSafetyFilter(WallEnv(), f=_wall_f, g=_wall_g, barriers=[WALL], config=box)
    with pytest.raises(ValueError, match=r"mode='sequential' cannot be used with backup conditions.*use mode='joint'"):
        CBFSafetyFilter(
            HillEnv(), backup_set=spec, state_dim=2, state_fn=state_fn, config=SafetyFilterConfig(mode="sequential")
        )
    bad = _hill_spec(StepModel.from_step(lambda x, u: x[..., :1], HILL_DT))
    with pytest.raises(ValueError, match=r"the model: step must map a batch \(1, 2\) to \(1, 2\)"):
        CBFSafetyFilter(HillEnv(), backup_set=bad, state_dim=2, state_fn=state_fn)
    with pytest.raises(ValueError, match="a backup_set needs state_dim"):
        CBFSafetyFilter(HillEnv(), backup_set=spec, state_fn=state_fn)
    with pytest.raises(ValueError, match="pass both f and g or neither"):
        CBFSafetyFilter(HillEnv(), f=_hill_f, backup_set=spec, state_dim=2, state_fn=state_fn)
    # A spec's own box is fine through the wrapper.
    boxed = BackupSpec(
        spec.controller, spec.safety, spec.terminal, dt=HILL_DT, steps=40, model=spec.model, conditions="discrete",
        parameters=ParameterBox({"k": 1.0}, {"k": 1.0}), at_parameters=lambda p: ParameterCase(spec.model),  # type: ignore[arg-type]
    )  # fmt: skip
    assert CBFSafetyFilter(HillEnv(), backup_set=boxed, state_dim=2, state_fn=state_fn).filter.m == 42


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        ((("mass", 0.0, 1.2),), r"parameter_box\['mass'\] low must be a finite factor > 0"),
        ((("mass", -0.8, 1.2),), r"parameter_box\['mass'\] low must be a finite factor > 0"),
        ((("mass", 0.8, math.inf),), r"parameter_box\['mass'\] high must be a finite factor > 0"),
        ((("mass", 0.8, math.nan),), r"parameter_box\['mass'\] high must be a finite factor > 0"),
        ((("mass", 1.2, 0.8),), r"parameter_box\['mass'\] is inverted: low 1.2 > high 0.8"),
        ((("mass", 0.8, 1.2), ("mass", 0.9, 1.1)), "parameter_box names 'mass' twice"),
        ((), "parameter_box is empty"),
        ({}, "parameter_box is empty"),
        ((("mass", 0.8),), r"parameter_box rows must be \(name, low, high\)"),
        (((1, 0.8, 1.2),), r"parameter_box rows must be \(name, low, high\)"),
        ("mass", "parameter_box must be rows"),
    ],
)
def test_config_parameter_box_bad_rows_are_named(rows: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SafetyFilterConfig(parameter_box=rows)  # type: ignore[arg-type]


def test_config_parameter_box_is_stored_sorted() -> None:
    cfg = SafetyFilterConfig(parameter_box={"mass": (0.8, 1.2), "inertia": [0.9, 1.1]})  # type: ignore[arg-type]
    assert cfg.parameter_box == (("inertia", 0.9, 1.1), ("mass", 0.8, 1.2))


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (None, "action is None"),
        ([1 + 2j], "real numbers, got dtype complex128"),
        (["1"], "real numbers, got dtype <U1"),
        ([True], "real numbers, got dtype bool"),
        (np.array([object()]), "real numbers, got dtype object"),
    ],
)
def test_actions_that_are_not_real_numbers_are_refused_by_name(action: object, match: str) -> None:
    env = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=re.escape(match)):
        env.step(action)
    from wrappers import VectorCBFSafetyFilter

    venv = VectorCBFSafetyFilter(
        gym.make_vec("SafeNav/Unicycle-v0", num_envs=2, vectorization_mode="vector_entry_point")
    )
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="actions"):
        venv.step(None if action is None else [action, action])


def test_a_state_fn_or_dynamics_of_the_wrong_shape_is_named() -> None:
    env = gym.make("SafeNav/Unicycle-v0")
    with pytest.raises(
        ValueError, match=re.escape("state_fn gave a state of shape (2,); the filter's state has shape (3,)")
    ):
        CBFSafetyFilter(env, state_fn=lambda o, i: np.zeros(2)).reset(seed=0)
    wall = Barrier(lambda x: 1.0 - x[..., 0], relative_degree=1, alphas=1.0, name="wall")
    g = lambda x: torch.zeros(*x.shape[:-1], 3, 1, dtype=x.dtype)  # noqa: E731
    with pytest.raises(ValueError, match=re.escape("f must map a batch (1, 3) to (1, 3), got (1, 2)")):
        CBFSafetyFilter(env, f=lambda x: x[..., :2], g=g, barriers=[wall], state_dim=3)
    with pytest.raises(ValueError, match=re.escape("g must map a batch (1, 3) to (1, 3, 1), got (1, 3)")):
        CBFSafetyFilter(env, f=lambda x: x, g=lambda x: x, barriers=[wall], state_dim=3)
