"""The ``safe-nav`` command line with tiny budgets: in-process (the default tier), as ``python -m agents`` (slow)."""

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

#: ``python -m agents``: the ``safe-nav`` console script's module.
AGENTS = (sys.executable, "-m", "agents")


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*AGENTS, *args], cwd=cwd, capture_output=True, text=True, timeout=600, check=False)


def test_parse_method() -> None:
    m = parse_method("sac-shielded-cbf")
    assert (m.name, m.agent, m.filtered, m.shielded) == ("SAC-shielded-CBF", "sac", True, True)
    assert parse_method("GMPC-CBF").filtered and not parse_method("MPPI").filtered
    assert parse_method("gmpc-hocbf").explicit_barriers and not parse_method("GMPC-CBF").explicit_barriers
    for bad in ("gmpc-shielded", "foo", "cbf", "gmpc-cbf-cbf", "hocbf", "gmpc-hocbf-cbf"):
        with pytest.raises(ValueError, match="method"):
            parse_method(bad)


#: The comparison runs of ``test_compare_figures_and_resume``: ``(methods, the methods in filter_change.csv
#: (both -CBF and -HOCBF ran), pairs paired.csv holds, a pair it must not hold, the records checked)``. The
#: default tier's run: the sampling planner behind the filter and the policy rows (seconds); the slow tier's:
#: the paper's GMPC rows too (minutes: eager L-BFGS), as a real process.
CHEAP = (
    ["MPPI-CBF", "random-CBF", "SAC", "SAC-HOCBF", "SAC-CBF"],
    ("SAC",),  # MPPI-CBF and random-CBF ran without their -HOCBF twins
    {("SAC-CBF", "SAC"), ("SAC-HOCBF", "SAC"), ("SAC-CBF", "SAC-HOCBF")},
    ("MPPI-CBF", "MPPI"),  # no unfiltered MPPI ran
    ("mppi-cbf", "sac-cbf", "sac-hocbf"),
)
FULL = (
    ["GMPC", "GMPC-HOCBF", "GMPC-CBF", "MPPI-CBF", "SAC-HOCBF", "SAC-CBF"],
    ("GMPC", "SAC"),  # MPPI-CBF ran without its -HOCBF twin
    {("GMPC-CBF", "MPPI-CBF"), ("GMPC-CBF", "GMPC"), ("SAC-CBF", "SAC-HOCBF")},
    ("SAC-CBF", "SAC"),  # no unfiltered SAC ran
    ("gmpc-cbf", "gmpc-hocbf"),
)


