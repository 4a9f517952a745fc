"""scripts/demo.py (a subprocess, slow tier): one frame per registered env; its options are DemoConfig's."""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

ScriptRunner = Callable[..., subprocess.CompletedProcess[str]]


@pytest.mark.slow
def test_one_frame_per_registered_env(tmp_path: Path, run_script: ScriptRunner) -> None:
    done = run_script("demo.py", "--out", str(tmp_path), "--seed", "1")
    assert done.returncode == 0, done.stderr
    # The subprocess registers the shipped tasks only (this process may hold tasks other tests registered).
    saved = sorted(Path(line.rsplit("saved ", 1)[1]).name for line in done.stdout.splitlines())
    assert sorted(p.name for p in tmp_path.iterdir()) == saved
    assert {"unicycle.png", "quadrotor.png", "multirobot.png"} <= set(saved)
    bad = run_script("demo.py", "--seed", "-1")
    assert bad.returncode == 2 and "--seed" in bad.stderr
