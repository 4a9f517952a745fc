"""scripts/sweep_backup_blend.py: the ladders it parses, the options it refuses, and a tiny run's rows."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest


@pytest.fixture(scope="module")
def sweep(load_script: Callable[[str], ModuleType]) -> ModuleType:
    return load_script("sweep_backup_blend.py")


def test_a_ladder_is_numbers_separated_by_slashes(sweep: ModuleType) -> None:
    assert sweep.ladder("0.5/0.25") == (0.5, 0.25)
    assert sweep.ladder("") == () and sweep.ladder(" ") == ()
    with pytest.raises(ValueError, match="not numbers separated by '/'"):
        sweep.ladder("0.5,x")
    with pytest.raises(ValueError, match="strictly decreasing"):
        sweep.ladder("0.25/0.5")


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--methods", "SAC"], "methods must be filtered methods"),
        (["--ladders", "0.5/2"], "strictly decreasing"),
        (["--episodes", "0"], "episodes"),
        (["--tasks", "nope"], "nope"),
    ],
)
def test_a_bad_option_is_a_clear_error(
    sweep: ModuleType, argv: list[str], match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        sweep.main(argv)
    assert exit_.value.code == 2 and match in capsys.readouterr().err


def test_a_tiny_run_pairs_every_ladder_with_no_blends(sweep: ModuleType, tmp_path: Path) -> None:
    out = tmp_path / "rows.json"
    argv = ["--tasks", "unicycle", "--methods", "PPO-CBF", "--episodes", "2", "--ladders", "0.5", "--json", str(out)]
    rows = sweep.main(argv)
    assert [r["ladder"] for r in rows] == ["", "0.5"]  # the baseline is run first even when not asked for
    assert json.loads(out.read_text()) == rows
    first = rows[0]
    assert first["cost_change_pct"] == [0.0, 0.0, 0.0] and first["blend_steps"] == 0
    for row in rows:
        assert row["safe"] == 2 and row["filter_median_ms"] > 0 and row["mean_correction"] >= 0
