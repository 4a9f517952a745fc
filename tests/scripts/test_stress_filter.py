"""Smoke tests of scripts/stress_filter.py as a subprocess (tiny budgets); its options: test_stress_suite.py."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

from agents.harness.stress_suite import main

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "stress_filter.py"
COMMAND = (sys.executable, str(SCRIPT))


@pytest.mark.parametrize(
    ("process", "workers"),
    [pytest.param(False, 1, id="in_process"), pytest.param(True, 2, id="subprocess", marks=pytest.mark.slow)],
)
def test_workers_run_the_unicycle_cases_and_write_the_table(
    tmp_path: Path, process: bool, workers: int, request: pytest.FixtureRequest
) -> None:
    """The slow tier's: the script as a process, its cases in 2 worker processes (each imports torch: ~10 s of CPU)."""
    run = request.getfixturevalue("real_process" if process else "in_process")
    argv = ["--episodes", "2", "--tasks", "unicycle", "--controllers", "random", "--workers", str(workers)]
    proc = run(COMMAND, main, *argv, "--out", str(tmp_path), cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "summary.json").read_text())
    assert data["config"]["episodes"] == 2 and data["config"]["workers"] == workers
    assert f"--workers {workers}" in data["command"]
    cases = data["cases"]
    assert [(c["method"], c["start_set"]) for c in cases] == [
        ("random-CBF", "env"),
        ("random-CBF", "certified"),
        ("random-CBF", "head_on"),
    ]
    assert all(c["episodes"] == 2 and c["unsafe_episodes"] == 0 for c in cases)
    assert set(cases[0]["fallback_steps"]) == {"backup", "blend", "least_violation", "safe_action"}
    assert (tmp_path / "summary.md").read_text().splitlines()[-1] in proc.stdout  # the table, printed as written
    assert not (tmp_path / "unsafe").exists()


def test_unsafe_episodes_are_replayed_and_saved(tmp_path: Path, entry_point: Any) -> None:
    """An unfiltered agent row (the adversarial controller from the head-on line) fails; its episodes are kept."""
    proc = entry_point(
        COMMAND,
        main,
        "--no-controller-cases",
        "--agents",
        "adversarial",
        "--agent-episodes",
        "2",
        "--agent-start-sets",
        "head_on",
        "--tasks",
        "unicycle",
        "--records",
        "--out",
        str(tmp_path),
        cwd=ROOT,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "UNSAFE episodes [0, 1]" in proc.stdout
    traces = sorted((tmp_path / "unsafe").glob("*.json"))
    assert [p.name for p in traces] == [
        "unicycle_adversarial_head_on_ep0.json",
        "unicycle_adversarial_head_on_ep1.json",
    ]
    trace = json.loads(traces[1].read_text())
    assert trace["episode"] == 1 and not trace["safe"] and min(trace["safety_margin"]) <= 0
    assert trace["start"][1:] == [0.0, 0.0] and len(trace["actions_nominal"]) == len(trace["states"]) - 1
    assert len((tmp_path / "records" / "unicycle_adversarial_head_on.jsonl").read_text().splitlines()) == 2
