"""scripts/demo.py (a subprocess, slow tier): one frame per registered env; its options are DemoConfig's."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import safe_nav_envs

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "demo.py"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300, env=env)


@pytest.mark.slow
def test_one_frame_per_registered_env(tmp_path: Path) -> None:
    done = _run("--out", str(tmp_path), "--seed", "1")
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{p.short}.png" for p in safe_nav_envs.profiles())
    bad = _run("--seed", "-1")
    assert bad.returncode == 2 and "--seed" in bad.stderr
