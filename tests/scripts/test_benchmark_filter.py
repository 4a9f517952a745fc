"""Smoke test of scripts/benchmark_filter.py's ``--sweep`` (run as a subprocess)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "benchmark_filter.py"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


@pytest.mark.slow
def test_sweep_prints_one_row_per_value() -> None:
    proc = _run("--sweep", "multirobot n_robots=1,2", "--episodes", "1")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("| n_robots | build s | filter call median ms |")
    rows = [line.split(" | ") for line in lines[2:]]
    assert [r[0] for r in rows] == ["| 1", "| 2"]
    assert all(float(r[2]) > 0 and r[4] == "100.0" for r in rows)  # a time per call; one safe episode each


@pytest.mark.slow
def test_a_bad_sweep_exits_2_naming_the_format() -> None:
    proc = _run("--sweep", "multirobot n_robots=x")  # not JSON (one process: each one imports torch)
    assert proc.returncode == 2, proc.stderr
    assert "--sweep must look like" in proc.stderr
