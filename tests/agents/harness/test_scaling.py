"""The scaling study (``safe-nav scaling``): the CLI with ``--quick``, resume, the ladder, validation."""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

import pytest

from agents.harness.cli import main
from agents.harness.experiments import Experiment, ScalingStudy, experiment_for
from agents.harness.scaling import ScalingConfig, run_scaling
from agents.harness.scaling_report import loglog_slope
from safe_nav_envs import profiles

#: ``python -m agents``: the ``safe-nav`` console script's module.
AGENTS = (sys.executable, "-m", "agents")
#: The default tier's GMPC rows plan 10 steps ahead with 5 L-BFGS iterations (the study's eager L-BFGS is
#: most of the quick study's minutes); the slow tier runs the study's own settings, as a real process.
SHORT_GMPC = "GMPC.horizon=10,GMPC.max_iterations=5,GMPC-CBF.horizon=10,GMPC-CBF.max_iterations=5"


def _profile() -> Experiment:
    found = [experiment_for(p) for p in profiles() if experiment_for(p).scaling is not None]
    assert found, "a shipped task has a scaling study"
    return found[0]


@pytest.mark.parametrize(
    ("process", "overrides"),
    [
        pytest.param(False, ("--overrides", SHORT_GMPC), id="in_process"),
        pytest.param(True, (), id="subprocess", marks=pytest.mark.slow),
    ],
)
def test_quick_study_writes_table_figure_and_resumes(
    tmp_path: Path, process: bool, overrides: tuple[str, ...], request: pytest.FixtureRequest
) -> None:
    cli = request.getfixturevalue("real_process" if process else "in_process")
    out = tmp_path / "scaling"
    done = cli(AGENTS, main, "scaling", "--quick", *overrides, "--out", str(out), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    quick = out / "quick"
    table = (quick / "table.md").read_text()
    assert table in done.stdout  # printed as written
    rows = list(csv.DictReader((quick / "table.csv").open()))
    study = _profile().scaling
    assert study is not None
    base = {(int(r[study.env_kwarg]), r["method"]): r for r in rows if r["ladder"] == "False"}
    methods = ("GMPC", "MPPI", "GMPC-CBF", "MPPI-CBF")
    assert set(base) == {(v, m) for v in study.values[:2] for m in methods}
    assert all(float(r["step_time_median"]) > 0 for r in rows)
    assert all(float(r["safety_rate"]) == 100.0 for r in rows if r["method"].endswith("-CBF"))
    for value in study.values[:2]:  # each MPPI row's cost gap to its GMPC twin, in % of the twin's
        for mppi, gmpc in (("MPPI", "GMPC"), ("MPPI-CBF", "GMPC-CBF")):
            ref = float(base[value, gmpc]["cost_safe"])
            gap = 100.0 * (float(base[value, mppi]["cost_safe"]) - ref) / ref
            assert float(base[value, mppi]["gap_pct"]) == pytest.approx(gap, rel=1e-9, abs=1e-12)
    for suffix in ("png", "pdf"):
        assert (quick / f"scaling.{suffix}").stat().st_size > 0
    records = sorted((quick / "records").rglob("*.jsonl"))
    assert len(records) >= 8  # 2 values x 4 methods (+ ladder rungs)
    before = {p: p.read_text() for p in records}
    # A second run finds every episode done: it adds nothing and writes the same rows (from the same records).
    again = cli(AGENTS, main, "scaling", "--quick", *overrides, "--out", str(out), cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert {p: p.read_text() for p in sorted((quick / "records").rglob("*.jsonl"))} == before
    assert list(csv.DictReader((quick / "table.csv").open())) == rows
    # The filtered rows through a vector env (the 100-episode bar's path): the same episodes, the same costs.
    vector = cli(
        AGENTS,
        main,
        "scaling",
        "--quick",
        *overrides,
        "--num-envs",
        "2",
        "--methods",
        "GMPC-CBF,MPPI-CBF",
        "--no-ladder",
        "--out",
        str(out),
        cwd=tmp_path,
    )
    assert vector.returncode == 0, vector.stderr
    assert sorted((quick / "records").rglob("*-vector.jsonl"))
    batched = {
        (r[study.env_kwarg], r["method"]): float(r["cost_all"]) for r in csv.DictReader((quick / "table.csv").open())
    }
    single = {(r[study.env_kwarg], r["method"]): float(r["cost_all"]) for r in rows if r["method"].endswith("-CBF")}
    assert batched == pytest.approx(single, rel=1e-6)
    # A run without GMPC rows and without the ladder still draws its figure (empty panels say so).
    alone = cli(
        AGENTS,
        main,
        "scaling",
        "--quick",
        "--values",
        "1",
        "--methods",
        "MPPI",
        "--no-ladder",
        "--out",
        str(tmp_path / "mppi"),
        cwd=tmp_path,
    )
    assert alone.returncode == 0, alone.stderr
    assert (tmp_path / "mppi" / "quick" / "scaling.png").stat().st_size > 0


def test_ladder_stops_at_max_samples_or_budget(tmp_path: Path) -> None:
    base = _profile()
    assert base.scaling is not None
    # Zero tolerance and a deliberately bad MPPI (temperature 10: the average of all samples) never match.
    study = dataclasses.replace(base.scaling, match_tolerance=0.0)
    profile = dataclasses.replace(base, scaling=study)
    config = ScalingConfig(
        values=(1,), methods=("GMPC", "MPPI"), overrides=("MPPI.temperature=10.0",), out=str(tmp_path), quick=True
    )
    rows, ladders = run_scaling(profile, config, log=lambda _: None)
    assert [(r.method, r.samples, r.ladder) for r in rows] == [
        ("GMPC", None, False),
        ("MPPI", 32, False),
        ("MPPI", 64, True),
    ]
    assert (ladders[0].required, ladders[0].reached, ladders[0].reason) == (None, 64, "max_samples")
    tiny = dataclasses.replace(profile, scaling=dataclasses.replace(study, ladder_budget=1e-9))
    rows, ladders = run_scaling(tiny, config, log=lambda _: None)  # resumes the rows above
    assert [r.samples for r in rows] == [None, 32] and ladders[0].reason == "budget"


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"values": ()}, "values"),
        ({"values": (2, 1), "episodes": (1, 1)}, "values"),
        ({"values": (0,), "episodes": (1,)}, "values"),
        ({"episodes": (1,)}, "episodes"),
        ({"samples": 0}, "samples"),
        ({"max_samples": (1,)}, "max_samples"),
        ({"ladder_factor": 1}, "ladder_factor"),
        ({"ladder_budget": math.inf}, "ladder_budget"),
        ({"match_tolerance": -0.1}, "match_tolerance"),
        ({"overrides": {3: {"GMPC": {"horizon": 40}}}}, "overrides"),
        ({"env_kwarg": ""}, "env_kwarg"),
    ],
)
def test_scaling_study_validation(change: dict[str, object], field: str) -> None:
    good = {"env_kwarg": "n", "values": (1, 2), "episodes": (2, 1), "max_samples": (8, 8), "samples": 4}
    ScalingStudy(**good)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=rf"ScalingStudy\.{field}"):
        ScalingStudy(**{**good, **change})  # type: ignore[arg-type]


