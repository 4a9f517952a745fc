"""scripts/benchmark_planners.py: a --quick run's JSON (in process), its options, and the subprocess run (slow tier)."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

ScriptRunner = Callable[..., subprocess.CompletedProcess[str]]

ROWS = ("gmpc", "gmpc_cbf", "mppi", "ipopt", "pytorch_mppi")


@pytest.fixture(scope="module")
def bench(load_script: Callable[[str], ModuleType]) -> ModuleType:
    """The script as a module (its ``main`` runs in this process)."""
    return load_script("benchmark_planners.py")


@pytest.fixture(scope="module")
def quick(bench: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One --quick run of both comparison tasks, read back from its JSON file."""
    pytest.importorskip("pytorch_mppi")
    pytest.importorskip("casadi")
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    returned = bench.main(["--quick", "--batch", "2", "--json", str(out)])
    data: dict[str, Any] = json.loads(out.read_text())
    assert data["tasks"].keys() == returned["tasks"].keys()
    return data


def test_quick_run_has_every_planner_of_both_tasks_side_by_side(quick: dict[str, Any]) -> None:
    assert quick["config"]["quick"] is True and quick["config"]["compile"] is False
    assert quick["config"]["episodes"] == 1 and quick["config"]["max_steps"] == 4
    assert set(quick["tasks"]) == {"unicycle", "quadrotor"}
    for task in quick["tasks"].values():
        assert tuple(task["rows"]) == ROWS and task["skipped"] == {}
        for name, row in task["rows"].items():
            assert row["name"] == name and row["compiled"] is False
            assert 0 < row["median_ms"] <= row["p99_ms"]
            assert row["steps"] == 3  # 4 steps, the first left out
            assert len(row["costs"]) == len(row["safe"]) == 1
            assert row["cost_all"] == pytest.approx(row["costs"][0])
            assert 0 <= row["safety_rate"] <= 100
            pytorch_mppi, ipopt = task["rows"]["pytorch_mppi"], task["rows"]["ipopt"]
            assert row["ratio_to_pytorch_mppi"] == pytest.approx(pytorch_mppi["median_ms"] / row["median_ms"])
            assert row["ratio_to_ipopt"] == pytest.approx(ipopt["median_ms"] / row["median_ms"])
        assert task["rows"]["pytorch_mppi"]["ratio_to_pytorch_mppi"] == 1.0
        assert task["rows"]["gmpc_cbf"]["method"] == "GMPC-CBF"
        assert task["rows"]["gmpc_cbf"]["filter_median_ms"] > 0  # behind the default filter
        assert task["rows"]["gmpc"]["filter_median_ms"] is None
        assert task["baseline"]["steps"] == 2 and task["baseline"]["gmpc_speedup"] > 0  # 3 steps, the first left out


def test_quick_run_records_how_it_was_run(quick: dict[str, Any]) -> None:
    assert quick["command"].startswith("python scripts/benchmark_planners.py --quick")
    assert quick["versions"]["pytorch_mppi"] is not None and quick["versions"]["casadi"] is not None
    assert len(quick["load_average"]["start"]) == len(quick["load_average"]["end"]) == 3
    assert quick["batched"]["episodes"] == 2
    for planner in ("gmpc", "mppi"):
        assert quick["batched"][planner]["wall_s"] > 0


def test_without_pytorch_mppi_its_row_is_skipped_with_the_reason(
    bench: ModuleType, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(bench, "pytorch_mppi_available", lambda: False)
    out = tmp_path / "b.json"
    options = ["--tasks", "unicycle", "--planners", "mppi,pytorch_mppi", "--baseline-steps", "0", "--batch", "0"]
    bench.main(["--quick", *options, "--json", str(out)])
    task = json.loads(out.read_text())["tasks"]["unicycle"]
    assert list(task["rows"]) == ["mppi"] and task["rows"]["mppi"]["ratio_to_pytorch_mppi"] is None
    assert (
        "pytorch_mppi is not installed" in task["skipped"]["pytorch_mppi"]
        and "[bench]" in task["skipped"]["pytorch_mppi"]
    )
    assert task["baseline"] is None


@pytest.mark.parametrize(
    ("option", "value", "says"),
    [
        ("--episodes", "0", "episodes must be"),
        ("--planners", "gmpc,nope", "planners must be"),
        ("--tasks", "moon", "tasks must be"),
    ],
)
def test_a_bad_option_is_exit_status_2_naming_it(
    bench: ModuleType, capsys: pytest.CaptureFixture[str], option: str, value: str, says: str
) -> None:
    with pytest.raises(SystemExit) as exit_:
        bench.main([option, value])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert option in err and says in err


@pytest.mark.slow
def test_quick_benchmark_runs_as_a_subprocess(run_script: ScriptRunner, tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    done = run_script("benchmark_planners.py", "--quick", "--json", str(out), timeout=600)
    assert done.returncode == 0, done.stderr
    data = json.loads(out.read_text())
    for task in ("unicycle", "quadrotor"):
        assert set(ROWS) <= set(data["tasks"][task]["rows"]) | set(data["tasks"][task]["skipped"])
    assert data["batched"]["episodes"] == 4
    bad = run_script("benchmark_planners.py", "--max-steps", "0")
    assert bad.returncode == 2 and "--max-steps" in bad.stderr
