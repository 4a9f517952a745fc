"""A run's aggregates: :class:`Summary` of its episode records, with 95 % intervals, and :class:`EvaluationResult`.

The cost over safe episodes carries a BCa bootstrap interval of the mean, the safety and
goal rates Wilson intervals (:mod:`agents.harness.statistics`, ``results/DECISIONS.md#intervals``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agents.harness.records import EpisodeRecord
from agents.harness.statistics import mean_interval, rate_interval

__all__ = ["EvaluationResult", "Summary", "summarize"]


@dataclass(frozen=True)
class Summary:
    """Aggregates over a run's episodes (the paper's Table I reads ``cost_safe``).

    Attributes:
        n_episodes: Number of episodes.
        safety_rate: Percentage of safe episodes.
        cost_safe: Mean cost over safe episodes (NaN if none was safe).
        cost_all: Mean cost over all episodes.
        goal_rate: Percentage of episodes that reached the goal.
        step_time_median: Median agent time per step in s.
        step_time_p95: 95th percentile agent time per step in s.
        filter_time_median: Median filter time per step in s (NaN without a filter).
        filter_time_p95: 95th percentile filter time per step in s (NaN without a filter).
        interventions: Total filter interventions.
        infeasible: Total infeasible filter QPs.
        min_safety_margin: Smallest safety margin ``l(x)`` seen in any episode.
        cost_safe_low: Lower end of the 95 % interval of ``cost_safe`` (BCa bootstrap of the mean over
            the safe episodes, :func:`agents.harness.statistics.mean_interval`; NaN with fewer than two).
        cost_safe_high: Its upper end.
        safety_low: Lower end of the 95 % Wilson interval of ``safety_rate``, in %
            (:func:`agents.harness.statistics.rate_interval`).
        safety_high: Its upper end, in %.
        goal_low: Lower end of the 95 % Wilson interval of ``goal_rate``, in %.
        goal_high: Its upper end, in %.
    """

    n_episodes: int
    safety_rate: float
    cost_safe: float
    cost_all: float
    goal_rate: float
    step_time_median: float
    step_time_p95: float
    filter_time_median: float
    filter_time_p95: float
    interventions: int
    infeasible: int
    min_safety_margin: float
    cost_safe_low: float = math.nan
    cost_safe_high: float = math.nan
    safety_low: float = math.nan
    safety_high: float = math.nan
    goal_low: float = math.nan
    goal_high: float = math.nan


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def summarize(records: Sequence[EpisodeRecord]) -> Summary:
    """Aggregate episode records into a :class:`Summary`, with the 95 % intervals of its cost and rates.

    Raises:
        ValueError: ``records`` is empty.
    """
    if not records:
        raise ValueError("summarize needs at least one episode record")
    safe_costs = [r.cost for r in records if r.safe]
    agent_times = [t for r in records for t in r.agent_times]
    filter_times = [t for r in records for t in r.filter_times]
    n = len(records)
    cost_ci = mean_interval(safe_costs)
    safety_ci = rate_interval(sum(r.safe for r in records), n)
    goal_ci = rate_interval(sum(r.goal_reached for r in records), n)
    return Summary(
        n_episodes=n,
        safety_rate=100.0 * sum(r.safe for r in records) / n,
        cost_safe=float(np.mean(safe_costs)) if safe_costs else math.nan,
        cost_all=float(np.mean([r.cost for r in records])),
        goal_rate=100.0 * sum(r.goal_reached for r in records) / len(records),
        step_time_median=_percentile(agent_times, 50),
        step_time_p95=_percentile(agent_times, 95),
        filter_time_median=_percentile(filter_times, 50),
        filter_time_p95=_percentile(filter_times, 95),
        interventions=sum(r.interventions for r in records),
        infeasible=sum(r.infeasible for r in records),
        min_safety_margin=min(r.min_safety_margin for r in records),
        cost_safe_low=cost_ci.low,
        cost_safe_high=cost_ci.high,
        safety_low=100.0 * safety_ci.low,
        safety_high=100.0 * safety_ci.high,
        goal_low=100.0 * goal_ci.low,
        goal_high=100.0 * goal_ci.high,
    )


@dataclass
class EvaluationResult:
    """Per-episode records of one run, in episode order, and their summary.

    ``summary`` is computed on first access and kept (its bootstrap is not free): the
    records are the run's, not to be changed afterwards.
    """

    records: list[EpisodeRecord]

    @functools.cached_property
    def summary(self) -> Summary:
        """:func:`summarize` of :attr:`records`."""
        return summarize(self.records)
