"""Smoke test of scripts/benchmark_vector_env.py (a tiny budget, run as a subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "benchmark_vector_env.py"


@pytest.mark.slow
def test_tiny_benchmark_runs(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    argv = ["--num-envs", "1,4,8", "--sync-max-envs", "4", "--warmup", "2", "--steps", "3", "--repeats", "2"]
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
    assert data["config"]["sync_max_envs"] == 4 and data["config"]["num_envs"] == [1, 4, 8]
    tasks = [r["task"] for r in data["results"]][::3]  # every registered task (the subprocess's: the shipped ones)
    assert len(tasks) >= 2 and len(set(tasks)) == len(tasks)
    assert [(r["task"], r["num_envs"]) for r in data["results"]] == [(t, n) for t in tasks for n in (1, 4, 8)]
    for row in data["results"]:
        assert row["vector_entry_point"]["steps_per_s"] > 0
        assert ("sync" in row) == (row["num_envs"] <= 4)  # SyncVectorEnv not timed above N = 4


@pytest.mark.slow
def test_bad_option_is_an_argparse_error() -> None:
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--repeats", "0"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 2 and "--repeats" in proc.stderr


@pytest.mark.slow
def test_tiny_filtered_benchmark_times_episodes(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    argv = ["--tasks", "unicycle", "--num-envs", "1,4", "--warmup", "2", "--steps", "2", "--repeats", "2"]
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *argv, "--filter", "--episodes", "6", "--episode-envs", "4", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["config"]["filter"] is True  # every env behind the default CBF filter
    assert data["episodes"]["unicycle"]["episodes"] == 6 and data["episodes"]["unicycle"]["unsafe"] == 0
    assert all(row["sync"]["steps_per_s"] > 0 for row in data["results"])
