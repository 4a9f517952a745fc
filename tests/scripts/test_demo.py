"""scripts/demo.py (a subprocess, slow tier): one frame per registered env; its options are DemoConfig's."""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

import safe_nav_envs

ScriptRunner = Callable[..., subprocess.CompletedProcess[str]]


@pytest.mark.slow
def test_one_frame_per_registered_env(tmp_path: Path, run_script: ScriptRunner) -> None:
    done = run_script("demo.py", "--out", str(tmp_path), "--seed", "1")
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{p.short}.png" for p in safe_nav_envs.profiles())
    bad = run_script("demo.py", "--seed", "-1")
    assert bad.returncode == 2 and "--seed" in bad.stderr
