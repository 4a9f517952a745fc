"""Smoke test of scripts/benchmark_distributed.py (a tiny budget on a real 2-worker local Ray cluster)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("ray")
# A real local Ray cluster: the slow tier (issue 24, item 8).
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "benchmark_distributed.py"




def test_tiny_benchmark_runs_and_checks_the_records(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    argv = ["--tasks", "unicycle", "--methods", "random-CBF", "--episodes", "4", "--warmup-episodes", "1"]
    argv += ["--workers", "2", "--repeats", "2", "--no-compile", "--json", str(out)]
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *argv],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert [m["workers"] for m in data["modes"]] == [0, 2]
    assert all(len(m["walls_s"]) == 2 and m["median_s"] > 0 for m in data["modes"])


@pytest.mark.parametrize(
    ("argv", "names"),
    [
        (["--workers", "0"], "workers"),
        (["--methods", "GMPC-XYZ"], "GMPC-XYZ"),
        (["--tasks", "nowhere"], "nowhere"),
        (["--episodes", "0"], "episodes"),
    ],
)
def test_bad_option_names_the_problem(argv: list[str], names: str, tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *argv], capture_output=True, text=True, timeout=300, cwd=tmp_path, check=False
    )
    assert proc.returncode == 2 and names in proc.stderr
