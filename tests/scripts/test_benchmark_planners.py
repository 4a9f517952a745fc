"""Smoke test of scripts/benchmark_planners.py (its --quick mode, run as a subprocess)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "benchmark_planners.py"


@pytest.mark.slow  # a benchmark run as a subprocess, as the other scripts' (the planners' own tests: tests/agents)
def test_quick_benchmark_runs(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--json", str(out)], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["quick"] is True and data["compile"] is False  # --quick: eager planners
    for task in ("unicycle", "quadrotor"):
        for planner in ("gmpc", "baseline", "mppi"):
            assert data[task][planner]["median_ms"] > 0
        assert data[task]["gmpc"]["evaluations"] >= 1
        speedup = data[task]["baseline"]["median_ms"] / data[task]["gmpc"]["median_ms"]
        assert data[task]["speedup"] == pytest.approx(speedup, rel=1e-12)  # GMPC against the paper-style baseline
    assert data["batched"]["episodes"] == 4
