"""scripts/benchmark_backups.py: its options are BackupsBenchConfig's; a smoke run's JSON (a subprocess, slow tier)."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable

import pytest

ScriptRunner = Callable[..., subprocess.CompletedProcess[str]]


@pytest.mark.slow
def test_a_smoke_run_times_every_path_of_both_tasks(run_script: ScriptRunner) -> None:
    done = run_script("benchmark_backups.py", "--states", "3", "--repeats", "1", "--json")
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert set(out) == {"unicycle", "quadrotor"}
    assert out["unicycle"]["backup_names"] == ["left", "right", "straight"]
    for row in out.values():
        for path in ("primary", "backups", "plan", "no_blend"):
            assert 0 < row[path]["median_ms"] <= row[path]["p95_ms"]
        assert row["fallback_states"]["count"] >= 0  # the adversarial loops' fallback states, timed where found
        if row["fallback_states"]["count"]:
            assert 0 < row["backups_at_fallback"]["median_ms"] <= row["backups_at_fallback"]["p95_ms"]
    bad = run_script("benchmark_backups.py", "--states", "0")
    assert bad.returncode == 2 and "--states" in bad.stderr and "states must be" in bad.stderr
