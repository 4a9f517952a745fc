"""The comparison's tables: Table I's layout, one filter against another, paired comparisons, the price of safety.

:func:`table_markdown` lays out the summaries of :func:`agents.harness.comparison.run_comparison`
as the paper's Table I (one row per method, the tasks side by side); :func:`filter_change_markdown`
sets each filtered method's rows under two filters side by side: the default filter (``-CBF``)
against the paper's barriers (``-HOCBF``), or the robust filter (``-RCBF``) against the default one;
:func:`paired_markdown` sets methods against each other on the same starts (GMPC against MPPI under
each filter, each filtered method against its unfiltered self), with the paired differences' 95 %
intervals (:mod:`agents.harness.statistics`); :func:`price_of_safety_markdown` and
:func:`write_price_of_safety_csv` render :func:`agents.harness.price_of_safety.price_of_safety`. Each
table has its CSV file with the same values unrounded.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from agents.harness.comparison import parse_method
from agents.harness.price_of_safety import PriceOfSafety
from agents.harness.records import EpisodeRecord
from agents.harness.statistics import Interval, format_interval, paired_difference, paired_relative_difference
from agents.harness.summary import Summary
from safe_nav_envs import get_profile

__all__ = [
    "PRICE_OF_SAFETY_COLUMNS",
    "TWINS",
    "PairedComparison",
    "filter_change_markdown",
    "filter_pairs",
    "paired_comparisons",
    "paired_markdown",
    "paired_pairs",
    "price_of_safety_markdown",
    "seeds_markdown",
    "step_time",
    "table_markdown",
    "write_csv",
    "write_filter_change_csv",
    "write_paired_csv",
    "write_price_of_safety_csv",
    "write_seeds_csv",
]


def _fmt(value: float, digits: int) -> str:
    return "n/a" if math.isnan(value) else f"{value:.{digits}f}"


def _names(mappings: Iterable[Mapping[str, object]]) -> list[str]:
    """The keys of ``mappings`` in first-seen order (methods across tasks, tasks across seeds)."""
    return list(dict.fromkeys(k for m in mappings for k in m))


def _rate_digits(n_episodes: int) -> int:
    """Decimals of a rate in %: none below 1,000 episodes, one from there (1,000 of 1,000 is [99.6, 100])."""
    return 0 if n_episodes < 1000 else 1


def step_time(summary: Summary) -> float:
    """Median agent time plus median filter time per step, in s (the table's time column)."""
    filt = 0.0 if math.isnan(summary.filter_time_median) else summary.filter_time_median
    return summary.step_time_median + filt


def _task_grid(
    label: str, env_ids: Sequence[str], columns: Sequence[str], rows: Iterable[tuple[str, list[str]]]
) -> str:
    """A Markdown table: a ``label`` column, then ``columns`` per task (the first prefixed with its short name).

    Args:
        label: The first column's header.
        env_ids: The tasks, in column order.
        columns: One task's column headers.
        rows: ``(first cell, cells)``, ``len(cells) == len(columns) * len(env_ids)``.
    """
    heads = (f"{get_profile(e).short} " + " | ".join(columns) for e in env_ids)
    lines = [f"| {label} | " + " | ".join(heads) + " |", "|---|" + "---|" * (len(columns) * len(env_ids))]
    lines += [f"| {name} | " + " | ".join(cells) + " |" for name, cells in rows]
    return "\n".join(lines) + "\n"


def table_markdown(summaries: Mapping[str, Mapping[str, Summary]]) -> str:
    """Table I's layout: one row per method, cost / safety % / time per step for each task side by side.

    ``cost`` is the mean over safe episodes (the paper's reading), ``time`` the
    median agent plus filter time per step; cost, safety and goal rates carry their 95 %
    intervals in brackets (:class:`~agents.harness.summary.Summary`: bootstrap, Wilson).
    """
    env_ids = list(summaries)
    methods = _names(summaries.values())
    rows: list[tuple[str, list[str]]] = []
    for m in methods:
        cells = []
        for e in env_ids:
            s = summaries[e].get(m)
            if s is None:
                cells += ["", "", "", ""]
            else:
                rate_digits = _rate_digits(s.n_episodes)
                cells += [
                    format_interval(s.cost_safe, s.cost_safe_low, s.cost_safe_high, 3),
                    format_interval(s.safety_rate, s.safety_low, s.safety_high, rate_digits),
                    format_interval(s.goal_rate, s.goal_low, s.goal_high, rate_digits),
                    _fmt(1e3 * step_time(s), 2),
                ]
        rows.append((m, cells))
    return _task_grid("method", env_ids, ("cost", "safe %", "goal %", "time/step ms"), rows)


#: The filter comparisons of :func:`filter_change_markdown`, by the twin suffix: ``"HOCBF"`` sets the
#: default filter (``-CBF``) against the paper's barriers (``-HOCBF``), ``"RCBF"`` the robust filter
#: (``-RCBF``) against the default one (``-CBF``: the price of robustness).
TWINS = ("HOCBF", "RCBF")


def filter_pairs(summaries: Mapping[str, Mapping[str, Summary]], twin: str = "HOCBF") -> list[tuple[str, str]]:
    """The ``(base name, variant name)`` twins of which some task in ``summaries`` has both, in first-seen order.

    ``twin="HOCBF"``: ``(X-HOCBF, X-CBF)``; ``twin="RCBF"``: ``(X-CBF, X-RCBF)`` (:data:`TWINS`).
    Names :func:`parse_method` does not read are skipped.

    Raises:
        ValueError: ``twin`` not in :data:`TWINS`.
    """
    if twin not in TWINS:
        raise ValueError(f"twin must be one of {TWINS}, got {twin!r}")
    pairs: dict[tuple[str, str], None] = {}
    for by_method in summaries.values():
        for name in by_method:
            try:
                method = parse_method(name)
            except ValueError:
                continue
            if not (method.overrides_name in by_method and method.name != method.overrides_name):
                continue
            if twin == "HOCBF" and method.explicit_barriers:
                pairs[(method.name, method.overrides_name)] = None
            elif twin == "RCBF" and method.robust:
                pairs[(method.overrides_name, method.name)] = None
    return list(pairs)


def _cost_change(variant: Summary, base: Summary) -> float:
    """The variant's cost over safe episodes against its base twin's, in % of the latter (NaN if undefined)."""
    if math.isnan(variant.cost_safe) or math.isnan(base.cost_safe) or base.cost_safe == 0:
        return math.nan
    return 100.0 * (variant.cost_safe - base.cost_safe) / base.cost_safe


def _suffix(name: str) -> str:
    """The filter suffix of a method name without its dash (``"CBF"``, ``"HOCBF"``, ``"RCBF"``)."""
    return name.rsplit("-", 1)[-1]


def filter_change_markdown(summaries: Mapping[str, Mapping[str, Summary]], twin: str = "HOCBF") -> str:
    """One filter against another: one row per filtered method, each task side by side.

    ``twin="HOCBF"``: the default filter against the paper's barriers; ``twin="RCBF"``: the
    robust filter against the default one. Per task: the cost change of the variant (``-CBF``,
    resp. ``-RCBF``) against its base twin (``-HOCBF``, resp. ``-CBF``), in % of the base cost
    (both the mean over safe episodes; negative: the variant is cheaper), and both safety
    rates. Rows (:func:`filter_pairs`) are named by the method without its filter suffix;
    cells of a task lacking either twin are empty. An empty string if no task has a pair.
    """
    pairs = filter_pairs(summaries, twin)
    if not pairs:
        return ""
    env_ids = list(summaries)
    base_s, variant_s = _suffix(pairs[0][0]), _suffix(pairs[0][1])
    rows: list[tuple[str, list[str]]] = []
    for base_name, variant_name in pairs:
        cells = []
        for e in env_ids:
            base, variant = summaries[e].get(base_name), summaries[e].get(variant_name)
            if base is None or variant is None:
                cells += ["", "", ""]
            else:
                change = _cost_change(variant, base)
                cells += [
                    "n/a" if math.isnan(change) else f"{change:+.1f}",
                    _fmt(base.safety_rate, 0),
                    _fmt(variant.safety_rate, 0),
                ]
        rows.append((variant_name[: -len(variant_s) - 1], cells))
    return _task_grid("filtered method", env_ids, ("cost change %", f"{base_s} safe %", f"{variant_s} safe %"), rows)


def write_filter_change_csv(path: Path, summaries: Mapping[str, Mapping[str, Summary]], twin: str = "HOCBF") -> None:
    """One row per (task, twin pair) of :func:`filter_change_markdown`, unrounded (a header only if none)."""
    pairs = filter_pairs(summaries, twin)
    base_s, variant_s = ("hocbf", "cbf") if twin == "HOCBF" else ("cbf", "rcbf")
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(
            [
                "task",
                "method",
                f"{base_s}_method",
                f"{variant_s}_method",
                f"cost_safe_{base_s}",
                f"cost_safe_{variant_s}",
                "cost_change_pct",
                f"safety_rate_{base_s}",
                f"safety_rate_{variant_s}",
            ]
        )
        for env_id, by_method in summaries.items():
            for base_name, variant_name in pairs:
                base, variant = by_method.get(base_name), by_method.get(variant_name)
                if base is None or variant is None:
                    continue
                writer.writerow(
                    [
                        get_profile(env_id).short,
                        variant_name[: -len(variant_s) - 1],
                        base_name,
                        variant_name,
                        base.cost_safe,
                        variant.cost_safe,
                        _cost_change(variant, base),
                        base.safety_rate,
                        variant.safety_rate,
                    ]
                )


def write_csv(path: Path, summaries: Mapping[str, Mapping[str, Summary]]) -> None:
    """One row per (task, method) with every :class:`Summary` field."""
    fields = [f.name for f in dataclasses.fields(Summary)]
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["task", "method", *fields, "step_time"])
        for env_id, by_method in summaries.items():
            for name, s in by_method.items():
                writer.writerow([get_profile(env_id).short, name, *(getattr(s, f) for f in fields), step_time(s)])