@pytest.mark.parametrize(
    ("process", "run"),
    [pytest.param(False, CHEAP, id="in_process"), pytest.param(True, FULL, id="subprocess", marks=pytest.mark.slow)],
)
def test_compare_figures_and_resume(tmp_path: Path, process: bool, run: tuple, request: pytest.FixtureRequest) -> None:
    methods, with_twins, pairs, absent, checked = run
    cli = request.getfixturevalue("real_process" if process else "in_process")
    out = tmp_path / "results"
    done = cli(AGENTS, main, "compare", "--quick", "--out", str(out), "--methods", *methods, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    table = (out / "table.md").read_text()
    rows = list(csv.DictReader((out / "table.csv").open()))
    assert {(r["task"], r["method"]) for r in rows} == {(t, m) for t in ("unicycle", "quadrotor") for m in methods}
    # The second table: the default filter against the paper's barriers, per filtered method with both rows.
    _, change = table.split("Default filter (-CBF) against the paper's barriers (-HOCBF)")
    assert change.strip() in done.stdout  # printed as written
    # Only the filtered methods with both rows.
    twins = list(csv.DictReader((out / "filter_change.csv").open()))
    assert {(r["task"], r["method"]) for r in twins} == {(t, m) for t in ("unicycle", "quadrotor") for m in with_twins}
    for name in checked:
        records = out / "records" / "unicycle" / f"{name}.jsonl"
        lines = records.read_text().splitlines()
        assert [json.loads(line)["episode"] for line in lines] == [0, 1]
        assert all(json.loads(line)["safe"] for line in lines)
    # Paired comparisons on the same starts, each with its interval.
    paired = {(r["task"], r["a"], r["b"]) for r in csv.DictReader((out / "paired.csv").open())}
    for task in ("unicycle", "quadrotor"):
        assert {(task, a, b) for a, b in pairs} <= paired
        assert (task, *absent) not in paired
    # A second run finds every episode done and rewrites the same table.
    again = cli(AGENTS, main, "compare", "--quick", "--out", str(out), "--methods", *methods, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert records.read_text().splitlines() == lines
    # --from-records runs nothing and writes the same rows again (in the default method order).
    assert main(["compare", "--from-records", "--out", str(out)]) == 0
    assert sorted((out / "table.md").read_text().splitlines()) == sorted(table.splitlines())
    assert main(["compare", "--from-records", "--out", str(tmp_path / "empty")]) == 2
    figs = cli(AGENTS, main, "figures", "--quick", "--results", str(out), cwd=tmp_path)
    assert figs.returncode == 0, figs.stderr
    for stem in ("fig1_unicycle_trajectories", "fig2_quadrotor_trajectories", "cost_vs_safety", "time_per_step"):
        for ext in (".png", ".pdf"):
            assert (out / "figures" / (stem + ext)).stat().st_size > 1000


@pytest.mark.parametrize(
    ("process", "agent"),
    [
        pytest.param(False, "random", id="in_process"),
        pytest.param(True, "gmpc", id="subprocess", marks=pytest.mark.slow),
    ],
)
def test_evaluate_and_sweep(tmp_path: Path, process: bool, agent: str, request: pytest.FixtureRequest) -> None:
    """``evaluate`` and ``sweep`` of a filtered agent (the slow tier's: GMPC, the default tier's: random inputs)."""
    cli = request.getfixturevalue("real_process" if process else "in_process")
    method = parse_method(f"{agent}-cbf").name
    done = cli(AGENTS, main, "evaluate", "--env", "unicycle", "--agent", agent, "--cbf", "--quick", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["method"] == method and summary["n_episodes"] == 2 and summary["safety_rate"] == 100.0
    args = ("evaluate", "--env", "quadrotor", "--agent", "hold_random", "--cbf", "--quick")
    nominal = cli(AGENTS, main, *args, cwd=tmp_path)
    assert nominal.returncode == 0, nominal.stderr
    assert json.loads(nominal.stdout)["method"] == "hold_random-CBF"
    paper = cli(AGENTS, main, "evaluate", "--env", "quadrotor", "--agent", "random", "--hocbf", "--quick", cwd=tmp_path)
    assert paper.returncode == 0, paper.stderr
    assert json.loads(paper.stdout)["method"] == "random-HOCBF"
    wrong = cli(AGENTS, main, "evaluate", "--env", "unicycle", "--agent", "hold_random", "--quick", cwd=tmp_path)
    assert wrong.returncode == 2 and "unknown agent 'hold_random' for SafeNav/Unicycle-v0" in wrong.stderr
    out = tmp_path / "sweeps"
    args = ("--env", "unicycle", "--method", method, "--quick", "--out", str(out))
    sweep = cli(AGENTS, main, "sweep", *args, "--param", "barrier_alpha", "--values", "2,4", cwd=tmp_path)
    assert sweep.returncode == 0, sweep.stderr
    folder = out / "unicycle" / parse_method(method).slug
    rows = list(csv.DictReader((folder / "sweep_barrier_alpha.csv").open()))
    assert [float(r["value"]) for r in rows] == [2.0, 4.0]
    assert (folder / "sweep_barrier_alpha.png").exists()
    switch = cli(AGENTS, main, "sweep", *args, "--param", "certified_nominal", "--values", "0,1", cwd=tmp_path)
    assert switch.returncode == 0, switch.stderr  # a filter switch, swept as 0 and 1
    rows = list(csv.DictReader((folder / "sweep_certified_nominal.csv").open()))
    assert [float(r["value"]) for r in rows] == [0.0, 1.0]
    bad = cli(AGENTS, main, "sweep", *args, "--param", "certified_nominal", "--values", "2", cwd=tmp_path)
    assert bad.returncode == 2 and "certified_nominal must be a bool" in bad.stderr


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


@pytest.mark.parametrize(
    ("process", "methods"),
    [
        pytest.param(False, ("MPPI", "MPPI-CBF"), id="in_process"),
        pytest.param(True, ("GMPC", "MPPI-CBF"), id="subprocess", marks=pytest.mark.slow),
    ],
)
def test_compare_is_deterministic(
    tmp_path: Path, process: bool, methods: tuple[str, ...], request: pytest.FixtureRequest
) -> None:
    """Two runs of the same small comparison give the same records (times aside); the slow tier's, fresh processes."""
    cli = request.getfixturevalue("real_process" if process else "in_process")

    def records(out: Path) -> list[dict]:
        args = ("compare", "--quick", "--envs", "unicycle", "--methods", *methods, "--out", str(out))
        done = cli(AGENTS, main, *args, cwd=tmp_path)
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


@pytest.mark.parametrize(
    ("process", "agent"),
    [
        pytest.param(False, "random", id="in_process"),
        pytest.param(True, "gmpc", id="subprocess", marks=pytest.mark.slow),
    ],
)
def test_resume_into_records_of_another_method_fails_cleanly(
    tmp_path: Path, process: bool, agent: str, request: pytest.FixtureRequest
) -> None:
    cli = request.getfixturevalue("real_process" if process else "in_process")
    args = ("evaluate", "--env", "unicycle", "--agent", agent, "--quick", "--out", str(tmp_path / "records.jsonl"))
    assert cli(AGENTS, main, *args, cwd=tmp_path).returncode == 0
    done = cli(AGENTS, main, *args, "--cbf", cwd=tmp_path)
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


def test_the_time_column_says_where_it_was_measured(tmp_path: Path) -> None:
    """The header's time note reads the records' ``.execution.json`` sidecars (a Ray run's: test_distributed.py)."""
    base = ["compare", "--quick", "--envs", "unicycle", "--methods", "random-CBF", "adversarial-CBF"]
    assert main([*base, "--out", str(tmp_path)]) == 0
    assert "time: median agent + filter wall time per step (serial runs);" in (tmp_path / "table.md").read_text()
    # adversarial-CBF's episodes as if run on 2 Ray workers of 1 thread each (the sidecar such a run writes).
    where = {"workers": 2, "threads_per_worker": 1, "address": None, "chunk_size": 1, "ray_version": "2.40.0"}
    (tmp_path / "records" / "unicycle" / "adversarial-cbf.jsonl.execution.json").write_text(json.dumps(where))
    assert main([*base, "--from-records", "--out", str(tmp_path)]) == 0
    note = "(in Ray workers running side by side, 2 workers x 1 thread(s), for 1 of 2 rows)"
    assert note in (tmp_path / "table.md").read_text()
