"""States the filter has no answer for never get the nominal input (issue 27 item 1).

Issue 27: a user's double integrator whose model is NaN beyond ``p = 0.9`` (a model outside its valid
range), pushed at full throttle at a wall at ``p = 1``, ended past the wall with the clipped nominal input and no
warning. Here: the default raises naming the state, ``"hold"`` applies the declared safe input, ``"least_violation"``
uses the finite conditions; the first such state of an episode warns; the batched filter, the single one and both
wrappers decide alike; backup conditions give the backup action if it is finite, else the safe action.
"""

from __future__ import annotations

import math
import re
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.vector import SyncVectorEnv

from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask
from wrappers import (
    BackupConditions,
    BackupSpec,
    Barrier,
    BatchSafetyFilter,
    CBFSafetyFilter,
    NonFiniteConditionError,
    SafetyFilter,
    SafetyFilterConfig,
    VectorCBFSafetyFilter,
)
from wrappers.cbf.qp import PATHS

torch.set_num_threads(1)

DT = 0.02
#: The user's model is valid (finite) for p < NAN_FROM only; the wall is at p = 1.
NAN_FROM = 0.9


def _nan_f(x: torch.Tensor) -> torch.Tensor:
    """``p_dot = v``, ``v_dot = -0.01 v sqrt(0.9 - p)`` (a drag table that ends at 0.9): NaN beyond ``p = 0.9``."""
    p, v = x[..., 0], x[..., 1]
    return torch.stack((v, -0.01 * v * torch.sqrt(NAN_FROM - p)), -1)


def _g(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((torch.zeros_like(x[..., 0]), torch.ones_like(x[..., 0])), -1).unsqueeze(-1)


def _f(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), -1)


WALL = Barrier(lambda x: 1.0 - x[..., 0], 2, (2.0, 2.0), name="wall")


def _wall_filter(**cfg: Any) -> SafetyFilter:
    return SafetyFilter(_nan_f, _g, [WALL], [-1.0], [1.0], SafetyFilterConfig(**cfg), state_dim=2)


def _push(flt: SafetyFilter, steps: int = 400, x0: tuple[float, float] = (0.0, 0.5)) -> tuple[np.ndarray, list[Any]]:
    """Full throttle at the wall on the true double integrator (Euler, ``DT``): the visited states and results."""
    x = np.array(x0)
    states, results = [x.copy()], []
    for _ in range(steps):
        u, res = flt.filter(x, np.array([1.0]))
        x = np.array([x[0] + DT * x[1], x[1] + DT * float(u[0])])
        states.append(x.copy())
        results.append(res)
    return np.array(states), results


def _nonfinite_warnings(record: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, RuntimeWarning) and "no answer" in str(w.message)]


# --- the double integrator ----------------------------------------------------------------------------------
def test_the_default_raises_naming_the_state_instead_of_crossing_the_wall() -> None:
    """Without a declared safe input the filter knows no safe input beyond p = 0.9: it raises, never applies +1."""
    for flt in (_wall_filter(), _wall_filter(nonfinite="raise")):
        assert flt.config.nonfinite_policy == "raise"
        x = np.array([0.0, 0.5])
        with pytest.raises(NonFiniteConditionError, match=r"x = \[0\.9\d*, .*\[wall\].*safe_action") as err:
            for _ in range(400):
                u, res = flt.filter(x, np.array([1.0]))
                assert res.status != "nonfinite_condition"
                x = np.array([x[0] + DT * x[1], x[1] + DT * float(u[0])])
        assert isinstance(err.value, RuntimeError)
        assert NAN_FROM <= err.value.state[0] < 1.0 and err.value.conditions == ("wall",)
        np.testing.assert_array_equal(err.value.state, x)


def test_hold_applies_the_safe_input_and_never_crosses_the_wall() -> None:
    flt = _wall_filter(safe_action=(-1.0,))  # "auto" with a safe input is "hold"
    assert flt.config.nonfinite_policy == "hold"
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        states, results = _push(flt)
    held = [r for r in results if r.status == "nonfinite_condition"]
    assert len(held) > 3, "the run must enter the model's invalid range several times"
    assert all(r.fallback == "safe_action" and r.filtered.tolist() == [-1.0] and r.infeasible for r in held)
    assert all(r.slack == math.inf and r.active for r in held)
    assert states[:, 0].max() < 1.0
    assert "clipped_nominal" not in {r.fallback for r in results}
    # One warning for the whole run (one episode): naming the state and the condition.
    texts = _nonfinite_warnings(record)
    assert len(texts) == 1 and re.search(r"x = \[0\.9\d*, .*conditions \[wall\] not finite.*'safe_action'", texts[0])
    # A new episode warns again.
    flt.reset_episode()
    with pytest.warns(RuntimeWarning, match="no answer"):
        _push(flt, 400)