def test_profile_and_config_validation(tmp_path: Path, in_process: Any) -> None:
    with pytest.raises(ValueError, match=r"Experiment\.scaling"):
        dataclasses.replace(_profile(), scaling={"values": (1,)})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="overrides"):
        ScalingConfig(overrides=("GMPC-horizon=40",))
    with pytest.raises(ValueError, match="not a planner"):
        ScalingConfig(methods=("SAC",))
    with pytest.raises(ValueError, match="not in the experiment"):
        run_scaling(_profile(), ScalingConfig(values=(3,), out=str(tmp_path)))
    bad = in_process(AGENTS, main, "scaling", "--methods", "GMPC,random", "--out", str(tmp_path), cwd=tmp_path)
    assert bad.returncode == 2 and "--methods" in bad.stderr and "not a planner" in bad.stderr


def _row(value: int, method: str, cost: float, ms: float, samples: int | None = None, ladder: bool = False) -> Any:
    from agents.harness.scaling import ScalingRow
    from agents.harness.summary import Summary

    fields = {f.name: math.nan for f in dataclasses.fields(Summary)}
    fields.update(n_episodes=2, cost_safe=cost, safety_rate=100.0, step_time_median=ms / 1e3)
    return ScalingRow(value, 4 * value, method, samples, ladder, Summary(**fields), 1.0)


def test_scaling_markdown_known_answer() -> None:
    """The study's table (what ``safe-nav scaling`` prints): costs, the MPPI gap, times, the ladder, the slopes."""
    from agents.harness.scaling import ScalingValue
    from agents.harness.scaling_report import scaling_markdown

    study = ScalingStudy(env_kwarg="n", values=(1, 2), episodes=(2, 2), max_samples=(8, 8), samples=4)
    rows = [
        _row(1, "GMPC", 1.0, 2.0),
        _row(1, "MPPI", 1.1, 1.0, samples=4),
        _row(1, "MPPI", 1.0, 3.0, samples=8, ladder=True),
        _row(2, "GMPC", 2.0, 4.0),
        _row(2, "MPPI", 2.5, 4.0, samples=4),
    ]
    ladders = [ScalingValue(1, 8, 8, "matched"), ScalingValue(2, None, 4, "max_samples")]
    lines = scaling_markdown(rows, ladders, study, header="Header.\n").splitlines()
    assert lines[:6] == [
        "Header.",
        "",
        "| n | nx | episodes | GMPC cost (safe %) | MPPI cost (safe %) | MPPI vs GMPC % | MPPI-CBF vs GMPC-CBF % |",
        "|---|---|---|---|---|---|---|",
        "| 1 | 4 | 2 | 1.000 (100) | 1.100 (100) | +10.0 | n/a |",
        "| 2 | 8 | 2 | 2.000 (100) | 2.500 (100) | +25.0 | n/a |",
    ]
    assert "| n | GMPC ms/step | MPPI ms/step | filter ms/step | MPPI K to match GMPC |" in lines
    assert "| 1 | 2.0 | 1.0 | - | 8 |" in lines and "| 2 | 4.0 | 4.0 | - | > 4 (max_samples) |" in lines
    assert "| 1 | 8 | 1.000 (100) | 3.0 | +0.0 |" in lines  # the ladder's rung
    assert lines[-1] == "Log-log slope of the median agent time per step against n: GMPC 1.00, MPPI 2.00."


def test_loglog_slope() -> None:
    xs = [1.0, 2.0, 4.0, 8.0]
    assert loglog_slope(xs, [3 * x**1.5 for x in xs]) == pytest.approx(1.5)
    assert math.isnan(loglog_slope([1.0], [1.0]))
