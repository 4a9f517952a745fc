"""The comparison's methods: parsing, per-task method overrides from the task profiles, build."""

from __future__ import annotations

import pytest

import safe_nav_envs
from agents.harness.comparison import build, method_names, methods_for, parse_method

UNICYCLE = "SafeNav/Unicycle-v0"
QUADROTOR = "SafeNav/QuadrotorRoom-v0"


def _penalty(method: str, env_id: str, **overrides: float) -> tuple[float | None, float]:
    agent, env = build(parse_method(method), env_id, agent_overrides=overrides or None)
    env.close()
    return agent.config.penalty_weight, agent.cost.weight  # type: ignore[attr-defined]


OVERRIDES = [(p.id, name) for p in safe_nav_envs.profiles() for name in p.method_overrides]


def test_tuned_settings_reach_their_method_only() -> None:
    tuned = safe_nav_envs.get_profile(UNICYCLE).method_overrides["GMPC-CBF"]["penalty_weight"]
    assert _penalty("GMPC-CBF", UNICYCLE) == (tuned, tuned)
    # The same planner unfiltered, and the other task, keep the task default.
    weight, used = _penalty("GMPC", UNICYCLE)
    assert weight is None and used != tuned
    assert _penalty("GMPC-CBF", QUADROTOR)[0] is None


def test_explicit_overrides_win_over_tuned_settings() -> None:
    assert _penalty("GMPC-CBF", UNICYCLE, penalty_weight=3.0) == (3.0, 3.0)


@pytest.mark.parametrize("key", OVERRIDES)
def test_tuned_entries_name_real_methods_and_fields(key: tuple[str, str]) -> None:
    env_id, name = key
    assert parse_method(name).name == name
    agent, env = build(parse_method(name), env_id)  # raises on an unknown config field
    env.close()
    for field, value in safe_nav_envs.get_profile(env_id).method_overrides[name].items():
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


def test_parse_method_names() -> None:
    assert parse_method("sac-shielded-cbf") == parse_method("SAC-shielded-CBF")
    m = parse_method("sac-shielded-cbf")
    assert (m.name, m.agent, m.filtered, m.shielded) == ("SAC-shielded-CBF", "sac", True, True)
    assert parse_method("random-cbf").name == "random-CBF" and parse_method("random").agent == "random"
    assert all(parse_method(n).name == n for n in method_names())
    with pytest.raises(ValueError, match="only RL policies"):
        parse_method("GMPC-shielded")
    with pytest.raises(ValueError, match="unknown method"):
        parse_method("gmpc-mppi")


def test_nominal_methods_build_and_unknown_agents_are_named() -> None:
    agent, env = build(parse_method("hold_random-CBF"), "quadrotor")
    assert agent.config.controller == "hold_random"  # type: ignore[attr-defined]
    env.close()
    with pytest.raises(ValueError, match=r"unknown agent 'hold_random' for SafeNav/Unicycle-v0; known: gmpc, mppi"):
        build(parse_method("hold_random"), "unicycle")


def test_methods_for_keeps_planners_and_shipped_policies() -> None:
    names = [m.name for m in methods_for(safe_nav_envs.get_profile("unicycle"))]
    assert names[:4] == ["GMPC", "MPPI", "MPPI-CBF", "GMPC-CBF"] and "SAC-shielded-CBF" in names
