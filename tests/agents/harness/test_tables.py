"""The comparison's tables with their intervals: Table I's cells and the paired comparisons."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from agents.harness.records import EpisodeRecord
from agents.harness.statistics import rate_interval
from agents.harness.summary import summarize
from agents.harness.tables import paired_markdown, paired_pairs, seeds_markdown, table_markdown

UNICYCLE = "SafeNav/Unicycle-v0"


def _records(costs: list[float], safe: list[bool] | None = None) -> list[EpisodeRecord]:
    safe = [True] * len(costs) if safe is None else safe
    return [
        EpisodeRecord(episode=i, seed=i, cost=c, safe=s, goal_reached=True, min_safety_margin=0.1 if s else -0.1,
                      length=10, terminated=False, agent_times=[1e-3] * 10)
        for i, (c, s) in enumerate(zip(costs, safe, strict=True))
    ]  # fmt: skip


def test_summary_intervals_and_table_cells() -> None:
    """Every cost, safety and goal cell carries its interval; 100 of 100 safe reads [96, 100] (Wilson)."""
    s = summarize(_records([1.0 + 0.01 * (i % 7) for i in range(100)]))
    assert s.safety_rate == 100.0 and s.safety_low == pytest.approx(100 * rate_interval(100, 100).low)
    assert s.cost_safe_low < s.cost_safe < s.cost_safe_high
    row = table_markdown({UNICYCLE: {"GMPC": s}}).splitlines()[2]
    cost = f"{s.cost_safe:.3f} [{s.cost_safe_low:.3f}, {s.cost_safe_high:.3f}]"
    assert row.startswith(f"| GMPC | {cost} | 100 [96, 100] |")


def test_one_episode_has_no_interval_and_no_safe_episode_no_cost() -> None:
    one = summarize(_records([2.0]))
    assert "| 2.000 | 100 [21, 100] |" in table_markdown({UNICYCLE: {"GMPC": one}})
    none_safe = summarize(_records([1.0, 2.0], [False, False]))
    assert "| n/a | 0 [0, 66] |" in table_markdown({UNICYCLE: {"GMPC": none_safe}})


def test_paired_pairs_order() -> None:
    names = ["GMPC", "MPPI", "MPPI-CBF", "GMPC-CBF", "SAC", "SAC-CBF", "SAC-HOCBF", "random-CBF", "LQR-CBF"]
    assert paired_pairs(names) == [
        ("GMPC-CBF", "MPPI-CBF"),
        ("GMPC", "MPPI"),
        ("MPPI-CBF", "MPPI"),
        ("GMPC-CBF", "GMPC"),
        ("SAC-CBF", "SAC"),
        ("SAC-HOCBF", "SAC"),
        ("SAC-CBF", "SAC-HOCBF"),
    ]
    assert paired_pairs(["PPO-CBF", "PPO-RCBF"]) == [("PPO-RCBF", "PPO-CBF")]
    # The IPOPT anchor, when run: GMPC against it under the same filter (the optimality gap).
    assert paired_pairs(["GMPC", "GMPC-CBF", "IPOPT", "IPOPT-CBF"]) == [
        ("GMPC-CBF", "IPOPT-CBF"),
        ("GMPC", "IPOPT"),
        ("GMPC-CBF", "GMPC"),
        ("IPOPT-CBF", "IPOPT"),
    ]


def test_paired_table_known_answer() -> None:
    """GMPC-CBF costs 0.9 of MPPI-CBF's on every start: -10.0 %, a point interval, over the starts both kept safe."""
    base = [1.0 + 0.1 * i for i in range(20)]
    mppi_safe = [i != 3 for i in range(20)]
    records = {
        UNICYCLE: {
            "GMPC-CBF": _records([0.9 * c for c in base]),
            "MPPI-CBF": _records(base, mppi_safe),
        }
    }
    lines = paired_markdown(records).splitlines()
    assert lines[0] == "| a vs b | unicycle cost change % | both safe | safe diff pp |"
    cost, n, safety = (c.strip() for c in lines[2].split("|")[2:5])
    assert cost == "-10.0 [-10.0, -10.0]" and n == "19"
    assert safety.startswith("5 [")  # one start more kept safe by GMPC-CBF: +5 percentage points
    assert paired_markdown({UNICYCLE: {"GMPC-CBF": _records(base)}}) == ""


