"""The price of safety: each filtered method against itself unfiltered, paired on the same starts."""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from pathlib import Path

import pytest

from agents.harness.cli import main
from agents.harness.methods import parse_method
from agents.harness.price_of_safety import intervention_stats, price_of_safety, unpriced
from agents.harness.records import EpisodeRecord
from agents.harness.tables import PRICE_OF_SAFETY_COLUMNS, paired_comparisons, write_price_of_safety_csv

UNICYCLE = "SafeNav/Unicycle-v0"
N = 20
BASE = [1.0 + 0.1 * i for i in range(N)]


def _records(
    costs: list[float],
    safe: list[bool] | None = None,
    goal: list[bool] | None = None,
    interventions: list[int] | None = None,
    run_seed: int = 0,
) -> list[EpisodeRecord]:
    """Ten-step episodes; the filter changes ``interventions[i]`` steps by 0.5 each, the largest change 0.1 i."""
    n = len(costs)
    safe = [True] * n if safe is None else safe
    goal = [True] * n if goal is None else goal
    changed = [0] * n if interventions is None else interventions
    return [
        EpisodeRecord(
            episode=i, seed=1000 * run_seed + i, cost=costs[i], safe=safe[i], goal_reached=goal[i],
            min_safety_margin=0.1 if safe[i] else -0.1, length=10, terminated=False, agent_times=[1e-3] * 10,
            filter_times=[1e-4] * 10 if interventions is not None else [], interventions=changed[i],
            action_change=0.5 * changed[i], correction_max=0.1 * i if interventions is not None else 0.0,
        )
        for i in range(n)
    ]  # fmt: skip


def _run() -> dict[str, dict[str, list[EpisodeRecord]]]:
    """PPO-CBF costs 1.2 x PPO on every start; PPO is unsafe on start 3; PPO-CBF misses the goal on starts 0, 1, 3."""
    changed = [i % 5 for i in range(N)]  # 0..4 of 10 steps: a mean share of 0.2
    reached = [i not in (0, 1, 3) for i in range(N)]
    return {
        UNICYCLE: {
            "PPO": _records(BASE, safe=[i != 3 for i in range(N)]),
            "PPO-CBF": _records([1.2 * c for c in BASE], goal=reached, interventions=changed),
            "PPO-HOCBF": _records(BASE, interventions=[0] * N),
            "PPO-shielded": _records(BASE),
            "PPO-shielded-CBF": _records([0.9 * c for c in BASE], interventions=[1] * N),
            "adversarial-CBF": _records(BASE, interventions=[5] * N),  # no unfiltered adversarial ran
            "GMPC": _records(BASE, run_seed=1),  # another run seed: other starts
            "GMPC-CBF": _records(BASE, interventions=[1] * N),
        }
    }


def test_known_answer_on_the_episodes_both_kept_safe() -> None:
    rows = {r.method: r for r in price_of_safety(_run())}
    assert list(rows) == ["PPO-CBF", "PPO-HOCBF", "PPO-shielded-CBF"]  # GMPC-CBF: no common start
    ppo = rows["PPO-CBF"]
    assert (ppo.task, ppo.unfiltered, ppo.episodes, ppo.both_safe) == ("unicycle", "PPO", N, N - 1)
    assert ppo.cost_change is not None and ppo.cost_change.n == N - 1
    assert ppo.cost_change.estimate == pytest.approx(20.0)
    assert ppo.cost_change.low == pytest.approx(20.0) and ppo.cost_change.high == pytest.approx(20.0)
    # Start 3 is not both safe: the goal change counts starts 0 and 1 only, over 19 starts.
    assert ppo.goal_change is not None and ppo.goal_change.n == N - 1
    assert ppo.goal_change.estimate == pytest.approx(-2 / 19)
    assert ppo.goal_change.low <= ppo.goal_change.estimate <= ppo.goal_change.high <= 0.0
    # The safety change and the filter's activity: over every paired start.
    assert ppo.safety_change.estimate == pytest.approx(1 / N) and ppo.safety_change.n == N
    assert ppo.interventions.share.estimate == pytest.approx(0.2) and ppo.interventions.share.n == N
    assert ppo.interventions.share.low < 0.2 < ppo.interventions.share.high
    assert ppo.interventions.correction.estimate == pytest.approx(0.1)  # 0.5 x (i % 5) / 10 steps
    assert ppo.interventions.correction_max == pytest.approx(0.1 * (N - 1))
    # The paired comparisons' own row for the pair: the same cost change, interval and all.
    (paired,) = [c for c in paired_comparisons(_run()) if (c.a, c.b) == ("PPO-CBF", "PPO")]
    assert paired.cost_change == ppo.cost_change and paired.both_safe == ppo.both_safe
    shielded = rows["PPO-shielded-CBF"]
    assert shielded.unfiltered == "PPO-shielded" and shielded.cost_change is not None
    assert shielded.cost_change.estimate == pytest.approx(-10.0) and shielded.goal_change is not None
    assert shielded.goal_change.estimate == 0.0 and shielded.interventions.share.estimate == pytest.approx(0.1)
    assert rows["PPO-HOCBF"].interventions.share.estimate == 0.0
    assert unpriced(_run()) == [("unicycle", "adversarial-CBF")]


