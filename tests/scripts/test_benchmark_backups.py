"""scripts/benchmark_backups.py: its options are BackupsBenchConfig's; a smoke run's JSON (a subprocess, slow tier)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "benchmark_backups.py"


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
def test_a_smoke_run_times_every_path_of_both_tasks() -> None:
    done = _run("--states", "3", "--repeats", "1", "--json")
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert set(out) == {"unicycle", "quadrotor"}
    assert out["unicycle"]["backup_names"] == ["left", "right", "straight"]
    for row in out.values():
        for path in ("primary", "backups", "plan"):
            assert 0 < row[path]["median_ms"] <= row[path]["p95_ms"]
    bad = _run("--states", "0")
    assert bad.returncode == 2 and "--states" in bad.stderr and "states must be" in bad.stderr
