"""The optimality-gap harness: its config's errors, the report's arithmetic, the run cache, one real GMPC run."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from agents.harness.optimality_gap import GapConfig, GapRun, _cached, gap_report, run_method


def _run(method: str, variant: str, cost: list[float], safe: list[bool]) -> GapRun:
    return GapRun("unicycle", method, variant, {}, cost, safe, [1.0, 2.0, 3.0], {}, 0.0)


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"episodes": 0}, "episodes"),
        ({"variants": ("single", "nope")}, "variants"),
        ({"variants": ()}, "variants"),
        ({"method": "MPPI"}, "method"),
        ({"reference": "GMPC"}, "reference"),
        ({"gmpc_overrides": ("max_iterations",)}, "gmpc_overrides"),
        ({"gmpc_overrides": ("max_iterations=forty",)}, "gmpc_overrides"),
        ({"tasks": ()}, "tasks"),
    ],
)
def test_bad_gap_config_is_a_clear_error(fields: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GapConfig(**fields)  # type: ignore[arg-type]


def test_overrides_parse_and_single_runs_first() -> None:
    cfg = GapConfig(variants=("p4", "single", "centre"), gmpc_overrides=("max_iterations=40", "tol_change = 1e-6"))
    assert cfg.extra_overrides() == {"max_iterations": 40, "tol_change": 1e-6}
    assert cfg.ordered_variants() == ("single", "p4", "centre")


def test_report_pairs_on_the_safe_starts_and_states_the_gap_closed() -> None:
    """Single 1.1, variant 1.05, reference 1.0 on the starts all keep safe: half the gap closed."""
    ref = _run("IPOPT", "", [1.0, 1.0, 5.0], [True, True, True])
    single = _run("GMPC", "single", [1.1, 1.1, 9.0], [True, True, False])
    multi = _run("GMPC", "centre", [1.05, 1.05, 5.0], [True, True, False])
    report = gap_report({"unicycle": [ref, single, multi]})
    assert "| unicycle | centre | +5.00 [+5.00, +5.00] (2 both safe, 2 b cheaper) |" in report
    assert "-4.55 [-4.55, -4.55] (2 both safe, 0 b cheaper) | 50 (2) |" in report
    # median / p95 / p99 of the per-step times 1, 2, 3 ms; no goal column in a run without one (older files)
    assert "| unicycle | GMPC | single | 1.1000 | 2/3 | - | 2.00 | 2.90 | 2.98 | 0.0 |" in report
    with_goal = dataclasses.replace(single, goal=[True, False, True])
    assert "| unicycle | GMPC | single | 1.1000 | 2/3 | 2/3 | 2.00 |" in gap_report({"unicycle": [ref, with_goal]})


def test_a_cached_run_is_read_not_rerun(tmp_path: Path) -> None:
    run = _run("IPOPT", "", [1.0], [True])
    path = tmp_path / "r.json"
    path.write_text(json.dumps(dataclasses.asdict(run)))

    def fail() -> GapRun:
        raise AssertionError("rerun")

    assert _cached(path, fail) == run
    fresh = _cached(tmp_path / "new.json", lambda: run)
    assert fresh == run and (tmp_path / "new.json").exists()


def test_run_method_counts_the_start_wins_over_episodes() -> None:
    run = run_method("unicycle", "GMPC", {"initial_plans": ("shifted", "centre"), "max_iterations": 2}, 1, 0)
    assert set(run.start_wins) == {"shifted", "centre"}
    assert len(run.cost) == 1 and sum(run.start_wins.values()) == len(run.agent_ms) > 0
    assert 1 <= run.evaluations_per_step <= 3  # the first evaluation and at most 2 iterations
    assert len(run.goal) == 1 and isinstance(run.goal[0], bool)