def test_least_violation_uses_the_finite_conditions_only() -> None:
    """x_dot = u in the plane: the wall p <= 1 is finite everywhere, a second barrier NaN for p > 0.5."""
    f2 = lambda x: torch.zeros_like(x)  # noqa: E731
    g2 = lambda x: torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2)  # noqa: E731
    wall = Barrier(lambda x: 1.0 - x[..., 0], 1, 1.0, name="wall")
    odd = Barrier(lambda x: 1.0 - x[..., 1] - 0.1 * torch.sqrt(0.5 - x[..., 0]), 1, 1.0, name="odd")
    x, u_nom = np.array([0.8, 0.0]), np.array([1.0, 1.0])
    only_wall, _ = SafetyFilter(f2, g2, [wall], [-1, -1], [1, 1], state_dim=2).filter(x, u_nom)
    for mode in ("joint", "sequential"):
        flt = SafetyFilter(
            f2, g2, [wall, odd], [-1, -1], [1, 1], SafetyFilterConfig(nonfinite="least_violation", mode=mode),
            state_dim=2,
        )  # fmt: skip
        with pytest.warns(RuntimeWarning, match=r"conditions \[odd\] not finite"):
            u, res = flt.filter(x, u_nom)
        assert (res.status, res.fallback, res.infeasible) == ("nonfinite_condition", "least_violation", True)
        np.testing.assert_allclose(u, only_wall, atol=1e-12)
        np.testing.assert_allclose(u, [0.2, 1.0], atol=1e-12)  # -u0 + (1 - 0.8) >= 0
    # Nothing finite (the single wall): the safe input if declared, else raise.
    with pytest.raises(NonFiniteConditionError, match="finite conditions give no input"):
        _push(_wall_filter(nonfinite="least_violation"))
    with pytest.warns(RuntimeWarning, match="no answer"):
        states, results = _push(_wall_filter(nonfinite="least_violation", safe_action=(-0.5,)))
    assert {r.fallback for r in results if r.status == "nonfinite_condition"} == {"safe_action"}
    assert states[:, 0].max() < 1.0


def test_every_solver_failing_is_never_the_clipped_nominal(monkeypatch: pytest.MonkeyPatch) -> None:
    """Status ``"fallback"`` (no solver had an answer) takes the same policy as a non-finite condition."""
    fail = PATHS.index("fallback")
    for cfg, expect in (({}, None), ({"safe_action": (-1.0,)}, [-1.0])):
        flt = _wall_filter(**cfg)

        def solve_rows(a: np.ndarray, b: np.ndarray, ref: np.ndarray, slack: bool = True) -> tuple[Any, ...]:
            n = a.shape[0]
            return np.clip(ref, -1.0, 1.0), np.full(n, fail, np.int8), np.ones(n, bool)

        monkeypatch.setattr(flt._qp, "solve_rows", solve_rows)
        if expect is None:
            with pytest.raises(NonFiniteConditionError, match="every solver failed"):
                flt.filter(np.array([0.5, 0.5]), np.array([1.0]))
            continue
        with pytest.warns(RuntimeWarning, match="status 'fallback'"):
            u, res = flt.filter(np.array([0.5, 0.5]), np.array([1.0]))
        assert u.tolist() == expect and (res.status, res.fallback) == ("fallback", "safe_action")


def test_the_config_and_the_filter_check_the_policy_and_the_safe_input() -> None:
    for bad, match in (
        ({"nonfinite": "ignore"}, "nonfinite must be"),
        ({"nonfinite": "hold"}, "needs a safe_action"),
        ({"nonfinite": "raise", "safe_action": (0.0,)}, "never applied"),
        ({"safe_action": (math.nan,)}, "finite numbers"),
        ({"safe_action": ()}, "finite numbers"),
        ({"safe_action": "0"}, "finite numbers"),
    ):
        with pytest.raises(ValueError, match=match):
            SafetyFilterConfig(**bad)  # type: ignore[arg-type]
    assert SafetyFilterConfig(safe_action=[0, 1]).safe_action == (0.0, 1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="safe_action must have 1 entries"):
        _wall_filter(safe_action=(0.0, 0.0))
    with pytest.raises(ValueError, match="inside the input box"):
        _wall_filter(safe_action=(-2.0,))


