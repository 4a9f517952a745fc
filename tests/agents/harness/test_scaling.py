"""The scaling study (``safe-nav scaling``): the CLI with ``--quick``, resume, the ladder, validation."""

from __future__ import annotations

import csv
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import pytest

from agents.harness.experiments import Experiment, ScalingStudy, experiment_for
from agents.harness.scaling import ScalingConfig, run_scaling
from agents.harness.scaling_report import loglog_slope
from safe_nav_envs import profiles


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "agents", *args], cwd=cwd, capture_output=True, text=True, timeout=600, check=False
    )


def _profile() -> Experiment:
    found = [experiment_for(p) for p in profiles() if experiment_for(p).scaling is not None]
    assert found, "a shipped task has a scaling study"
    return found[0]


def test_quick_study_writes_table_figure_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "scaling"
    done = _run("scaling", "--quick", "--out", str(out), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    quick = out / "quick"
    table = (quick / "table.md").read_text()
    assert table in done.stdout
    for name in ("GMPC", "MPPI", "GMPC-CBF", "MPPI-CBF"):
        assert f"{name} cost (safe %)" in table and f"{name} ms/step" in table
    assert "Log-log slope" in table and "MPPI K to match GMPC" in table
    rows = list(csv.DictReader((quick / "table.csv").open()))
    study = _profile().scaling
    assert study is not None
    assert {int(r[study.env_kwarg]) for r in rows} == set(study.values[:2])
    assert all(float(r["safety_rate"]) == 100.0 for r in rows if r["method"].endswith("-CBF"))
    for suffix in ("png", "pdf"):
        assert (quick / f"scaling.{suffix}").stat().st_size > 0
    records = sorted((quick / "records").rglob("*.jsonl"))
    assert len(records) >= 8  # 2 values x 4 methods (+ ladder rungs)
    before = {p: p.read_text() for p in records}
    # A second run finds every episode done: it adds nothing and writes the same table.
    again = _run("scaling", "--quick", "--out", str(out), cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert {p: p.read_text() for p in sorted((quick / "records").rglob("*.jsonl"))} == before
    assert (quick / "table.md").read_text().split("\n| ")[1] == table.split("\n| ")[1]  # same costs
    # The filtered rows through a vector env (the 100-episode bar's path): the same episodes, the same costs.
    vector = _run(
        "scaling",
        "--quick",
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
    alone = _run(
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


def test_profile_and_config_validation(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"Experiment\.scaling"):
        dataclasses.replace(_profile(), scaling={"values": (1,)})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="overrides"):
        ScalingConfig(overrides=("GMPC-horizon=40",))
    with pytest.raises(ValueError, match="not a planner"):
        ScalingConfig(methods=("SAC",))
    with pytest.raises(ValueError, match="not in the experiment"):
        run_scaling(_profile(), ScalingConfig(values=(3,), out=str(tmp_path)))
    bad = _run("scaling", "--methods", "GMPC,random", "--out", str(tmp_path), cwd=tmp_path)
    assert bad.returncode == 2 and "--methods" in bad.stderr and "not a planner" in bad.stderr


def test_loglog_slope() -> None:
    xs = [1.0, 2.0, 4.0, 8.0]
    assert loglog_slope(xs, [3 * x**1.5 for x in xs]) == pytest.approx(1.5)
    assert math.isnan(loglog_slope([1.0], [1.0]))