def paired_pairs(names: Sequence[str]) -> list[tuple[str, str]]:
    """The ``(a, b)`` method pairs :func:`paired_markdown` compares, of those among ``names``, in a fixed order.

    GMPC against MPPI with the same filter (``GMPC-CBF`` vs ``MPPI-CBF``, ``GMPC`` vs ``MPPI``,
    ...: the paper's question), GMPC against the IPOPT anchor likewise (``GMPC`` vs ``IPOPT``: the
    optimality gap), then every filtered method against its unfiltered self
    (``X-CBF`` vs ``X``, ``X-HOCBF`` vs ``X``, ``X-RCBF`` vs ``X``: what the filter costs), then
    the filter twins of :func:`filter_change_markdown` (``X-CBF`` vs ``X-HOCBF``, ``X-RCBF`` vs
    ``X-CBF``: its cost changes, here with their intervals).
    """
    present = set(names)
    pairs: list[tuple[str, str]] = []
    for suffix in ("-CBF", "-HOCBF", "-RCBF", ""):
        if f"GMPC{suffix}" in present and f"MPPI{suffix}" in present:
            pairs.append((f"GMPC{suffix}", f"MPPI{suffix}"))
    for suffix in ("-CBF", "-HOCBF", "-RCBF", ""):
        if f"GMPC{suffix}" in present and f"IPOPT{suffix}" in present:
            pairs.append((f"GMPC{suffix}", f"IPOPT{suffix}"))
    twins: list[tuple[str, str]] = []
    for name in names:
        try:
            method = parse_method(name)
        except ValueError:
            continue
        base = method.without_filter.name
        if method.filtered and base in present:
            pairs.append((name, base))
        twin = method.overrides_name  # the filter twins, as filter_change_markdown sets them: variant vs base
        if twin != name and twin in present:
            twins.append((twin, name) if method.explicit_barriers else (name, twin))
    pairs += twins
    return pairs


