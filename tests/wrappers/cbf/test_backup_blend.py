"""``SafetyFilterConfig.backup_blend``: where the backup action would replace the QP's input, the first certified blend.

The blends ``u_b + t (u_qp - u_b)`` are verified as the QP's input is, so the guarantee is the verification's;
what changes is how much of the wanted input survives a state where the QP's own input is not certified.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
from wrappers import BatchSafetyFilter, CBFSafetyFilter, SafetyFilterConfig
from wrappers.cbf.filter import SafetyFilter


def _filter(env_id: str, config: SafetyFilterConfig | None = None) -> tuple[SafetyFilter, object]:
    env = gym.make(env_id)
    return CBFSafetyFilter(env, config=config).filter, env.unwrapped.task  # type: ignore[attr-defined]


def _decide(flt: SafetyFilter, wanted: list[float], infeasible: list[bool], status: list[str]) -> tuple:
    """``apply_backup`` of 1-D inputs with a known certificate: an input is certified iff ``u <= 0.3``; backup ``0``."""
    n = len(wanted)
    x = np.zeros((n, flt.nx))
    u = np.array(wanted, dtype=np.float64).reshape(n, 1)
    st = np.array(status, dtype=object)
    inf = np.array(infeasible)
    fb = np.array(["none"] * n, dtype=object)
    calls: list[int] = []

    def accepts(xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        calls.append(len(xs))
        return us[:, 0] <= 0.3

    flt.apply_backup(x, u, st, inf, fb, accepts, lambda xs: np.zeros((len(xs), 1)))
    return u[:, 0].tolist(), st.tolist(), fb.tolist(), calls


def test_the_first_certified_blend_replaces_the_backup_action_known_answer() -> None:
    """QP inputs 1.0, 0.5, 1.6 uncertified (``> 0.3``), backup 0: the blends 0.5 t / 0.25 t give 0.25, 0.25, backup."""
    flt, _ = _filter("SafeNav/Unicycle-v0")
    assert flt.config.backup_blend == (0.5, 0.25) and float(flt.u_high[0]) >= 1.6
    u, status, fallback, calls = _decide(flt, [1.0, 0.5, 1.6, 0.2], [False] * 4, ["solved"] * 4)
    # row 0: 0.5 rejected, 0.25 taken; row 1: 0.25 taken at t = 0.5; row 2: 0.8 and 0.4 rejected; row 3 certified
    assert u == pytest.approx([0.25, 0.25, 0.0, 0.2], abs=1e-7)  # rounded to the action space's float32
    assert fallback == ["blend", "blend", "backup", "none"]
    assert status == ["uncertified", "uncertified", "uncertified", "solved"]
    assert calls == [4, 3, 2]  # the verification of the QP's inputs, then one call per t for the rows left


def test_an_infeasible_state_blends_towards_its_least_violating_input_and_a_nan_one_does_not() -> None:
    flt, _ = _filter("SafeNav/Unicycle-v0")
    u, status, fallback, _ = _decide(flt, [0.4, float("nan")], [True, True], ["slack", "fallback"])
    assert u == pytest.approx([0.2, 0.0], abs=1e-7)
    assert fallback == ["blend", "backup"] and status == ["backup", "backup"]


def test_no_blends_is_the_backup_action_itself() -> None:
    flt, _ = _filter("SafeNav/Unicycle-v0", SafetyFilterConfig(backup_blend=()))
    u, _, fallback, calls = _decide(flt, [1.0, 0.5], [False, False], ["solved", "solved"])
    assert u == [0.0, 0.0] and fallback == ["backup", "backup"] and calls == [2]


@pytest.mark.parametrize("env_id", ["SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"])
def test_the_closed_loop_with_blends_stays_certified_under_nominals_nobody_designed(env_id: str) -> None:
    """200 certified starts of the stress box, 30 steps of uniform-random inputs: every state safe, every blend's
    next state certified, and the blends were exercised. On the unicycle every visited state is certified; on the
    quadrotor a state one step along a certified backup trajectory may miss its (not invariant) wall rows by the
    drift travelled, and the backup is applied again (DECISIONS.md#quadrotor-backups)."""
    flt, task = _filter(env_id)
    batch = BatchSafetyFilter(flt)
    rng = np.random.default_rng(11)
    low, high = task.certified_box()  # type: ignore[attr-defined]
    cert = task.certifier()  # type: ignore[attr-defined]
    x = rng.uniform(low, high, (6000, task.nx))  # type: ignore[attr-defined]
    x = x[cert.lowest(x) >= 0][:200]
    assert len(x) == 200
    blended = 0
    u_low, u_high = task.u_low.numpy(), task.u_high.numpy()  # type: ignore[attr-defined]
    for _ in range(30):
        u_nom = rng.uniform(u_low, u_high, (len(x), task.nu))  # type: ignore[attr-defined]
        u, res = batch.filter(x, u_nom)
        rows = np.flatnonzero(res.fallback == "blend")
        blended += rows.size
        if rows.size:
            u_b = np.clip(flt.backup_actions(x[rows]), u_low, u_high)
            assert (np.abs(u[rows] - u_b) > 0).any(axis=1).all()  # not the backup action
        x = task.step(torch.as_tensor(x), torch.as_tensor(u)).numpy()  # type: ignore[attr-defined]
        assert (cert.lowest(x[rows]) >= 0).all()
        if env_id == "SafeNav/Unicycle-v0":
            assert (cert.lowest(x) >= 0).all()
        assert (task.safety(torch.as_tensor(x)).numpy() > 0).all()  # type: ignore[attr-defined]
    assert blended > 0


@pytest.mark.parametrize(
    ("blend", "match"),
    [
        ((0.25, 0.5), "strictly decreasing"),
        ((1.0,), "strictly decreasing"),
        ((0.0,), "strictly decreasing"),
        ((float("nan"),), "strictly decreasing"),
        ((True,), "tuple of numbers"),
        (0.5, "tuple of numbers"),
    ],
)
def test_a_bad_blend_ladder_is_a_clear_error(blend: object, match: str) -> None:
    with pytest.raises(ValueError, match=f"backup_blend must be .*{match}"):
        SafetyFilterConfig(backup_blend=blend)  # type: ignore[arg-type]


def test_a_list_is_stored_as_a_tuple_of_floats() -> None:
    assert SafetyFilterConfig(backup_blend=[0.5, 0.125]).backup_blend == (0.5, 0.125)  # type: ignore[arg-type]
