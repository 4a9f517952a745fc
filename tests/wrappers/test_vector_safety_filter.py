"""VectorCBFSafetyFilter: the same actions and info as N single CBFSafetyFilter envs side by side, autoreset, errors."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import safe_nav_envs  # noqa: F401 - registers the env ids
from wrappers import Barrier, CBFSafetyFilter, VectorCBFSafetyFilter

torch.set_num_threads(1)
KEYS = (
    "action_nominal",
    "action_filtered",
    "cbf_active",
    "cbf_infeasible",
    "cbf_fallback",
    "cbf_status",
    "cbf_slack",
)


def _pair(env_id: str, n: int, mode: AutoresetMode, **kwargs: Any) -> tuple[VectorCBFSafetyFilter, SyncVectorEnv]:
    """The batched wrapper around a vector env, and a vector env of single filtered envs: the reference."""
    batched = VectorCBFSafetyFilter(
        SyncVectorEnv([lambda: gym.make(env_id, **kwargs) for _ in range(n)], autoreset_mode=mode)
    )
    singles = SyncVectorEnv(
        [lambda: CBFSafetyFilter(gym.make(env_id, **kwargs)) for _ in range(n)], autoreset_mode=mode
    )
    return batched, singles


def _same_step(out: tuple, ref: tuple, step: int) -> np.ndarray:
    """Both vector envs gave the same step and filter info (top level and ``final_info``); returns which envs the
    singles filtered this step (``_action_filtered``, top level or final)."""
    obs, rew, term, trunc, info = out
    obs_r, rew_r, term_r, trunc_r, info_r = ref
    for got, want in ((obs, obs_r), (rew, rew_r), (term, term_r), (trunc, trunc_r)):
        np.testing.assert_array_equal(got, want, err_msg=f"step {step}")
    n = len(term)
    filtered = np.zeros(n, dtype=bool)
    for where, mine, theirs in (
        ("top", info, info_r),
        ("final", info.get("final_info", {}), info_r.get("final_info", {})),
    ):
        mask = theirs.get("_cbf_status", np.zeros(n, dtype=bool))
        filtered |= mask
        for key in KEYS:
            if key == "cbf_status" and where == "top":  # also "autoreset" where the singles have nothing
                assert np.all(mine["cbf_status"][mine["_cbf_status"] & ~mask] == "autoreset")
                np.testing.assert_array_equal(mine["_cbf_status"] & mask, mask)
            elif mask.any() or f"_{key}" in mine:
                np.testing.assert_array_equal(mine[f"_{key}"], mask, err_msg=f"_{key} ({where}) at step {step}")
            if mask.any():
                got, want = mine[key][mask], theirs[key][mask]
                assert got.dtype == want.dtype, (key, got.dtype, want.dtype)
                np.testing.assert_array_equal(got, want, err_msg=f"{key} ({where}) at step {step}")
    assert np.all(info["cbf_solve_time"][info["_cbf_solve_time"]] > 0)
    assert not np.any(info["unsafe"]), f"unsafe at step {step}"
    return filtered


@pytest.mark.parametrize(("env_id", "steps"), [("SafeNav/Unicycle-v0", 100), ("SafeNav/QuadrotorRoom-v0", 130)])
def test_equals_single_filters_side_by_side_over_episodes_with_autoresets(env_id: str, steps: int) -> None:
    """Random nominal actions (a third outside the box), full episodes and NEXT_STEP autoresets: identical."""
    n = 6
    batched, singles = _pair(env_id, n, AutoresetMode.NEXT_STEP)
    assert batched.autoreset_mode == AutoresetMode.NEXT_STEP and batched.filter.backend == "compiled"
    out_obs, _ = batched.reset(seed=0)
    ref_obs, _ = singles.reset(seed=0)
    np.testing.assert_array_equal(out_obs, ref_obs)
    rng = np.random.default_rng(0)
    lo, hi = batched.single_action_space.low, batched.single_action_space.high
    resets, fallbacks = 0, set()
    for step in range(steps):
        actions = rng.uniform(lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo), (n, lo.shape[0])).astype(np.float32)
        before = actions.copy()
        out = batched.step(actions)
        filtered = _same_step(out, singles.step(actions), step)
        assert np.array_equal(actions, before)  # never modified in place
        resets += int((~filtered).sum())
        fallbacks |= set(out[4]["cbf_fallback"][filtered])
        np.testing.assert_array_equal(batched.last_filtered, filtered)
    assert resets >= n and "backup" in fallbacks  # several autoresets, and the backup was applied


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.DISABLED])
def test_same_step_and_disabled_autoreset_filter_every_env(mode: AutoresetMode) -> None:
    """SAME_STEP: the info state after a reset is the new start; DISABLED: the caller resets with a mask."""
    n = 4
    batched, singles = _pair("SafeNav/Unicycle-v0", n, mode)
    batched.reset(seed=1)
    singles.reset(seed=1)
    rng = np.random.default_rng(1)
    dones = 0
    for step in range(90):
        actions = rng.uniform(-6, 6, (n, 1)).astype(np.float32)
        out = batched.step(actions)
        filtered = _same_step(out, singles.step(actions), step)
        assert filtered.all()  # every env's action is filtered: none is ignored
        done = out[2] | out[3]
        dones += int(done.sum())
        if mode == AutoresetMode.DISABLED and done.any():
            obs, _ = batched.reset(options={"reset_mask": done.copy()})
            obs_r, _ = singles.reset(options={"reset_mask": done.copy()})
            np.testing.assert_array_equal(obs, obs_r)
    assert dones >= n


def test_reset_mask_under_next_step_clears_the_autoreset() -> None:
    n = 3
    batched, singles = _pair("SafeNav/Unicycle-v0", n, AutoresetMode.NEXT_STEP)
    batched.reset(seed=2)
    singles.reset(seed=2)
    rng = np.random.default_rng(2)
    for step in range(60):
        if step in (10, 45):  # one env reset by hand mid-episode, one right after its episode ended
            mask = np.array([True, False, step == 45])
            np.testing.assert_array_equal(
                batched.reset(options={"reset_mask": mask})[0], singles.reset(options={"reset_mask": mask.copy()})[0]
            )
        actions = rng.uniform(-4, 4, (n, 1)).astype(np.float32)
        _same_step(batched.step(actions), singles.step(actions), step)


def test_env_unwrapped_task_is_used() -> None:
    """A vector env that exposes its (batched) task model at ``env.unwrapped.task``, as the SafeNav vector env will."""

    class WithTask(SyncVectorEnv):
        def __init__(self, fns: list) -> None:
            super().__init__(fns)
            self.task = self.envs[0].unwrapped.task  # type: ignore[attr-defined]

    env = WithTask([lambda: gym.make("SafeNav/QuadrotorRoom-v0") for _ in range(2)])
    wrapped = VectorCBFSafetyFilter(env)
    assert (
        wrapped.filter.uses_backup
        and wrapped.filter.nx == 6
        and wrapped.filter.m == env.task.make_backup_spec().steps // 5 * 4 + 5
    )
    wrapped.reset(seed=0)
    _, _, _, _, info = wrapped.step(np.zeros((2, 2), dtype=np.float32))
    assert info["action_filtered"].shape == (2, 2) and info["_cbf_active"].all()


# --- an env that is not ours: a double integrator in front of a wall, the state in the observation -------------------
class WallEnv(gym.Env[np.ndarray, np.ndarray]):
    """``p_dot = v``, ``v_dot = a``, ``|a| <= 1``, a wall at ``p = 1``; ends after 150 steps or at the wall."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._x, self._t = np.zeros(2), 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._x, self._t = np.array([self.np_random.uniform(-1.0, 0.0), self.np_random.uniform(0.0, 0.8)]), 0
        return self._x.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1, 1))
        p, v = self._x
        self._x, self._t = np.array([p + v * 0.02, v + a * 0.02]), self._t + 1
        hit = bool(self._x[0] >= 1.0)
        return self._x.copy(), 0.0, hit, self._t >= 150, {"hit": hit}