@dataclass(frozen=True)
class PairedComparison:
    """Method ``a`` against method ``b`` on one task, over the same starts (:func:`paired_comparisons`).

    Attributes:
        task: The task's short name.
        a: The first method's name.
        b: The second method's name.
        cost_change: ``100 (mean(a) / mean(b) - 1)`` in % over the episodes both kept safe, with
            its paired bootstrap 95 % interval; ``None`` when no such episode (or a zero cost) exists.
        both_safe: The number of those episodes.
        safety_difference: The difference of the safety rates over every common episode, as a
            fraction (``0.02``: two points), with its interval; ``None`` without a common episode.
    """

    task: str
    a: str
    b: str
    cost_change: Interval | None
    both_safe: int
    safety_difference: Interval | None


def _compare(task: str, a: str, b: str, ra: Sequence[EpisodeRecord], rb: Sequence[EpisodeRecord]) -> PairedComparison:
    by_episode = {r.episode: r for r in rb}
    both = [(r, by_episode[r.episode]) for r in ra if r.episode in by_episode]
    safe = [(x.cost, y.cost) for x, y in both if x.safe and y.safe]
    change = None
    if len(safe) >= 1 and sum(y for _, y in safe) != 0:
        change = paired_relative_difference([x for x, _ in safe], [y for _, y in safe])
    gap = paired_difference([float(x.safe) for x, _ in both], [float(y.safe) for _, y in both]) if both else None
    return PairedComparison(task, a, b, change, len(safe), gap)


