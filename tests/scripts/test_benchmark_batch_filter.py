"""Smoke test of scripts/benchmark_batch_filter.py (its --quick mode on the unicycle, run as a subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "benchmark_batch_filter.py"


@pytest.mark.slow
def test_quick_benchmark_runs(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--tasks", "unicycle", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())["unicycle"]
    assert data["episodes"]["unsafe_episodes"] == 0 and data["episodes"]["wall_s"] > 0
    assert all(row["batch_ms"] > 0 and row["singles_ms"] > 0 for row in data["filter call, backup (default)"])
    assert data["vector step"]["ratio"] > 0
