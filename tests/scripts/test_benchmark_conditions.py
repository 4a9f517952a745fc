"""Smoke test of scripts/benchmark_conditions.py (its --quick mode, run as a subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "benchmark_conditions.py"


@pytest.mark.slow
def test_quick_benchmark_runs(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--candidates", "compiled,torch", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    for case in ("unicycle", "quadrotor exact"):
        for name in ("compiled", "torch"):
            row = data[case][name]
            assert "error" not in row, row
            assert row["median_us"] > 0 and row["build_s"] >= 0
