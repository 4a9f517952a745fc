"""The comparison's method table: per-method tuned planner settings."""

from __future__ import annotations

import pytest

from agents.harness.comparison import TUNED, build, parse_method

UNICYCLE = "SafeNav/Unicycle-v0"
QUADROTOR = "SafeNav/QuadrotorRoom-v0"


def _penalty(method: str, env_id: str, **overrides: float) -> tuple[float | None, float]:
    agent, env = build(parse_method(method), env_id, agent_overrides=overrides or None)
    env.close()
    return agent.config.penalty_weight, agent.cost.weight  # type: ignore[attr-defined]


def test_tuned_settings_reach_their_method_only() -> None:
    tuned = TUNED[(UNICYCLE, "GMPC-CBF")]["penalty_weight"]
    assert _penalty("GMPC-CBF", UNICYCLE) == (tuned, tuned)
    # The same planner unfiltered, and the other task, keep the task default.
    weight, used = _penalty("GMPC", UNICYCLE)
    assert weight is None and used != tuned
    assert _penalty("GMPC-CBF", QUADROTOR)[0] is None


def test_explicit_overrides_win_over_tuned_settings() -> None:
    assert _penalty("GMPC-CBF", UNICYCLE, penalty_weight=3.0) == (3.0, 3.0)


@pytest.mark.parametrize("key", sorted(TUNED))
def test_tuned_entries_name_real_methods_and_fields(key: tuple[str, str]) -> None:
    env_id, name = key
    assert parse_method(name).name == name
    agent, env = build(parse_method(name), env_id)  # raises on an unknown config field
    env.close()
    for field, value in TUNED[key].items():
        assert getattr(agent.config, field) == value  # type: ignore[attr-defined]


def test_integral_float_overrides_set_counts_and_others_are_refused() -> None:
    # The sweep parses every value as a float.
    agent, env = build(parse_method("GMPC-CBF"), UNICYCLE, agent_overrides={"max_iterations": 8.0})
    env.close()
    assert agent.config.max_iterations == 8 and isinstance(agent.config.max_iterations, int)  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match=r"max_iterations must be an int >= 0, got 8\.5"):
        build(parse_method("GMPC"), UNICYCLE, agent_overrides={"max_iterations": 8.5})
    with pytest.raises(ValueError, match=r"samples must be an int >= 1, got 2\.5"):
        build(parse_method("MPPI"), UNICYCLE, agent_overrides={"samples": 2.5})
