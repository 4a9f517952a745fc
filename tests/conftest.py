"""Shared by the whole suite: a command line run in this process (the default tier) or as a real process (slow).

A subprocess pays a fresh interpreter's imports (torch, scipy, SymPy: seconds of CPU each time) and
runs beside the test workers; the same ``main(argv)`` called in the test's process gives the same
exit status, output and files. Tests that take ``entry_point`` run both ways: in-process in the
default tier, as a real process (``python -m agents``, a script) in the slow one.
"""

from __future__ import annotations

import io
import subprocess
from collections.abc import Callable, Sequence
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import pytest


@dataclass(frozen=True)
class Completed:
    """What a command line run gave back: its exit status and its output (``subprocess.CompletedProcess``'s)."""

    returncode: int
    stdout: str
    stderr: str


class EntryPoint:
    """Runs ``command + args`` as a subprocess, or ``main(args)`` in this process with ``cwd`` as working folder."""

    def __init__(self, real_process: bool, monkeypatch: pytest.MonkeyPatch) -> None:
        self.real_process = real_process
        self._monkeypatch = monkeypatch

    def __call__(
        self,
        command: Sequence[str],
        main: Callable[[list[str]], int],
        *args: str,
        cwd: Path,
        timeout: float = 600,
    ) -> Completed:
        if self.real_process:
            done = subprocess.run(
                [*command, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False
            )
            return Completed(done.returncode, done.stdout, done.stderr)
        out, err = io.StringIO(), io.StringIO()
        with self._monkeypatch.context() as patch, redirect_stdout(out), redirect_stderr(err):
            patch.chdir(cwd)
            try:
                code = main(list(args))
            except SystemExit as exit_:  # argparse's own errors, as the process would exit
                code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
        return Completed(code, out.getvalue(), err.getvalue())


@pytest.fixture
def in_process(monkeypatch: pytest.MonkeyPatch) -> EntryPoint:
    """An entry point called in this process."""
    return EntryPoint(False, monkeypatch)


@pytest.fixture
def real_process(monkeypatch: pytest.MonkeyPatch) -> EntryPoint:
    """An entry point run as a subprocess."""
    return EntryPoint(True, monkeypatch)


@pytest.fixture(
    params=[pytest.param(False, id="in_process"), pytest.param(True, id="subprocess", marks=pytest.mark.slow)]
)
def entry_point(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> EntryPoint:
    """Both: in this process (the default tier) and as a subprocess (the slow tier)."""
    return EntryPoint(request.param, monkeypatch)
