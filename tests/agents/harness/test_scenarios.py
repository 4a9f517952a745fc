"""Scenarios and the robust filter's rows in the comparison: parsing, profiles, build, the robust table."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest

import safe_nav_envs
from agents.harness.cli import main
from agents.harness.comparison import SCENARIO_METHODS, build, method_names, methods_for, parse_method, run_comparison
from agents.harness.experiments import NOMINAL_SCENARIO, Experiment, Scenario, experiment_for
from agents.harness.summary import Summary
from agents.harness.tables import filter_change_markdown, filter_pairs, write_filter_change_csv
from wrappers import CBFSafetyFilter

UNICYCLE = "SafeNav/Unicycle-v0"


def test_rcbf_names_parse_round_trip_and_take_their_cbf_twins_settings() -> None:
    m = parse_method("gmpc-rcbf")
    assert (m.name, m.agent, m.filtered, m.robust, m.explicit_barriers) == ("GMPC-RCBF", "gmpc", True, True, False)
    assert m.overrides_name == "GMPC-CBF" and m.slug == "gmpc-rcbf"
    assert parse_method("SAC-shielded-RCBF").shielded
    names = method_names()
    assert names.index("GMPC-CBF") + 1 == names.index("GMPC-RCBF")
    for name in SCENARIO_METHODS:
        assert parse_method(name).name == name
    with pytest.raises(ValueError, match="robust needs filtered=True"):
        dataclasses.replace(m, filtered=False, explicit_barriers=False)


def test_every_shipped_task_has_the_four_scenarios_and_a_robust_bound() -> None:
    """The comparison tasks have all four (the robustness tables); every registered task the nominal one first."""
    for profile in safe_nav_envs.profiles():
        experiment = experiment_for(profile)
        assert list(experiment.scenarios)[:1] == [NOMINAL_SCENARIO]
        if experiment.comparison:
            assert {"nominal", "disturbed", "mismatch", "noisy"} <= set(experiment.scenarios)
        assert not experiment.scenarios[NOMINAL_SCENARIO].env_kwargs
        assert experiment.robust_bound > 0
        for name, scenario in experiment.scenarios.items():
            assert scenario.description
            env = gym.make(profile.id, **scenario.env_kwargs)  # real env arguments, inside the documented ranges
            assert env.unwrapped.perturbations.active == bool(scenario.env_kwargs), (profile.id, name)
            env.close()


def test_experiment_scenarios_are_validated() -> None:
    base = experiment_for(UNICYCLE)
    with pytest.raises(ValueError, match="unknown task 'Nowhere-v0'"):
        Experiment("Nowhere-v0")
    assert Experiment("unicycle").task == UNICYCLE  # a short name is the registered id
    with pytest.raises(ValueError, match="robust_bound must be finite and >= 0"):
        dataclasses.replace(base, robust_bound=-1.0)
    with pytest.raises(ValueError, match=r"a name must match \[a-z0-9_\]\+"):
        dataclasses.replace(base, scenarios={"Windy": Scenario({}, "x")})
    with pytest.raises(ValueError, match="must be a Scenario"):
        dataclasses.replace(base, scenarios={"windy": {"disturbance": "gust"}})  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="'nominal'] takes no env options"):
        dataclasses.replace(base, scenarios={"nominal": Scenario({"action_noise": 0.1}, "x")})
    bare = dataclasses.replace(base, scenarios={}, robust_bound=0.0)
    assert list(bare.scenarios) == [NOMINAL_SCENARIO]
    assert isinstance(bare, Experiment) and bare.profile is safe_nav_envs.get_profile(UNICYCLE)
    # Without a robust bound the task has no -RCBF rows, and an explicit one is refused.
    assert not [m for m in methods_for(bare, SCENARIO_METHODS) if m.robust]
    with pytest.raises(ValueError, match="has no robust filter"):
        build(parse_method("random-RCBF"), bare)


def test_rcbf_rows_get_the_robust_filter_and_cbf_rows_the_nominal_one() -> None:
    profile = experiment_for(UNICYCLE)
    _, robust = build(parse_method("random-RCBF"), UNICYCLE)
    _, nominal = build(parse_method("random-CBF"), UNICYCLE)
    assert isinstance(robust, CBFSafetyFilter) and isinstance(nominal, CBFSafetyFilter)
    assert robust.filter.config.disturbance_bound == profile.robust_bound > 0
    assert nominal.filter.config.disturbance_bound == 0.0
    # The robust filter certifies the +-20 % box of every mismatch parameter: one rollout per vertex.
    assert robust.filter.config.parameter_box == (("speed", 0.8, 1.2),) == profile.robust_parameters
    assert nominal.filter.config.parameter_box is None
    cert = robust.filter.evaluator()
    assert [p["speed"] for p in cert.points] == [0.8, 1.2]  # type: ignore[attr-defined]
    assert cert.m == 2 * nominal.filter.evaluator().m
    robust.close()
    nominal.close()


def test_the_robust_spread_makes_the_parameter_box_and_is_validated() -> None:
    profile = experiment_for("quadrotor")
    assert profile.robust_parameters == (("inertia", 0.8, 1.2), ("mass", 0.8, 1.2))
    assert dataclasses.replace(profile, robust_spread=0.0).robust_parameters is None
    assert experiment_for("multirobot").robust_parameters is None  # no mismatch parameters
    for bad in (-0.1, 1.0, math.nan):
        with pytest.raises(ValueError, match="robust_spread"):
            dataclasses.replace(profile, robust_spread=bad)


def test_a_scenarios_env_options_reach_every_env_and_unknown_scenarios_are_named(tmp_path: Path) -> None:
    profile = safe_nav_envs.get_profile(UNICYCLE)
    results = run_comparison([profile], [parse_method("random-CBF")], 1, 0, tmp_path, scenario="disturbed")
    assert results[UNICYCLE]["random-CBF"].summary.n_episodes == 1
    meta = (tmp_path / "unicycle" / "random-cbf.jsonl.meta.json").read_text()
    for key in experiment_for(profile).scenarios["disturbed"].env_kwargs:
        assert key in meta  # the scenario's options identify the run (a resume under another one is refused)
    with pytest.raises(ValueError, match="has no scenario 'windy'"):
        run_comparison([profile], None, 1, 0, tmp_path, scenario="windy")


def _summary(cost: float, safe: float) -> Summary:
    fields = {f.name: math.nan for f in dataclasses.fields(Summary)}
    fields.update(n_episodes=10, cost_safe=cost, safety_rate=safe)
    return Summary(**fields)  # type: ignore[arg-type]


def test_robust_change_table_known_answer(tmp_path: Path) -> None:
    summaries = {
        UNICYCLE: {
            "GMPC-CBF": _summary(1.0, 90.0),
            "GMPC-RCBF": _summary(1.1, 100.0),
            "MPPI-RCBF": _summary(2.0, 100.0),  # no -CBF twin: no row
            "GMPC-HOCBF": _summary(0.5, 80.0),
        }
    }
    assert filter_pairs(summaries, "RCBF") == [("GMPC-CBF", "GMPC-RCBF")]
    assert filter_pairs(summaries, "HOCBF") == [("GMPC-HOCBF", "GMPC-CBF")]
    text = filter_change_markdown(summaries, twin="RCBF")
    assert "unicycle cost change % | CBF safe % | RCBF safe %" in text
    assert "| GMPC | +10.0 | 90 | 100 |" in text
    path = tmp_path / "robust.csv"
    write_filter_change_csv(path, summaries, twin="RCBF")
    rows = list(csv.DictReader(path.open()))
    assert len(rows) == 1 and rows[0]["rcbf_method"] == "GMPC-RCBF"
    assert math.isclose(float(rows[0]["cost_change_pct"]), 10.0)
    with pytest.raises(ValueError, match="twin must be one of"):
        filter_pairs(summaries, "XCBF")


#: ``python -m agents``: the ``safe-nav`` console script's module.
AGENTS = (sys.executable, "-m", "agents")


def test_compare_and_sweep_under_scenarios_from_the_command_line(tmp_path: Path, entry_point: Any) -> None:
    methods = ("--methods", "random-CBF", "random-RCBF", "--envs", "unicycle")
    args = ("compare", "--scenario", "disturbed", "noisy", "--quick", "--out", "out", *methods)
    done = entry_point(AGENTS, main, *args, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    scenarios = experiment_for(UNICYCLE).scenarios
    for name in ("disturbed", "noisy"):
        folder = tmp_path / "out" / "scenarios" / name
        rows = list(csv.DictReader((folder / "table.csv").open()))
        assert [(r["task"], r["method"], r["n_episodes"]) for r in rows] == [
            ("unicycle", "random-CBF", "2"),
            ("unicycle", "random-RCBF", "2"),
        ]
        (robust,) = csv.DictReader((folder / "robust_change.csv").open())
        assert (robust["task"], robust["rcbf_method"]) == ("unicycle", "random-RCBF")
        for slug in ("random-cbf", "random-rcbf"):  # every row's env made with the scenario's options
            meta = json.loads((folder / "records" / "unicycle" / f"{slug}.jsonl.meta.json").read_text())
            assert all(key in json.dumps(meta) for key in scenarios[name].env_kwargs), (name, slug, meta)
    assert not (tmp_path / "out" / "table.md").exists()  # Table I's run is not touched
    bad = entry_point(AGENTS, main, "compare", "--scenario", "windy", "--quick", "--out", "out", *methods, cwd=tmp_path)
    assert bad.returncode == 2 and "scenario 'windy' is not defined" in bad.stderr and "disturbed" in bad.stderr
    sweep = entry_point(
        AGENTS, main, "sweep", "--env", "unicycle", "--method", "random-RCBF", "--param", "disturbance_bound",
        "--values", "0,0.1", "--scenario", "mismatch", "--quick", "--out", "sw", cwd=tmp_path,
    )  # fmt: skip
    assert sweep.returncode == 0, sweep.stderr
    folder = tmp_path / "sw/scenarios/mismatch/unicycle/random-rcbf"
    rows = list(csv.DictReader((folder / "sweep_disturbance_bound.csv").open()))
    assert [float(r["value"]) for r in rows] == [0.0, 0.1]
    meta = (folder / "disturbance_bound=0.1.jsonl.meta.json").read_text()
    assert "disturbance_bound=0.1" in meta and "model_mismatch" in meta  # the filter's bound and the scenario
