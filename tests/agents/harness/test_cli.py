"""The ``safe-nav`` command line, run through ``subprocess`` with tiny budgets."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from agents.harness.cli import main
from agents.harness.comparison import parse_method


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "agents", *args], cwd=cwd, capture_output=True, text=True, timeout=600, check=False
    )


def test_parse_method() -> None:
    m = parse_method("sac-shielded-cbf")
    assert (m.name, m.agent, m.filtered, m.shielded) == ("SAC-shielded-CBF", "sac", True, True)
    assert parse_method("GMPC-CBF").filtered and not parse_method("MPPI").filtered
    assert parse_method("gmpc-hocbf").explicit_barriers and not parse_method("GMPC-CBF").explicit_barriers
    for bad in ("gmpc-shielded", "foo", "cbf", "gmpc-cbf-cbf", "hocbf", "gmpc-hocbf-cbf"):
        with pytest.raises(ValueError, match="method"):
            parse_method(bad)


def test_compare_figures_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "results"
    methods = ["GMPC", "GMPC-HOCBF", "GMPC-CBF", "MPPI-CBF", "SAC-HOCBF", "SAC-CBF"]
    done = _run("compare", "--quick", "--out", str(out), "--methods", *methods, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    table = (out / "table.md").read_text()
    rows = list(csv.DictReader((out / "table.csv").open()))
    assert {(r["task"], r["method"]) for r in rows} == {(t, m) for t in ("unicycle", "quadrotor") for m in methods}
    # The second table: the default filter against the paper's barriers, per filtered method with both rows.
    _, change = table.split("Default filter (-CBF) against the paper's barriers (-HOCBF)")
    assert change.strip() in done.stdout  # printed as written
    # Only the filtered methods with both rows (MPPI-CBF ran without its -HOCBF twin).
    pairs = list(csv.DictReader((out / "filter_change.csv").open()))
    assert {(r["task"], r["method"]) for r in pairs} == {
        (t, m) for t in ("unicycle", "quadrotor") for m in ("GMPC", "SAC")
    }
    for name in ("gmpc-cbf", "gmpc-hocbf"):
        records = out / "records" / "unicycle" / f"{name}.jsonl"
        lines = records.read_text().splitlines()
        assert [json.loads(line)["episode"] for line in lines] == [0, 1]
        assert all(json.loads(line)["safe"] for line in lines)
    # Paired comparisons on the same starts, each with its interval.
    paired = {(r["task"], r["a"], r["b"]) for r in csv.DictReader((out / "paired.csv").open())}
    for task in ("unicycle", "quadrotor"):
        assert {(task, "GMPC-CBF", "MPPI-CBF"), (task, "GMPC-CBF", "GMPC"), (task, "SAC-CBF", "SAC-HOCBF")} <= paired
        assert (task, "SAC-CBF", "SAC") not in paired  # no unfiltered SAC ran
    # A second run finds every episode done and rewrites the same table.
    again = _run("compare", "--quick", "--out", str(out), "--methods", *methods, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert records.read_text().splitlines() == lines
    # --from-records runs nothing and writes the same rows again (in the default method order).
    assert main(["compare", "--from-records", "--out", str(out)]) == 0
    assert sorted((out / "table.md").read_text().splitlines()) == sorted(table.splitlines())
    assert main(["compare", "--from-records", "--out", str(tmp_path / "empty")]) == 2
    figs = _run("figures", "--quick", "--results", str(out), cwd=tmp_path)
    assert figs.returncode == 0, figs.stderr
    for stem in ("fig1_unicycle_trajectories", "fig2_quadrotor_trajectories", "cost_vs_safety", "time_per_step"):
        for ext in (".png", ".pdf"):
            assert (out / "figures" / (stem + ext)).stat().st_size > 1000


def test_evaluate_and_sweep(tmp_path: Path) -> None:
    done = _run("evaluate", "--env", "unicycle", "--agent", "gmpc", "--cbf", "--quick", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["method"] == "GMPC-CBF" and summary["n_episodes"] == 2 and summary["safety_rate"] == 100.0
    nominal = _run("evaluate", "--env", "quadrotor", "--agent", "hold_random", "--cbf", "--quick", cwd=tmp_path)
    assert nominal.returncode == 0, nominal.stderr
    assert json.loads(nominal.stdout)["method"] == "hold_random-CBF"
    paper = _run("evaluate", "--env", "quadrotor", "--agent", "random", "--hocbf", "--quick", cwd=tmp_path)
    assert paper.returncode == 0, paper.stderr
    assert json.loads(paper.stdout)["method"] == "random-HOCBF"
    wrong = _run("evaluate", "--env", "unicycle", "--agent", "hold_random", "--quick", cwd=tmp_path)
    assert wrong.returncode == 2 and "unknown agent 'hold_random' for SafeNav/Unicycle-v0" in wrong.stderr
    out = tmp_path / "sweeps"
    args = ["--env", "unicycle", "--method", "GMPC-CBF", "--quick", "--out", str(out)]
    sweep = _run("sweep", *args, "--param", "barrier_alpha", "--values", "2,4", cwd=tmp_path)
    assert sweep.returncode == 0, sweep.stderr
    rows = list(csv.DictReader((out / "unicycle" / "gmpc-cbf" / "sweep_barrier_alpha.csv").open()))
    assert [float(r["value"]) for r in rows] == [2.0, 4.0]
    assert (out / "unicycle" / "gmpc-cbf" / "sweep_barrier_alpha.png").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["compare", "--episodes", "-3"], "--episodes"),
        (["compare", "--methods", "nope"], "unknown method"),
        (["evaluate", "--env", "Cart-v9", "--agent", "gmpc"], "unknown task"),
        (["evaluate", "--env", "unicycle", "--agent", "gmpc", "--cbf", "--hocbf"], "not allowed with"),
        (
            ["sweep", "--env", "unicycle", "--method", "GMPC-CBF", "--param", "barrier_alpha", "--values", "a,b"],
            "numbers",
        ),
        (
            ["sweep", "--env", "unicycle", "--method", "GMPC", "--param", "no_such", "--values", "1", "--quick"],
            "no_such",
        ),
        (["figures", "--results", "nowhere"], "run `safe-nav compare` first"),
    ],
)
def test_bad_arguments_fail_cleanly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    """Exit status 2 and a message naming the problem (in-process: an uncaught exception fails the test)."""
    monkeypatch.chdir(tmp_path)
    try:
        code = main(args)
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    assert code == 2
    assert message in capsys.readouterr().err


def test_a_bad_argument_exits_the_process_with_2_and_no_traceback(tmp_path: Path) -> None:
    done = _run("evaluate", "--env", "Cart-v9", "--agent", "gmpc", cwd=tmp_path)
    assert done.returncode == 2
    assert "unknown task" in done.stderr and "Traceback" not in done.stderr


def test_compare_is_deterministic(tmp_path: Path) -> None:
    """Two fresh runs of the same small comparison give the same records (times aside)."""

    def records(out: Path) -> list[dict]:
        done = _run(
            "compare", "--quick", "--envs", "unicycle", "--methods", "GMPC", "MPPI-CBF", "--out", str(out), cwd=tmp_path
        )
        assert done.returncode == 0, done.stderr
        rows = []
        for path in sorted((out / "records" / "unicycle").glob("*.jsonl")):
            for line in path.read_text().splitlines():
                row = json.loads(line)
                for timing in ("agent_times", "step_times", "filter_times"):
                    row.pop(timing)
                rows.append(row)
        return rows

    first, second = records(tmp_path / "a"), records(tmp_path / "b")
    assert len(first) == 4 and first == second


def test_resume_into_records_of_another_method_fails_cleanly(tmp_path: Path) -> None:
    out = str(tmp_path / "records.jsonl")
    assert (
        _run("evaluate", "--env", "unicycle", "--agent", "gmpc", "--quick", "--out", out, cwd=tmp_path).returncode == 0
    )
    done = _run("evaluate", "--env", "unicycle", "--agent", "gmpc", "--cbf", "--quick", "--out", out, cwd=tmp_path)
    assert done.returncode == 2
    assert "holds episodes of another run" in done.stderr
    assert "Traceback" not in done.stderr


def test_compare_over_several_seeds(tmp_path: Path) -> None:
    """--seeds: one comparison per seed, then the spread across them (``seeds.csv``: the values, unformatted)."""
    args = ["compare", "--quick", "--seeds", "0,1", "--methods", "random-CBF", "--envs", "unicycle"]
    assert main([*args, "--out", str(tmp_path)]) == 0
    runs = []
    for seed in (0, 1):
        (row,) = csv.DictReader((tmp_path / "seeds" / str(seed) / "table.csv").open())
        assert (row["task"], row["method"], row["n_episodes"]) == ("unicycle", "random-CBF", "2")
        runs.append(row)
    assert runs[0]["cost_safe"] != runs[1]["cost_safe"]  # other starts: a spread to take
    (spread,) = csv.DictReader((tmp_path / "seeds" / "seeds.csv").open())
    assert (spread["task"], spread["method"]) == ("unicycle", "random-CBF")
    assert (spread["seeds"], spread["cost_seeds"]) == ("2", "2")  # both seeds' runs had safe episodes
    for key, column in (("cost", "cost_safe"), ("safety", "safety_rate")):
        values = [float(r[column]) for r in runs]
        assert float(spread[f"{key}_mean"]) == pytest.approx(sum(values) / 2, rel=1e-12)
        assert float(spread[f"{key}_sd"]) == pytest.approx(abs(values[0] - values[1]) / math.sqrt(2), rel=1e-12)
        assert (float(spread[f"{key}_min"]), float(spread[f"{key}_max"])) == (min(values), max(values))
    with pytest.raises(SystemExit):
        main(["compare", "--seeds", "1,1"])
