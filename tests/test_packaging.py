"""Packaging kept honest (issue 24, item 9): the wheel installs and runs outside the checkout.

The wheel is built from the checkout, installed into a fresh virtual environment (with the
system site-packages for its dependencies: torch, gymnasium, ... are already installed, and
this test is about the package's own files), and ``safe-nav compare --quick`` runs from a
directory that is not the checkout, importing the installed copy, not the source tree. Slow
tier: a build and a short comparison.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _run(args: list[str], cwd: Path, timeout: float = 900) -> subprocess.CompletedProcess[str]:
    # Without PYTHONPATH: a checkout on it would shadow the installed wheel the test is about.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False, env=env)


def test_the_wheel_runs_compare_quick_outside_the_checkout(tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    built = _run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", str(dist), str(ROOT)],
        tmp_path,
    )
    assert built.returncode == 0, built.stderr
    (wheel,) = dist.glob("safe_nav-*.whl")
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(system_site_packages=True, with_pip=True).create(env_dir)
    python = env_dir / "bin" / "python"
    installed = _run([str(python), "-m", "pip", "install", "--no-deps", "--force-reinstall", str(wheel)], tmp_path)
    assert installed.returncode == 0, installed.stderr
    where = tmp_path / "elsewhere"
    where.mkdir()
    probe = _run(
        [
            str(python),
            "-c",
            "import agents, safe_nav_envs, wrappers, json; "
            "print(json.dumps([agents.__file__, safe_nav_envs.__file__, wrappers.__file__]))",
        ],
        where,
    )
    assert probe.returncode == 0, probe.stderr
    assert all(str(env_dir) in path for path in json.loads(probe.stdout))  # the installed copy, not the checkout
    ran = _run(
        [
            str(env_dir / "bin" / "safe-nav"),
            "compare",
            "--quick",
            "--envs",
            "unicycle",
            "--methods",
            "random",
            "random-CBF",
            "SAC-CBF",
            "--out",
            str(where / "results"),
        ],
        where,
    )
    assert ran.returncode == 0, ran.stderr[-2000:]
    rows = (where / "results" / "table.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("task,method")  # the header and three rows (a shipped policy too)