def test_no_episode_both_safe_has_no_cost_or_goal_change() -> None:
    crashed, filtered = _records(BASE[:3], safe=[False] * 3), _records(BASE[:3], interventions=[2] * 3)
    run = {UNICYCLE: {"SAC": crashed, "SAC-CBF": filtered}}
    (row,) = price_of_safety(run)
    assert row.both_safe == 0 and row.cost_change is None and row.goal_change is None
    assert row.safety_change.estimate == 1.0 and row.interventions.share.estimate == pytest.approx(0.2)


def test_records_from_before_the_largest_correction_give_no_maximum() -> None:
    old = [replace(r, correction_max=None) for r in _records(BASE, interventions=[1] * N)]
    stats = intervention_stats(old)
    assert math.isnan(stats.correction_max) and stats.correction.estimate == pytest.approx(0.05)
    with pytest.raises(ValueError, match="at least one"):
        intervention_stats([])


def test_the_csv_holds_the_values_unrounded(tmp_path: Path) -> None:
    path = tmp_path / "price_of_safety.csv"
    write_price_of_safety_csv(path, price_of_safety(_run()))
    with path.open() as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames or ()) == PRICE_OF_SAFETY_COLUMNS
        rows = {r["method"]: r for r in reader}
    ppo = rows["PPO-CBF"]
    assert (ppo["task"], ppo["unfiltered"], int(ppo["episodes"]), int(ppo["both_safe"])) == ("unicycle", "PPO", N, 19)
    assert float(ppo["cost_change_pct"]) == pytest.approx(20.0)
    assert float(ppo["goal_change_pp"]) == pytest.approx(-200 / 19)
    assert float(ppo["safety_change_pp"]) == pytest.approx(5.0)
    assert float(ppo["intervention_share_pct"]) == pytest.approx(20.0)
    assert float(ppo["correction_mean"]) == pytest.approx(0.1) and float(ppo["correction_max"]) == pytest.approx(1.9)
    write_price_of_safety_csv(path, [])
    assert path.read_text().splitlines() == [",".join(PRICE_OF_SAFETY_COLUMNS)]


def test_compare_quick_prices_every_filtered_method_with_its_unfiltered_run(tmp_path: Path) -> None:
    methods = ["random", "random-CBF", "random-HOCBF", "adversarial-CBF"]
    assert main(["compare", "--quick", "--envs", "unicycle", "--methods", *methods, "--out", str(tmp_path)]) == 0
    with (tmp_path / "price_of_safety.csv").open() as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames or ()) == PRICE_OF_SAFETY_COLUMNS
        rows = list(reader)
    names = {parse_method(m).name for m in methods}
    expected = {
        ("unicycle", m.name, m.without_filter.name)
        for m in map(parse_method, methods)
        if m.filtered and m.without_filter.name in names
    }
    assert {(r["task"], r["method"], r["unfiltered"]) for r in rows} == expected
    assert len(expected) == 2  # random-CBF and random-HOCBF; adversarial-CBF has no unfiltered run
    for r in rows:
        assert int(r["episodes"]) == 2 and 0.0 <= float(r["intervention_share_pct"]) <= 100.0
        assert float(r["correction_max"]) >= float(r["correction_mean"]) >= 0.0
    assert (tmp_path / "price_of_safety.md").stat().st_size > 0
