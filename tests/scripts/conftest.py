"""The scripts' tests: one way to run a script of ``scripts/`` as the user does, a subprocess from the checkout."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: ``run_script(name, *args)``: ``python scripts/<name> *args`` from the checkout, its output captured.
ScriptRunner = Callable[..., subprocess.CompletedProcess[str]]


@pytest.fixture
def run_script() -> ScriptRunner:
    """Run ``scripts/<name>`` with ``args`` (the checkout first on ``PYTHONPATH``, matplotlib headless)."""

    def run(name: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
        script = str(ROOT / "scripts" / name)
        return subprocess.run(
            [sys.executable, script, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env
        )

    return run