def paired_comparisons(records: Mapping[str, Mapping[str, Sequence[EpisodeRecord]]]) -> list[PairedComparison]:
    """Every pair of :func:`paired_pairs` on every task that ran both, pair by pair, the tasks in order.

    Args:
        records: ``env id -> method name -> that run's episode records``.
    """
    out = []
    for a, b in paired_pairs(_names(records.values())):
        for env_id, by_method in records.items():
            ra, rb = by_method.get(a), by_method.get(b)
            if ra is not None and rb is not None:
                out.append(_compare(get_profile(env_id).short, a, b, ra, rb))
    return out


def _signed(value: Interval | None, digits: int, scale: float = 1.0) -> str:
    """``"+2.8 [2.3, 3.5]"``: the estimate with its sign and interval (times ``scale``); ``n/a`` for none."""
    text = "n/a" if value is None else value.format(digits, scale)
    return text if text.startswith("-") or text == "n/a" else "+" + text


def _paired_cells(row: PairedComparison | None) -> list[str]:
    """Cost change (signed), its n, and the safety difference, formatted; three empty cells for no row."""
    if row is None:
        return ["", "", ""]
    cost = _signed(row.cost_change, 1)
    safety = "n/a" if row.safety_difference is None else row.safety_difference.format(0, 100.0)
    return [cost, str(row.both_safe), safety]


def paired_markdown(
    records: Mapping[str, Mapping[str, Sequence[EpisodeRecord]]],
    comparisons: Sequence[PairedComparison] | None = None,
) -> str:
    """Paired comparisons on the same starts, one row per pair of :func:`paired_pairs`, each task side by side.

    Per task: the cost change of the first method against the second in % of the second's
    cost (``100 (mean(a) / mean(b) - 1)`` over the episodes *both* kept safe, so the same
    starts; negative: the first is cheaper) with its paired bootstrap 95 % interval, the
    number of those episodes, and the difference of their safety rates in percentage points
    (paired over every common episode) with its interval. An empty string if no pair exists.
    The same values, unformatted: :func:`paired_comparisons`, :func:`write_paired_csv`.

    Args:
        records: ``env id -> method name -> that run's episode records``.
        comparisons: :func:`paired_comparisons` of ``records`` if already computed (their
            bootstrap is the costly part), else computed here.
    """
    pairs = paired_pairs(_names(records.values()))
    if not pairs:
        return ""
    env_ids = list(records)
    rows_of = {(r.task, r.a, r.b): r for r in (paired_comparisons(records) if comparisons is None else comparisons)}
    rows: list[tuple[str, list[str]]] = []
    for a, b in pairs:
        cells = []
        for e in env_ids:
            cells += _paired_cells(rows_of.get((get_profile(e).short, a, b)))
        rows.append((f"{a} vs {b}", cells))
    return _task_grid("a vs b", env_ids, ("cost change %", "both safe", "safe diff pp"), rows)


_PAIRED_COLUMNS = (
    "task",
    "a",
    "b",
    "cost_change_pct",
    "cost_change_low",
    "cost_change_high",
    "both_safe",
    "safety_diff_pp",
    "safety_diff_low",
    "safety_diff_high",
)