def test_rates_of_a_thousand_episodes_get_a_decimal() -> None:
    """1,000 of 1,000 safe is [99.6, 100.0], which whole percent would print as [100, 100]."""
    s = summarize(_records([1.0 + 0.001 * (i % 13) for i in range(1000)]))
    assert "| 100.0 [99.6, 100.0] |" in table_markdown({UNICYCLE: {"GMPC": s}})


def test_seeds_table_known_answer() -> None:
    """Costs 1.0 and 1.2 over two seeds: 1.100 ± 0.141 [1.000, 1.200]; safety 100 and 90: 95 ± 7 [90, 100]."""
    one = summarize(_records([1.0] * 10))
    other = summarize(_records([1.2] * 9 + [5.0], [True] * 9 + [False]))
    text = seeds_markdown({0: {UNICYCLE: {"GMPC": one}}, 1: {UNICYCLE: {"GMPC": other}}})
    assert text.splitlines()[2] == "| GMPC | 1.100 ± 0.141 [1.000, 1.200] | 95 ± 7 [90, 100] |"
    assert seeds_markdown({0: {UNICYCLE: {"GMPC": one}}}).splitlines()[2] == "| GMPC | 1.000 | 100 |"


def test_seeds_csv_holds_the_tables_values_unformatted(tmp_path: Path) -> None:
    """The known answer above as ``seeds.csv``; a method without a safe episode: no cost spread (``nan``)."""
    from agents.harness.tables import write_seeds_csv

    one = summarize(_records([1.0] * 10))
    other = summarize(_records([1.2] * 9 + [5.0], [True] * 9 + [False]))
    unsafe = summarize(_records([2.0] * 4, [False] * 4))
    path = tmp_path / "seeds.csv"
    write_seeds_csv(path, {0: {UNICYCLE: {"GMPC": one, "MPPI": unsafe}}, 1: {UNICYCLE: {"GMPC": other}}})
    gmpc, mppi = csv.DictReader(path.open())
    assert (gmpc["task"], gmpc["method"], gmpc["seeds"], gmpc["cost_seeds"]) == ("unicycle", "GMPC", "2", "2")
    expected = {"cost_mean": 1.1, "cost_sd": 0.2 / 2**0.5, "cost_min": 1.0, "cost_max": 1.2}
    expected |= {"safety_mean": 95.0, "safety_sd": 10 / 2**0.5, "safety_min": 90.0, "safety_max": 100.0}
    for key, value in expected.items():
        assert float(gmpc[key]) == pytest.approx(value, rel=1e-12), key
    assert (mppi["method"], mppi["seeds"], mppi["cost_seeds"]) == ("MPPI", "1", "0")
    assert all(math.isnan(float(mppi[f"cost_{k}"])) for k in ("mean", "sd", "min", "max"))
    assert (float(mppi["safety_mean"]), float(mppi["safety_min"])) == (0.0, 0.0)
    assert math.isnan(float(mppi["safety_sd"]))  # one seed: no spread


def test_paired_csv_holds_the_tables_values_unformatted(tmp_path: Path) -> None:
    """The known answer above as ``paired.csv``: -10 % with a point interval, 19 both safe, +5 pp."""
    from agents.harness.tables import paired_comparisons, write_paired_csv

    base = [1.0 + 0.1 * i for i in range(20)]
    records = {
        UNICYCLE: {
            "GMPC-CBF": _records([0.9 * c for c in base]),
            "MPPI-CBF": _records(base, [i != 3 for i in range(20)]),
        }
    }
    path = tmp_path / "paired.csv"
    write_paired_csv(path, paired_comparisons(records))
    (row,) = list(csv.DictReader(path.open()))
    assert (row["task"], row["a"], row["b"], int(row["both_safe"])) == ("unicycle", "GMPC-CBF", "MPPI-CBF", 19)
    for key in ("cost_change_pct", "cost_change_low", "cost_change_high"):
        assert float(row[key]) == pytest.approx(-10.0)
    assert float(row["safety_diff_pp"]) == pytest.approx(5.0)
    assert paired_comparisons({UNICYCLE: {"GMPC-CBF": _records(base)}}) == []
