"""scripts/gmpc_multistart_gap.py: its options are GapConfig's, and a bad one is an argparse error naming it."""

from __future__ import annotations

import subprocess
from collections.abc import Callable

import pytest

from agents.harness.config_cli import parse_config
from agents.harness.optimality_gap import GapConfig

ScriptRunner = Callable[..., subprocess.CompletedProcess[str]]


def test_a_bad_variant_is_an_argparse_error_naming_its_option(capsys: pytest.CaptureFixture[str]) -> None:
    """In process: the script's command line is GapConfig's (``parse_config``)."""
    with pytest.raises(SystemExit) as exit_:
        parse_config(GapConfig, ["--variants", "single,nope"], doc="gap")
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--variants" in err and "nope" in err


@pytest.mark.slow
def test_the_options_are_the_config_fields_and_a_bad_variant_names_its_option(run_script: ScriptRunner) -> None:
    bad = run_script("gmpc_multistart_gap.py", "--variants", "single,nope")
    assert bad.returncode == 2 and "--variants" in bad.stderr and "nope" in bad.stderr
    usage = bad.stderr.split("error:")[0]  # argparse prints the usage line first
    for option in ("--tasks", "--episodes", "--variants", "--gmpc-overrides", "--reference", "--out"):
        assert option in usage
