"""Records: what identifies a run for resuming, and the fields a record holds."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import pytest

from agents.harness.records import EpisodeRecord, append_record, describe, load_records
from wrappers import CBFSafetyFilter


def test_env_description_names_the_filter() -> None:
    """A resume must not mix records of two filters that differ only by a default argument."""
    default = describe(CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0")))
    paper = describe(CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0", barrier_form="paper")))
    assert "barrier_form=backup" in default and "filter_config=SafetyFilterConfig(" in default
    assert default != paper


def _record(**fields: object) -> EpisodeRecord:
    base: dict[str, object] = dict(
        episode=0, seed=1, cost=1.0, safe=True, goal_reached=False, min_safety_margin=0.1, length=4,
        terminated=False, agent_times=[0.0] * 4, filter_times=[0.0] * 4, interventions=1, action_change=0.6,
    )  # fmt: skip
    return EpisodeRecord(**{**base, **fields})  # type: ignore[arg-type]


def test_the_correction_fields_round_trip_and_older_records_load_without_them(tmp_path: Path) -> None:
    path = tmp_path / "run.jsonl"
    record = _record(correction_max=0.4)
    append_record(path, record)
    assert load_records(path) == {0: record}
    assert record.intervention_share == 0.25 and record.correction_mean == pytest.approx(0.15)
    # A line written before correction_max (and action_change) existed reads with their defaults.
    old = {k: v for k, v in json.loads(path.read_text()).items() if k not in ("correction_max", "action_change")}
    path.write_text(json.dumps(old) + "\n")
    loaded = load_records(path)[0]
    assert loaded.correction_max is None and loaded.action_change == 0.0 and loaded.intervention_share == 0.25


@pytest.mark.parametrize("bad", [-0.1, math.nan, math.inf, "0.4", True])
def test_a_bad_largest_correction_is_never_written(tmp_path: Path, bad: object) -> None:
    with pytest.raises(ValueError, match="correction_max"):
        append_record(tmp_path / "run.jsonl", _record(correction_max=bad))
    assert not (tmp_path / "run.jsonl").exists()
