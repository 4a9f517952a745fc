"""SafetyFilterConfig.backup_alpha / backup_tightening: the backup conditions' gain and tightening set on the filter."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import safe_nav_envs  # noqa: F401  (registers the envs)
from safe_nav_envs.tasks.unicycle import UnicycleTask
from wrappers import CBFSafetyFilter, SafetyFilterConfig, VectorCBFSafetyFilter
from wrappers.cbf.filter import SafetyFilter

#: 2 cm right of the head-on line, heading at the obstacle (tests/wrappers/cbf/test_backup_choice.py solves
#: its circles by hand: the left turn's circle clears the obstacle by +0.00625 m, the right one's by
#: +0.02757 m, before the task's 0.01 m tightening).
_X = np.array([-0.42, -0.02, 0.0])


def _filter(config: SafetyFilterConfig | None) -> SafetyFilter:
    env = gym.make("SafeNav/Unicycle-v0")
    flt = CBFSafetyFilter(env, config=config).filter
    env.close()
    return flt


def test_the_tightening_shifts_every_certificate_by_the_difference_and_the_conditions_by_alpha_times_it() -> None:
    """Continuous conditions ``a = dh/dx f + alpha h``: ``h`` rises by ``0.01 - t``, ``a`` by ``alpha (0.01 - t)``."""
    task = UnicycleTask()
    assert task.BACKUP_TIGHTENING == 0.01 and task.BACKUP_ALPHA == 10.0
    h0, a0, b0 = _filter(None).conditions(_X)
    for t in (0.0, 0.004, 0.02):
        h, a, b = _filter(SafetyFilterConfig(backup_tightening=t)).conditions(_X)
        np.testing.assert_allclose(h - h0, 0.01 - t, atol=1e-12)
        np.testing.assert_allclose(a - a0, 10.0 * (0.01 - t), atol=1e-12)
        np.testing.assert_allclose(b, b0, atol=1e-12)
    # The terminal row is the right circle's clearance by hand, less the tightening.
    h, _, _ = _filter(SafetyFilterConfig(backup_tightening=0.0)).conditions(_X)
    assert h[2] == pytest.approx(0.0275738457, abs=1e-9)


def test_the_gain_scales_the_conditions_offset_only() -> None:
    """``a = dh/dx f + alpha h``: alpha 10 -> 3 changes ``a`` by ``-7 h``; ``h`` and ``b`` stay."""
    h0, a0, b0 = _filter(None).conditions(_X)
    h, a, b = _filter(SafetyFilterConfig(backup_alpha=3.0)).conditions(_X)
    np.testing.assert_allclose(h, h0, atol=1e-12)
    np.testing.assert_allclose(a - a0, (3.0 - 10.0) * h0, atol=1e-12)
    np.testing.assert_allclose(b, b0, atol=1e-12)


def test_without_the_tightening_the_left_turn_is_kept_where_its_circle_clears_the_obstacle() -> None:
    """The left circle clears by +0.00625 m: certified at tightening 0 (the nominal left turn passes), not at 0.01."""
    default, untightened = _filter(None), _filter(SafetyFilterConfig(backup_tightening=0.0))
    u, res = default.filter(_X, np.array([4.0]))
    assert u.tolist() == [-4.0] and res.status == "backup"
    u, res = untightened.filter(_X, np.array([4.0]))
    assert u.tolist() == [4.0] and res.status == "certified_nominal"


def test_an_explicit_backup_set_and_the_vector_filter_take_them_too() -> None:
    task = UnicycleTask()
    spec = task.make_backup_spec()
    env = gym.make("SafeNav/Unicycle-v0")
    explicit = CBFSafetyFilter(
        env, backup_set=spec, state_dim=3, config=SafetyFilterConfig(backup_tightening=0.0, backup_alpha=3.0)
    ).filter
    plain = CBFSafetyFilter(env, backup_set=spec, state_dim=3).filter
    env.close()
    h0, a0, _ = plain.conditions(_X)
    h, a, _ = explicit.conditions(_X)
    np.testing.assert_allclose(h - h0, 0.01, atol=1e-12)
    np.testing.assert_allclose(a, a0 + 3.0 * h - 10.0 * h0, atol=1e-12)
    venv = gym.make_vec("SafeNav/Unicycle-v0", num_envs=2)
    vec = VectorCBFSafetyFilter(venv, config=SafetyFilterConfig(backup_tightening=0.0))
    h, _, _ = vec.filter.conditions(_X[None])  # the batched filter: (N, nx) -> h (N, m)
    venv.close()
    np.testing.assert_allclose(h[0], _filter(SafetyFilterConfig(backup_tightening=0.0)).conditions(_X)[0], atol=1e-12)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("backup_alpha", 0.0),
        ("backup_alpha", -1.0),
        ("backup_alpha", math.inf),
        ("backup_alpha", True),
        ("backup_tightening", -1e-3),
        ("backup_tightening", math.nan),
        ("backup_tightening", "0.01"),
    ],
)
def test_a_bad_value_is_refused_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        SafetyFilterConfig(**{field: value})  # type: ignore[arg-type]
