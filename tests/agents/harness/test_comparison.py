"""The comparison's methods: parsing, per-task method overrides from the task profiles, build, the filter table."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import pytest

import safe_nav_envs
from agents.harness.comparison import (
    DEFAULT_METHODS,
    Method,
    build,
    method_names,
    methods_for,
    parse_method,
    run_comparison,
)
from agents.harness.experiments import experiment_for
from agents.harness.summary import Summary
from agents.harness.tables import filter_change_markdown, filter_pairs, write_filter_change_csv
from wrappers import CBFSafetyFilter

UNICYCLE = "SafeNav/Unicycle-v0"
QUADROTOR = "SafeNav/QuadrotorRoom-v0"


def _penalty(method: str, env_id: str, **overrides: float) -> tuple[float | None, float]:
    agent, env = build(parse_method(method), env_id, agent_overrides=overrides or None)
    env.close()
    return agent.config.penalty_weight, agent.cost.weight  # type: ignore[attr-defined]


OVERRIDES = [(p.id, name) for p in safe_nav_envs.profiles() for name in experiment_for(p).method_overrides]


def _penalty_on(method: str, env_id: str) -> tuple[str, str]:
    agent, env = build(parse_method(method), env_id)
    env.close()
    return agent.config.penalty_on, agent.cost.penalty_on  # type: ignore[attr-defined]


def _smoothing(method: str, env_id: str) -> tuple[float, float]:
    agent, env = build(parse_method(method), env_id)
    env.close()
    return agent.config.cost_smoothing, agent.cost.cost_smoothing  # type: ignore[attr-defined]


def test_tuned_settings_reach_their_method_only() -> None:
    tuned = experiment_for(QUADROTOR).method_overrides["GMPC-CBF"]["cost_smoothing"]
    assert tuned == 1e-2
    for method in ("GMPC", "GMPC-CBF", "GMPC-HOCBF"):  # a -HOCBF row starts from its -CBF twin's entry
        assert _smoothing(method, QUADROTOR) == (tuned, tuned)
    # The other task keeps the exact cost; its GMPC rows have a stronger penalty than the profile's, and its
    # GMPC-HOCBF an entry of its own on top (a weaker one); the quadrotor's GMPC rows keep the profile's.
    assert _smoothing("GMPC-CBF", UNICYCLE) == (0.0, 0.0)
    unicycle = experiment_for(UNICYCLE).method_overrides
    tuned_weight = unicycle["GMPC-CBF"]["penalty_weight"]
    assert tuned_weight == unicycle["GMPC"]["penalty_weight"] != safe_nav_envs.get_profile(UNICYCLE).penalty_weight
    assert _penalty("GMPC", UNICYCLE) == _penalty("GMPC-CBF", UNICYCLE) == (tuned_weight, tuned_weight)
    hocbf = unicycle["GMPC-HOCBF"]["penalty_weight"]
    assert hocbf != tuned_weight and _penalty("GMPC-HOCBF", UNICYCLE) == (hocbf, hocbf)
    assert _penalty("GMPC-CBF", QUADROTOR)[0] is None
    assert _penalty("MPPI-CBF", UNICYCLE)[0] is None  # a tuned GMPC leaves MPPI alone


def test_explicit_overrides_win_over_tuned_settings() -> None:
    assert _penalty("GMPC-CBF", UNICYCLE, penalty_weight=3.0) == (3.0, 3.0)


@pytest.mark.parametrize("key", OVERRIDES)
def test_tuned_entries_name_real_methods_and_fields(key: tuple[str, str]) -> None:
    env_id, name = key
    assert parse_method(name).name == name
    agent, env = build(parse_method(name), env_id)  # raises on an unknown config field
    env.close()
    for field, value in experiment_for(env_id).method_overrides[name].items():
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
    assert names[:6] == ["GMPC", "MPPI", "MPPI-HOCBF", "GMPC-HOCBF", "MPPI-CBF", "GMPC-CBF"]
    assert "SAC-shielded-CBF" in names and "SAC-shielded-HOCBF" in names


def test_hocbf_names_parse_and_round_trip_through_their_slug() -> None:
    m = parse_method("sac-shielded-hocbf")
    assert (m.name, m.agent, m.filtered, m.shielded, m.explicit_barriers) == (
        "SAC-shielded-HOCBF",
        "sac",
        True,
        True,
        True,
    )
    assert m.slug == "sac-shielded-hocbf" and m.overrides_name == "SAC-shielded-CBF"
    assert parse_method("random-HOCBF") == Method("random-HOCBF", "random", True, explicit_barriers=True)
    cbf = parse_method("GMPC-CBF")
    assert not cbf.explicit_barriers and cbf.overrides_name == "GMPC-CBF"
    names = method_names()
    assert {"GMPC-HOCBF", "MPPI-HOCBF", "PPO-shielded-HOCBF", "hold_random-HOCBF"} <= set(names)
    for name in names:
        method = parse_method(name)
        assert method.name == name and parse_method(method.slug) == method
    assert len({parse_method(n).slug for n in names}) == len(names)
    # Each -HOCBF name sits right before its -CBF twin.
    for i, name in enumerate(names):
        if name.endswith("-HOCBF"):
            assert names[i + 1] == parse_method(name).overrides_name
    with pytest.raises(ValueError, match="explicit_barriers needs filtered"):
        Method("GMPC-HOCBF", "gmpc", False, explicit_barriers=True)
    for bad in ("gmpc-hocbf-cbf", "gmpc-cbf-hocbf", "hocbf", "gmpc-shielded-hocbf"):
        with pytest.raises(ValueError, match="method"):
            parse_method(bad)


def test_default_rows_pair_each_hocbf_row_with_its_cbf_twin() -> None:
    assert DEFAULT_METHODS[:6] == ("GMPC", "MPPI", "MPPI-HOCBF", "GMPC-HOCBF", "MPPI-CBF", "GMPC-CBF")
    policies = DEFAULT_METHODS[6:]
    for i, name in enumerate(policies):
        if name.endswith("-HOCBF"):
            assert policies[i + 1] == parse_method(name).overrides_name
    cbf = {n for n in DEFAULT_METHODS if n.endswith("-CBF")}
    assert {parse_method(n).overrides_name for n in DEFAULT_METHODS if n.endswith("-HOCBF")} == cbf


@pytest.mark.parametrize("profile", safe_nav_envs.profiles(), ids=lambda p: p.short)
def test_hocbf_rows_get_the_profiles_explicit_barriers_and_cbf_rows_the_default_filter(
    profile: safe_nav_envs.TaskProfile,
) -> None:
    assert profile.hocbf_form is not None
    default_form = profile.task_class.barrier_forms[0]
    for name, form, backup in (("random-HOCBF", profile.hocbf_form, False), ("random-CBF", default_form, True)):
        _, env = build(parse_method(name), profile)
        assert isinstance(env, CBFSafetyFilter), name
        assert env.unwrapped.task.barrier_form == form, name  # type: ignore[attr-defined]
        assert env.filter.uses_backup is backup, name
        env.close()
    _, env = build(parse_method("random"), profile)
    assert not isinstance(env, CBFSafetyFilter)
    env.close()


def test_hocbf_forms_are_checked_and_a_task_without_one_has_no_hocbf_rows() -> None:
    unicycle = safe_nav_envs.get_profile(UNICYCLE)
    assert unicycle.hocbf_form in unicycle.task_class.barrier_forms
    with pytest.raises(ValueError, match="hocbf_form must be None or one of"):
        dataclasses.replace(unicycle, hocbf_form="eq10")
    bare = dataclasses.replace(unicycle, hocbf_form=None)
    names = [m.name for m in methods_for(bare)]
    assert "GMPC-CBF" in names and not [n for n in names if n.endswith("-HOCBF")]
    with pytest.raises(ValueError, match="has no paper barriers"):
        build(parse_method("GMPC-HOCBF"), bare)


def test_run_comparison_leaves_explicit_hocbf_rows_out_where_the_task_has_none(tmp_path: Path) -> None:
    bare = dataclasses.replace(safe_nav_envs.get_profile(UNICYCLE), hocbf_form=None)
    methods = [parse_method("random-HOCBF"), parse_method("random-CBF")]
    results = run_comparison([bare], methods, 1, 0, tmp_path)
    assert list(results[UNICYCLE]) == ["random-CBF"]


def test_hocbf_rows_take_their_cbf_twins_overrides_then_their_own() -> None:
    unicycle = experiment_for(UNICYCLE)
    # The shipped unicycle GMPC-HOCBF keeps the paper's penalty on l(x), with its own weight.
    assert _penalty_on("GMPC-HOCBF", UNICYCLE) == ("safety", "safety")
    assert _penalty("GMPC-HOCBF", UNICYCLE) == (0.5, 0.5)
    assert _penalty("GMPC-HOCBF", QUADROTOR)[0] is None
    assert _penalty("GMPC-HOCBF", UNICYCLE, penalty_weight=3.0) == (3.0, 3.0)
    # Without an entry of its own a -HOCBF row runs its twin's; an entry under its name goes on top.
    twin = {"GMPC-CBF": {"penalty_weight": 0.5, "penalty_margin": 0.05}}
    twin_only = dataclasses.replace(unicycle, method_overrides=twin)
    agent, env = build(parse_method("GMPC-HOCBF"), twin_only)
    env.close()
    assert (agent.config.penalty_weight, agent.config.penalty_margin) == (0.5, 0.05)  # type: ignore[attr-defined]
    own = dataclasses.replace(
        unicycle,
        method_overrides={
            "GMPC-CBF": {"penalty_weight": 0.5, "penalty_margin": 0.05},
            "GMPC-HOCBF": {"penalty_weight": 2.0},
        },
    )
    agent, env = build(parse_method("GMPC-HOCBF"), own)
    env.close()
    assert (agent.config.penalty_weight, agent.config.penalty_margin) == (2.0, 0.05)  # type: ignore[attr-defined]
    agent, env = build(parse_method("GMPC-CBF"), own)
    env.close()
    assert (agent.config.penalty_weight, agent.config.penalty_margin) == (0.5, 0.05)  # type: ignore[attr-defined]


def _summary(safety_rate: float, cost_safe: float) -> Summary:
    return Summary(
        n_episodes=100, safety_rate=safety_rate, cost_safe=cost_safe, cost_all=cost_safe, goal_rate=50.0,
        step_time_median=1e-3, step_time_p95=2e-3, filter_time_median=1e-4, filter_time_p95=2e-4, interventions=0,
        infeasible=0, min_safety_margin=0.01,
    )  # fmt: skip


def test_filter_change_table_known_answer(tmp_path: Path) -> None:
    summaries = {
        UNICYCLE: {
            "GMPC": _summary(100.0, 0.9),
            "GMPC-HOCBF": _summary(100.0, 0.8),
            "GMPC-CBF": _summary(100.0, 0.84),  # +5.0 %
            "SAC-HOCBF": _summary(97.0, 1.0),
            "SAC-CBF": _summary(100.0, 0.95),  # -5.0 %
            "random-HOCBF": _summary(0.0, math.nan),
            "random-CBF": _summary(100.0, 2.0),  # no safe -HOCBF episode: n/a
            "PPO-CBF": _summary(100.0, 1.0),  # no twin anywhere: no row
            "LQR-HOCBF": _summary(100.0, 1.0),  # unknown: skipped
        },
        QUADROTOR: {
            "GMPC-HOCBF": _summary(99.0, 0.4),
            "GMPC-CBF": _summary(100.0, 0.3),
            "SAC-CBF": _summary(100.0, 1.0),
        },
    }
    assert filter_pairs(summaries) == [
        ("GMPC-HOCBF", "GMPC-CBF"),
        ("SAC-HOCBF", "SAC-CBF"),
        ("random-HOCBF", "random-CBF"),
    ]
    assert filter_change_markdown(summaries).splitlines() == [
        "| filtered method | unicycle cost change % | HOCBF safe % | CBF safe % "
        "| quadrotor cost change % | HOCBF safe % | CBF safe % |",
        "|---|---|---|---|---|---|---|",
        "| GMPC | +5.0 | 100 | 100 | -25.0 | 99 | 100 |",
        "| SAC | -5.0 | 97 | 100 |  |  |  |",
        "| random | n/a | 0 | 100 |  |  |  |",
    ]
    assert filter_change_markdown({UNICYCLE: {"GMPC-CBF": _summary(100.0, 1.0)}}) == ""
    path = tmp_path / "filter_change.csv"
    write_filter_change_csv(path, summaries)
    rows = list(csv.DictReader(path.open()))
    assert [(r["task"], r["method"], r["hocbf_method"], r["cbf_method"]) for r in rows] == [
        ("unicycle", "GMPC", "GMPC-HOCBF", "GMPC-CBF"),
        ("unicycle", "SAC", "SAC-HOCBF", "SAC-CBF"),
        ("unicycle", "random", "random-HOCBF", "random-CBF"),
        ("quadrotor", "GMPC", "GMPC-HOCBF", "GMPC-CBF"),
    ]
    assert float(rows[0]["cost_change_pct"]) == pytest.approx(5.0)
    assert float(rows[3]["cost_change_pct"]) == pytest.approx(-25.0)
    assert math.isnan(float(rows[2]["cost_change_pct"])) and float(rows[2]["safety_rate_hocbf"]) == 0.0
