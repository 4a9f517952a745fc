"""Smoke test of scripts/robust_filter_benchmark.py (a tiny budget, run as a subprocess; its ``--json`` file)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "robust_filter_benchmark.py"


@pytest.mark.slow
def test_tiny_benchmark_writes_one_row_per_cell(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    argv = ["--env", "unicycle", "--bounds", "0.1", "--nominals", "random", "--kinds", "gust,ball", "--episodes", "4"]
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *argv, "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["config"]["episodes"] == 4 and data["config"]["bounds"] == [0.1]
    cells = [(r["d"], r["nominal"], r["kind"]) for r in data["rows"]]
    assert cells == [(0.1, "random", "gust"), (0.1, "random", "ball")]
    for row in data["rows"]:
        nominal, robust = row["nominal_filter"], row["robust_0.1"]
        assert 0 <= nominal["safe_pct"] <= 100 and robust["certified_pct"] <= nominal["certified_pct"]
        assert robust["safe_pct_certified"] == 100.0  # the robust filter's guarantee, from the starts it certifies