def write_paired_csv(path: Path, comparisons: Sequence[PairedComparison]) -> None:
    """:func:`paired_comparisons` as CSV, one row per (pair, task): % and percentage points, ``nan`` if none.

    Columns: ``task, a, b, cost_change_pct, cost_change_low, cost_change_high, both_safe,
    safety_diff_pp, safety_diff_low, safety_diff_high``.
    """
    nan = float("nan")
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(_PAIRED_COLUMNS)
        for r in comparisons:
            cost = (
                (nan, nan, nan)
                if r.cost_change is None
                else (r.cost_change.estimate, r.cost_change.low, r.cost_change.high)
            )
            gap = r.safety_difference
            safety = (nan, nan, nan) if gap is None else (100 * gap.estimate, 100 * gap.low, 100 * gap.high)
            writer.writerow([r.task, r.a, r.b, *cost, r.both_safe, *safety])


def price_of_safety_markdown(rows: Sequence[PriceOfSafety], unpriced: Sequence[tuple[str, str]] = ()) -> str:
    """The price of safety as Markdown, one row per :class:`~agents.harness.price_of_safety.PriceOfSafety`.

    Columns: the unfiltered counterpart, the paired episodes and those both kept safe; over those:
    the cost change in % of the unfiltered cost and the goal-rate change in percentage points;
    over every paired episode: the safety-rate change in percentage points, the intervention share
    in % and the mean correction per step (input units), each with its 95 % interval; the largest
    correction of any step. ``unpriced`` (:func:`~agents.harness.price_of_safety.unpriced`) is
    listed below the table. An empty string if there is neither.
    """
    if not rows and not unpriced:
        return ""
    head = (
        "| task | method | unfiltered | episodes | both safe | cost change % | goal change pp | "
        "safety change pp | intervention share % | mean correction | max correction |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        digits = _rate_digits(r.episodes)
        cells = [
            r.task,
            r.method,
            r.unfiltered,
            str(r.episodes),
            str(r.both_safe),
            _signed(r.cost_change, 1),
            _signed(r.goal_change, digits, 100.0),
            _signed(r.safety_change, digits, 100.0),
            r.interventions.share.format(1, 100.0),
            r.interventions.correction.format(3),
            _fmt(r.interventions.correction_max, 3),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n" if rows else ""
    if unpriced:
        missing = ", ".join(f"{task} {name}" for task, name in unpriced)
        text += ("\n" if rows else "") + f"No unfiltered run to price against: {missing}.\n"
    return text


#: The columns of :func:`write_price_of_safety_csv`, in order.
PRICE_OF_SAFETY_COLUMNS = (
    "task",
    "method",
    "unfiltered",
    "episodes",
    "both_safe",
    "cost_change_pct",
    "cost_change_low",
    "cost_change_high",
    "goal_change_pp",
    "goal_change_low",
    "goal_change_high",
    "safety_change_pp",
    "safety_change_low",
    "safety_change_high",
    "intervention_share_pct",
    "intervention_share_low",
    "intervention_share_high",
    "correction_mean",
    "correction_mean_low",
    "correction_mean_high",
    "correction_max",
)


def _ends(value: Interval | None, scale: float = 1.0) -> tuple[float, float, float]:
    """``(estimate, low, high)`` times ``scale``; three NaNs for no value."""
    if value is None:
        return (math.nan, math.nan, math.nan)
    return (scale * value.estimate, scale * value.low, scale * value.high)


def write_price_of_safety_csv(path: Path, rows: Sequence[PriceOfSafety]) -> None:
    """:func:`~agents.harness.price_of_safety.price_of_safety` as CSV, one row per (task, filtered method), unrounded.

    Columns (:data:`PRICE_OF_SAFETY_COLUMNS`): ``task, method, unfiltered, episodes, both_safe``,
    then estimate, low and high end of the 95 % interval of: ``cost_change_pct`` (% of the
    unfiltered cost, over the episodes both kept safe), ``goal_change_pp`` (percentage points,
    the same episodes), ``safety_change_pp`` (percentage points, every paired episode),
    ``intervention_share_pct`` (%) and ``correction_mean`` (the input's units); then
    ``correction_max`` (the input's units). ``nan`` where a value does not exist (no episode
    both kept safe; a record from before ``correction_max``). A header only if there is no row.
    """
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(PRICE_OF_SAFETY_COLUMNS)
        for r in rows:
            writer.writerow(
                [
                    r.task,
                    r.method,
                    r.unfiltered,
                    r.episodes,
                    r.both_safe,
                    *_ends(r.cost_change),
                    *_ends(r.goal_change, 100.0),
                    *_ends(r.safety_change, 100.0),
                    *_ends(r.interventions.share, 100.0),
                    *_ends(r.interventions.correction),
                    r.interventions.correction_max,
                ]
            )


def seeds_markdown(per_seed: Mapping[int, Mapping[str, Mapping[str, Summary]]]) -> str:
    """The spread across seeds: one row per method, per task its cost and safety rate over the seeds' runs.

    Per cell ``mean ± sd [min, max]`` over the seeds of each run's cost over safe episodes
    (seeds without a safe episode left out) and of its safety rate, in % (``sd``: the sample
    standard deviation, ``ddof = 1``; one seed: the value alone). The same values, unformatted:
    :func:`write_seeds_csv`.

    Args:
        per_seed: ``seed -> env id -> method name -> that run's summary``.
    """
    env_ids = _names(per_seed.values())
    methods = _names(by_method for by_env in per_seed.values() for by_method in by_env.values())
    rows: list[tuple[str, list[str]]] = []
    for m in methods:
        cells = []
        for e in env_ids:
            runs = [by_env[e][m] for by_env in per_seed.values() if m in by_env.get(e, {})]
            costs = [r.cost_safe for r in runs if not math.isnan(r.cost_safe)]
            cells += [_spread(costs, 3), _spread([r.safety_rate for r in runs], 0)] if runs else ["", ""]
        rows.append((m, cells))
    return _task_grid("method", env_ids, ("cost", "safe %"), rows)


_SEEDS_COLUMNS = (
    "task",
    "method",
    "seeds",
    "cost_seeds",
    "cost_mean",
    "cost_sd",
    "cost_min",
    "cost_max",
    "safety_mean",
    "safety_sd",
    "safety_min",
    "safety_max",
)


def write_seeds_csv(path: Path, per_seed: Mapping[int, Mapping[str, Mapping[str, Summary]]]) -> None:
    """:func:`seeds_markdown`'s values unformatted, one row per (task, method); ``nan`` where the table has none.

    Columns: ``task, method, seeds`` (runs of the method on the task), ``cost_seeds`` (those with
    a safe episode, over which the cost's spread is taken), then ``mean, sd, min, max`` of each
    run's cost over safe episodes (``cost_*``) and of its safety rate in % (``safety_*``);
    ``sd`` is the sample standard deviation, ``nan`` for fewer than two values.
    """
    env_ids = _names(per_seed.values())
    methods = _names(by_method for by_env in per_seed.values() for by_method in by_env.values())
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(_SEEDS_COLUMNS)
        for e in env_ids:
            for m in methods:
                runs = [by_env[e][m] for by_env in per_seed.values() if m in by_env.get(e, {})]
                if not runs:
                    continue
                costs = [r.cost_safe for r in runs if not math.isnan(r.cost_safe)]
                cost, safety = _spread_values(costs), _spread_values([r.safety_rate for r in runs])
                writer.writerow([get_profile(e).short, m, len(runs), len(costs), *cost, *safety])


def _spread_values(values: Sequence[float]) -> tuple[float, float, float, float]:
    """``(mean, sample sd, min, max)`` of ``values``: ``sd`` ``nan`` for fewer than two, all ``nan`` for none."""
    if not values:
        return (math.nan,) * 4
    mean = sum(values) / len(values)
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1)) if len(values) > 1 else math.nan
    return mean, sd, min(values), max(values)


def _spread(values: Sequence[float], digits: int) -> str:
    """``"0.927 ± 0.004 [0.921, 0.931]"`` over ``values`` (the value alone for one, ``n/a`` for none)."""
    if not values:
        return "n/a"
    mean, sd, low, high = _spread_values(values)
    if len(values) == 1:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {sd:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"