# --- the batched filter and the single one ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cfg",
    [
        {"safe_action": (-1.0,)},
        {"nonfinite": "least_violation", "safe_action": (-0.5,)},
        {"safe_action": (-1.0,), "mode": "sequential"},
        {"nonfinite": "least_violation", "safe_action": (0.25,), "mode": "sequential"},
    ],
)
def test_batched_and_single_filters_decide_alike(cfg: dict[str, Any]) -> None:
    speed = Barrier(lambda x: 1.5 - x[..., 1] ** 2 - 0.1 * x[..., 0], 1, 1.0, name="speed")  # finite where f is
    single = SafetyFilter(_nan_f, _g, [WALL, speed], [-1.0], [1.0], SafetyFilterConfig(**cfg), state_dim=2)
    rng = np.random.default_rng(0)
    xs = np.c_[rng.uniform(0.5, 1.1, 60), rng.uniform(-1.0, 1.0, 60)]
    us = rng.uniform(-2.0, 2.0, (60, 1))
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        u_b, res = BatchSafetyFilter(single).filter(xs, us)
    texts = _nonfinite_warnings(record)
    assert len(texts) == 1 and "episode key" in texts[0]
    assert np.all(np.isfinite(u_b)) and "clipped_nominal" not in set(res.fallback)
    assert (res.status == "nonfinite_condition").sum() == (xs[:, 0] > NAN_FROM).sum() > 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for i in range(xs.shape[0]):
            u_s, one = single.filter(xs[i], us[i])
            item = res.item(i)
            np.testing.assert_allclose(u_b[i], u_s, atol=1e-9, err_msg=f"state {xs[i].tolist()}")
            assert (item.status, item.fallback, item.infeasible, item.active) == (
                one.status,
                one.fallback,
                one.infeasible,
                one.active,
            ), xs[i].tolist()
            if item.status == "nonfinite_condition":
                assert item.fallback in ("safe_action", "least_violation") and item.slack == one.slack == math.inf


def test_the_batched_filter_raises_where_the_single_one_does() -> None:
    single = _wall_filter()
    xs = np.array([[0.2, 0.1], [0.95, 0.1]])
    with pytest.raises(NonFiniteConditionError, match=r"x = \[0\.95, 0\.1\]") as err:
        BatchSafetyFilter(single).filter(xs, np.ones((2, 1)))
    with pytest.raises(NonFiniteConditionError) as err_single:
        single.filter(xs[1], np.ones(1))
    assert str(err.value) == str(err_single.value)
    with pytest.raises(ValueError, match="keys must be"):
        BatchSafetyFilter(single).filter(xs, np.ones((2, 1)), keys=[0])


