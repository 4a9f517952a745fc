"""The scripts' tests: one way to run a script of ``scripts/`` as the user does, a subprocess from the checkout."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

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


@pytest.fixture(scope="session")
def load_script() -> Callable[[str], ModuleType]:
    """``load_script(name)``: ``scripts/<name>`` imported as a module (its ``main`` then runs in this process)."""

    def load(name: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(Path(name).stem, ROOT / "scripts" / name)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses resolve the module's annotations through sys.modules
        spec.loader.exec_module(module)
        return module

    return load
