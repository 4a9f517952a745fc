"""Smoke test of scripts/benchmark_planners.py (its --quick mode, run as a subprocess)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "benchmark_planners.py"


def test_quick_benchmark_runs(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--json", str(out)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "speed-up GMPC vs baseline" in proc.stdout
    data = json.loads(out.read_text())
    for task in ("unicycle", "quadrotor"):
        for planner in ("gmpc", "baseline", "mppi"):
            assert data[task][planner]["median_ms"] > 0
        assert data[task]["gmpc"]["evaluations"] >= 1
    assert data["batched"]["episodes"] == 4
