"""``agents.harness.brake_study``: a small run reports every brake backup and the union (known bounds)."""

from __future__ import annotations

from agents.harness.brake_study import BrakeStudyConfig, run


def test_small_run_reports_every_brake_and_the_union() -> None:
    out = run(BrakeStudyConfig(set_states=200, set_steps=60, states=300))
    for name in ("brake", "firm_vertical", "gentle"):
        assert out[name]["rise"] <= 1e-10 and out[name]["drift"] < 0.08
    union, primary = out["all (the union)"], out["brake alone"]
    assert all(union[k] >= primary[k] for k in primary)