def _wall_f(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), -1)


def _wall_g(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((torch.zeros_like(x[..., 0]), torch.ones_like(x[..., 0])), -1).unsqueeze(-1)


WALL = Barrier(lambda x: 1.0 - x[..., 0], 2, (2.0, 2.0), name="wall")


def test_foreign_vector_env_with_explicit_system_and_state_fn() -> None:
    n = 5
    kwargs: dict[str, Any] = {"f": _wall_f, "g": _wall_g, "barriers": [WALL], "state_dim": 2}
    batched = VectorCBFSafetyFilter(
        SyncVectorEnv([WallEnv for _ in range(n)]), state_fn=lambda obs, infos: obs, **kwargs
    )
    singles = SyncVectorEnv(
        [lambda: CBFSafetyFilter(WallEnv(), state_fn=lambda obs, info: obs, **kwargs) for _ in range(n)]
    )
    batched.reset(seed=3)
    singles.reset(seed=3)
    for step in range(320):  # full throttle at the wall, through two autoresets
        actions = np.ones((n, 1), dtype=np.float32)
        out = batched.step(actions)
        _ = _same_step_foreign(out, singles.step(actions), step)
        assert not out[4].get("hit", np.zeros(n, bool)).any()


def _same_step_foreign(out: tuple, ref: tuple, step: int) -> None:
    np.testing.assert_array_equal(out[0], ref[0], err_msg=f"step {step}")
    filtered = ref[4].get("_cbf_status", np.zeros(len(out[2]), dtype=bool))
    for key in KEYS if filtered.any() else ():
        np.testing.assert_array_equal(out[4][key][filtered], ref[4][key][filtered], err_msg=key)


# --- errors ---------------------------------------------------------------------------------------------------------
def test_bad_envs_and_actions_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match=r"needs a gymnasium\.vector\.VectorEnv"):
        VectorCBFSafetyFilter(gym.make("SafeNav/Unicycle-v0"))  # type: ignore[arg-type]

    class Discrete(WallEnv):
        def __init__(self) -> None:
            super().__init__()
            self.action_space = spaces.Discrete(3)  # type: ignore[assignment]

    with pytest.raises(ValueError, match="1-D Box single_action_space"):
        VectorCBFSafetyFilter(SyncVectorEnv([Discrete]), f=_wall_f, g=_wall_g, barriers=[WALL], state_dim=2)
    with pytest.raises(ValueError, match="task model"):
        VectorCBFSafetyFilter(SyncVectorEnv([WallEnv]))
    with pytest.raises(ValueError, match="all of f, g and barriers"):
        VectorCBFSafetyFilter(SyncVectorEnv([WallEnv]), f=_wall_f)
    mixed = SyncVectorEnv(
        [lambda: gym.make("SafeNav/Unicycle-v0"), lambda: gym.make("SafeNav/Unicycle-v0", barrier_form="paper")]
    )
    with pytest.raises(ValueError, match="task models differ"):
        VectorCBFSafetyFilter(mixed)

    env = VectorCBFSafetyFilter(SyncVectorEnv([lambda: gym.make("SafeNav/Unicycle-v0") for _ in range(2)]))
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros((2, 1)))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(2))  # (N,) for a one-input env
    assert info["action_nominal"].shape == (2, 1)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 1\)"):
        env.step(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="finite; envs \\[1\\]"):
        env.step(np.array([[0.0], [np.nan]]))

    no_state = VectorCBFSafetyFilter(SyncVectorEnv([WallEnv]), f=_wall_f, g=_wall_g, barriers=[WALL], state_dim=2)
    with pytest.raises(ValueError, match="state_fn"):
        no_state.reset(seed=0)
