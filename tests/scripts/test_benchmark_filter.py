"""Smoke test of scripts/benchmark_filter.py's ``--sweep`` (run as a subprocess)."""

from __future__ import annotations

import json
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
def test_sweep_gives_one_row_per_value(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = _run("--sweep", "multirobot n_robots=1,2", "--episodes", "1", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["config"]["episodes"] == 1
    sweep = data["sweep"]
    assert (sweep["task"], sweep["arg"], sweep["episodes"]) == ("SafeNav/MultiRobot-v0", "n_robots", 1)
    assert [r["value"] for r in sweep["rows"]] == [1, 2]
    for row in sweep["rows"]:  # a build time and a time per call; one safe episode each
        assert row["build_s"] > 0 and row["median_ms"] > 0 and row["p95_ms"] >= row["median_ms"]
        assert row["safe_pct"] == 100.0 and 0 <= row["active_pct"] <= 100 and row["infeasible_pct"] >= 0


@pytest.mark.slow
def test_a_bad_sweep_exits_2_naming_the_format() -> None:
    proc = _run("--sweep", "multirobot n_robots=x")  # not JSON (one process: each one imports torch)
    assert proc.returncode == 2, proc.stderr
    assert "--sweep must look like" in proc.stderr
