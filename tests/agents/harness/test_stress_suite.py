"""The stress suite's run configuration and command line (``agents.harness.stress_suite``), in-process."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.harness.stress_suite import StressSuiteConfig, parse_args


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--episodes", "0"], "--episodes"),
        (["--controllers", "randon"], "randon"),
        (["--tasks", "boat"], "boat"),
        (["--tasks", "multirobot", "--env-kwargs", "n_robots=8"], "env_kwargs must be a JSON object"),
        (["--no-controller-cases"], "no case to run"),
    ],
)
def test_bad_options_exit_2_naming_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    with pytest.raises(SystemExit) as exit_:
        parse_args([*args, "--out", str(tmp_path)])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_the_flags_before_the_glossary_rename_still_parse_with_a_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = parse_args(["--nominals", "random", "--tasks", "unicycle", "--out", str(tmp_path)])
    assert cfg.controllers == ("random",)
    assert "--nominals is deprecated: use --controllers" in capsys.readouterr().err
    cfg = parse_args(["--no-nominal", "--agents", "GMPC-CBF", "--tasks", "unicycle", "--out", str(tmp_path)])
    assert not cfg.controller_cases


def test_the_cases_of_a_run_in_table_order(tmp_path: Path) -> None:
    cfg = StressSuiteConfig(episodes=3, tasks=("unicycle",), controllers=("random",), out=str(tmp_path))
    cases = cfg.cases()
    assert [(c.method, c.start_set, c.episodes) for c in cases] == [  # type: ignore[union-attr]
        ("random-CBF", "env", 3),
        ("random-CBF", "certified", 3),
        ("random-CBF", "head_on", 3),
    ]


def test_filter_overrides_go_to_every_filtered_case_and_only_those(tmp_path: Path) -> None:
    cfg = StressSuiteConfig(
        episodes=2, tasks=("unicycle",), controllers=("random",), start_sets=("env",), scenarios=("mismatch",),
        scenario_methods=("random-CBF", "random"), scenario_episodes=2, filter_overrides='{"backup_blend": [0.5]}',
        out=str(tmp_path),
    )  # fmt: skip
    overrides = {c.method: c.filter_overrides for c in cfg.cases()}  # type: ignore[union-attr]
    assert overrides == {"random-CBF": {"backup_blend": (0.5,)}, "random": {}}
    for bad, match in (("[1]", "must be a JSON object"), ('{"backup_blend": [2]}', "backup_blend must be")):
        with pytest.raises(ValueError, match=match):
            StressSuiteConfig(episodes=2, tasks=("unicycle",), filter_overrides=bad, out=str(tmp_path))