# --- the wrappers: once per episode -----------------------------------------------------------------------------------
class NearWallEnv(gym.Env[np.ndarray, np.ndarray]):
    """The double integrator starting in front of the wall; 250 steps per episode; the state is the observation."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._x, self._t = np.zeros(2), 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._x, self._t = np.array([self.np_random.uniform(0.4, 0.7), self.np_random.uniform(0.0, 0.4)]), 0
        return self._x.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1, 1))
        p, v = self._x
        self._x, self._t = np.array([p + v * DT, v + a * DT]), self._t + 1
        hit = bool(self._x[0] >= 1.0)
        return self._x.copy(), 0.0, hit, self._t >= 250, {"hit": hit}


_SYSTEM: dict[str, Any] = {"f": _nan_f, "g": _g, "barriers": [WALL], "state_dim": 2}


def test_the_wrapper_holds_and_warns_once_per_episode() -> None:
    env = CBFSafetyFilter(NearWallEnv(), state_fn=lambda obs, info: obs, config=SafetyFilterConfig(safe_action=(-1.0,)),
                          **_SYSTEM)  # fmt: skip
    for ep in range(2):
        env.reset(seed=ep)
        held = 0
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            for _ in range(250):
                _, _, term, trunc, info = env.step(np.array([1.0], dtype=np.float32))
                assert not info["hit"] and info["cbf_fallback"] != "clipped_nominal"
                if info["cbf_status"] == "nonfinite_condition":
                    held += 1
                    assert info["cbf_fallback"] == "safe_action" and info["action_filtered"].tolist() == [-1.0]
                    assert info["cbf_infeasible"]
                if term or trunc:
                    break
        assert held > 1 and len(_nonfinite_warnings(record)) == 1, (ep, held)


def test_the_wrapper_raises_by_default() -> None:
    env = CBFSafetyFilter(NearWallEnv(), state_fn=lambda obs, info: obs, **_SYSTEM)
    env.reset(seed=0)
    with pytest.raises(NonFiniteConditionError, match=r"x = \[0\.9"):
        for _ in range(250):
            _, _, _, _, info = env.step(np.array([1.0], dtype=np.float32))
            assert not info["hit"]


def test_the_vector_wrapper_warns_once_per_env_episode_and_equals_the_single_wrapper() -> None:
    n, cfg = 3, SafetyFilterConfig(safe_action=(-1.0,))
    batched = VectorCBFSafetyFilter(
        SyncVectorEnv([NearWallEnv for _ in range(n)]), state_fn=lambda obs, infos: obs, config=cfg, **_SYSTEM
    )
    single = lambda: CBFSafetyFilter(NearWallEnv(), state_fn=lambda obs, info: obs, config=cfg, **_SYSTEM)  # noqa: E731
    singles = SyncVectorEnv([single for _ in range(n)])
    batched.reset(seed=5)
    singles.reset(seed=5)
    episode = np.zeros(n, dtype=int)
    seen: set[tuple[int, int]] = set()  # (env, episode) with a state without an answer
    warned: list[tuple[int, int]] = []
    for step in range(520):  # two episodes each, through an autoreset
        actions = np.ones((n, 1), dtype=np.float32)
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            out = batched.step(actions)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the single wrappers' own (their key is always 0)
            ref = singles.step(actions)
        np.testing.assert_array_equal(out[0], ref[0], err_msg=f"step {step}")
        info, ref_info = out[4], ref[4]
        mask = ref_info.get("_cbf_fallback", np.zeros(n, dtype=bool))
        np.testing.assert_array_equal(info["_cbf_fallback"], mask)
        for key in ("cbf_fallback", "cbf_status", "action_filtered") if mask.any() else ():
            np.testing.assert_array_equal(info[key][mask], ref_info[key][mask], err_msg=f"{key} step {step}")
        hold = mask & (info["cbf_status"] == "nonfinite_condition")
        assert set(info["cbf_fallback"][hold]) <= {"safe_action"}
        seen |= {(int(k), int(episode[k])) for k in np.flatnonzero(hold)}
        for text in _nonfinite_warnings(record):
            warned += [(int(k), int(episode[int(k)])) for k in re.findall(r"episode key (\d+)", text)]
        assert not info.get("hit", np.zeros(n, bool)).any()
        episode += np.logical_or(out[2], out[3])
    assert len(seen) >= n and sorted(warned) == sorted(seen)


# --- backup conditions: the backup action if it is finite, else the safe input -------------------------------------
def _brake(valid_from: float | None) -> BackupSpec:
    """Brake smoothly; with ``valid_from`` the controller (and so the rollout) is NaN beyond that position."""

    def controller(x: torch.Tensor) -> torch.Tensor:
        u = -torch.tanh(x[..., 1:2] / 0.1)
        return u if valid_from is None else u * (1.0 + 1e-9 * torch.sqrt(valid_from - x[..., 0:1]))

    return BackupSpec(controller=controller, safety=lambda x: 1.0 - x[..., 0], terminal=lambda x: 0.01 - x[..., 1],
                      dt=DT, steps=40, sample_every=5, alpha=5.0)  # fmt: skip


@pytest.mark.parametrize("backend", ["compiled", "torch"])
def test_backup_conditions_apply_the_backup_action_where_it_is_finite(backend: str) -> None:
    """A NaN model beyond 0.9 makes the rollout non-finite; the braking backup is finite there: it is applied."""
    cond = BackupConditions(_nan_f, _g, _brake(None), 2, 1, [-1.0], [1.0], backend=backend)  # type: ignore[arg-type]
    flt = SafetyFilter(None, None, [], [-1.0], [1.0], conditions=cond)
    assert flt.config.nonfinite_policy == "raise"  # the backup answers first
    x = np.array([0.95, 0.3])
    with pytest.warns(RuntimeWarning, match=r"x = \[0\.95, 0\.3\].*'backup'"):
        u, res = flt.filter(x, np.array([1.0]))
    assert (res.status, res.fallback, res.infeasible) == ("nonfinite_condition", "backup", True)
    np.testing.assert_allclose(u, -np.tanh(3.0), atol=1e-12)
    u_b, res_b = BatchSafetyFilter(flt).filter(np.array([x, [0.0, 0.1]]), np.array([[1.0], [1.0]]))
    assert res_b.fallback[0] == "backup" and res_b.status[0] == "nonfinite_condition"
    np.testing.assert_allclose(u_b[0], u, atol=1e-12)


@pytest.mark.parametrize("backend", ["compiled", "torch"])
def test_a_non_finite_backup_action_gets_the_safe_input_or_raises(backend: str) -> None:
    spec = _brake(NAN_FROM)
    cond = BackupConditions(_f, _g, spec, 2, 1, [-1.0], [1.0], backend=backend)  # type: ignore[arg-type]
    x = np.array([0.95, 0.3])
    assert np.isnan(cond.raw_backup_action(x[None])).all() and np.isfinite(cond.backup_action(x)).all()
    with pytest.raises(NonFiniteConditionError, match=r"x = \[0\.95, 0\.3\]"):
        SafetyFilter(None, None, [], [-1.0], [1.0], conditions=cond).filter(x, np.array([1.0]))
    flt = SafetyFilter(None, None, [], [-1.0], [1.0], SafetyFilterConfig(safe_action=(-1.0,)), conditions=cond)
    with pytest.warns(RuntimeWarning, match="no answer"):
        u, res = flt.filter(x, np.array([1.0]))
    assert u.tolist() == [-1.0] and res.fallback == "safe_action" and res.status == "nonfinite_condition"
    with pytest.warns(RuntimeWarning, match="no answer"):
        u_b, res_b = BatchSafetyFilter(flt).filter(np.array([[0.0, 0.1], x]), np.ones((2, 1)))
    first = flt.filter(np.array([0.0, 0.1]), np.ones(1))[1]
    assert u_b[1].tolist() == [-1.0] and list(res_b.fallback) == [first.fallback, "safe_action"]


def test_a_backup_action_that_is_not_finite_at_a_finite_state_is_not_applied() -> None:
    """A user's evaluator with finite, infeasible conditions and a NaN backup action: ``nonfinite_backup``."""

    class Evaluator:
        m, nx, backend = 1, 2, "custom"

        def __call__(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return np.array([1.0]), np.array([-5.0]), np.array([[1.0]])  # u >= 5: infeasible in [-1, 1]

        def backup_action(self, x: np.ndarray) -> np.ndarray:
            return np.array([math.nan])

    for cfg, want in (({"safe_action": (0.5,)}, ("safe_action", [0.5])), ({"nonfinite": "least_violation"}, None)):
        flt = SafetyFilter(None, None, [], [-1.0], [1.0], SafetyFilterConfig(**cfg), conditions=Evaluator())
        with pytest.warns(RuntimeWarning, match="status 'nonfinite_backup'"):
            u, res = flt.filter(np.zeros(2), np.array([0.0]))
        assert res.status == "nonfinite_backup" and res.infeasible
        if want is not None:
            assert (res.fallback, u.tolist()) == want
        else:
            assert res.fallback == "least_violation" and u.tolist() == [1.0]  # the least-violating bound


def test_the_safe_nav_default_filters_are_unaffected() -> None:
    """The backup-set filters of the shipped tasks keep their policy-free path: no safe input needed, no warning."""
    for task in (UnicycleTask(), QuadrotorRoomTask()):
        lo, hi = task.u_low.numpy(), task.u_high.numpy()
        spec = task.backup_spec()
        assert spec is not None
        flt = SafetyFilter(None, None, [], lo, hi, conditions=BackupConditions(task.f, task.g, spec, task.nx, task.nu,
                                                                                lo, hi))  # fmt: skip
        rng = np.random.default_rng(0)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            for _ in range(20):
                x = task.sample_certified_state(rng) if hasattr(task, "sample_certified_state") else None
                if x is None:
                    break
                _, res = flt.filter(x, rng.uniform(lo, hi))
                assert res.status != "nonfinite_condition" and res.fallback in ("none", "backup")
