"""The price of safety: what the filter costs a method, against the same method unfiltered, on the same starts.

For every filtered method of a comparison whose *unfiltered counterpart*
(:attr:`agents.harness.methods.Method.without_filter`: ``GMPC-CBF`` -> ``GMPC``,
``SAC-shielded-HOCBF`` -> ``SAC-shielded``) ran on the same task, :func:`price_of_safety`
pairs the two runs episode by episode (the same episode index and reset seed, so the same
start) and reports, with 95 % intervals (:mod:`agents.harness.statistics`, bootstrap seed 0,
so the same records give the same row):

- on the episodes *both* kept safe: the cost change ``100 (mean(c_filtered) /
  mean(c_unfiltered) - 1)`` in % (paired BCa bootstrap; negative: filtered is cheaper) and the
  goal-rate change ``mean(g_filtered - g_unfiltered)`` (``g``: goal reached, 0 or 1; a fraction,
  the tables print percentage points), so neither credits the unfiltered run with an episode it
  did not survive;
- on every paired episode: the safety-rate change (what the price buys), and the filter's
  :class:`InterventionStats` in the filtered run: the *intervention share* (the mean over episodes
  of the share of steps the filter changed the action, ``interventions / length``) and the *mean
  correction* (the mean over episodes of each episode's mean ``||action_filtered -
  action_nominal||_2`` per step, in the input's units), each with its bootstrap interval over
  episodes, and the largest correction of any step.

Why these episodes and these intervals: ``results/DECISIONS.md#price-of-safety``.

:func:`intervention_stats` is the filter's part alone (the stress suite reports it per case,
:mod:`agents.harness.stress`); :func:`unpriced` names the filtered methods without a counterpart
in the run. Rendering: :func:`agents.harness.tables.price_of_safety_markdown` and
:func:`agents.harness.tables.write_price_of_safety_csv`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from agents.harness.methods import Method, parse_method
from agents.harness.records import EpisodeRecord
from agents.harness.statistics import Interval, mean_interval, paired_difference, paired_relative_difference
from safe_nav_envs import get_profile

__all__ = ["InterventionStats", "PriceOfSafety", "intervention_stats", "price_of_safety", "unpriced"]


@dataclass(frozen=True)
class InterventionStats:
    """How much a filter changed a run's nominal actions, over its episodes.

    Attributes:
        share: The mean over episodes of :attr:`EpisodeRecord.intervention_share`
            (``interventions / length``, a fraction in ``[0, 1]``), with its BCa bootstrap 95 %
            interval over episodes (:func:`~agents.harness.statistics.mean_interval`).
        correction: The mean over episodes of :attr:`EpisodeRecord.correction_mean` (each episode's
            mean ``||action_filtered - action_nominal||_2`` per step, in the input's units), with
            its interval likewise.
        correction_max: The largest correction of any step of any episode, in the input's units;
            NaN if some record predates the field (``EpisodeRecord.correction_max is None``).
    """

    share: Interval
    correction: Interval
    correction_max: float


def intervention_stats(records: Sequence[EpisodeRecord]) -> InterventionStats:
    """The filter's :class:`InterventionStats` over ``records`` (an unfiltered run's are all zero).

    Raises:
        ValueError: ``records`` is empty.
    """
    if not records:
        raise ValueError("intervention_stats needs at least one episode record")
    maxima = [r.correction_max for r in records]
    return InterventionStats(
        share=mean_interval([r.intervention_share for r in records]),
        correction=mean_interval([r.correction_mean for r in records]),
        correction_max=math.nan if any(m is None for m in maxima) else max(m for m in maxima if m is not None),
    )


@dataclass(frozen=True)
class PriceOfSafety:
    """A filtered method against its unfiltered counterpart on one task, over the same starts.

    Attributes:
        task: The task's short name.
        method: The filtered method's name (``"GMPC-CBF"``).
        unfiltered: Its counterpart's (``"GMPC"``).
        episodes: The paired episodes: those both runs hold with the same reset seed (and start).
        both_safe: How many of them both runs kept safe.
        cost_change: ``100 (mean(filtered cost) / mean(unfiltered cost) - 1)`` in % over the
            episodes both kept safe, with its paired BCa bootstrap 95 % interval; ``None`` without
            such an episode (or with a zero unfiltered cost).
        goal_change: The goal rate's change, filtered minus unfiltered, over the episodes both kept
            safe, as a fraction (``-0.05``: five points fewer), with the bootstrap interval of the
            paired differences; ``None`` without such an episode.
        safety_change: The safety rate's change, filtered minus unfiltered, over every paired
            episode, as a fraction, with its interval likewise.
        interventions: The filtered run's :class:`InterventionStats` over the paired episodes.
    """

    task: str
    method: str
    unfiltered: str
    episodes: int
    both_safe: int
    cost_change: Interval | None
    goal_change: Interval | None
    safety_change: Interval
    interventions: InterventionStats


def _method(name: str) -> Method | None:
    """``name`` parsed, or ``None`` for a name :func:`parse_method` does not read."""
    try:
        return parse_method(name)
    except ValueError:
        return None


def _counterpart(name: str, present: Mapping[str, object]) -> str | None:
    """The unfiltered counterpart of the filtered method ``name`` if ``present`` holds it; else ``None``."""
    method = _method(name)
    if method is None or not method.filtered:
        return None
    base = method.without_filter.name
    return base if base in present else None


def _same_start(a: EpisodeRecord, b: EpisodeRecord) -> bool:
    """One start: the same reset seed, and the same start state where both records hold one."""
    return a.seed == b.seed and (a.start is None or b.start is None or a.start == b.start)


def _price(
    task: str, method: str, unfiltered: str, filtered: Sequence[EpisodeRecord], reference: Sequence[EpisodeRecord]
) -> PriceOfSafety | None:
    by_episode = {r.episode: r for r in reference}
    pairs = [(r, by_episode[r.episode]) for r in filtered if r.episode in by_episode]
    pairs = [(a, b) for a, b in pairs if _same_start(a, b)]
    if not pairs:
        return None
    safe = [(a, b) for a, b in pairs if a.safe and b.safe]
    cost = None
    if safe and sum(b.cost for _, b in safe) != 0:
        cost = paired_relative_difference([a.cost for a, _ in safe], [b.cost for _, b in safe])
    goal = None
    if safe:
        goal = paired_difference([float(a.goal_reached) for a, _ in safe], [float(b.goal_reached) for _, b in safe])
    return PriceOfSafety(
        task=task,
        method=method,
        unfiltered=unfiltered,
        episodes=len(pairs),
        both_safe=len(safe),
        cost_change=cost,
        goal_change=goal,
        safety_change=paired_difference([float(a.safe) for a, _ in pairs], [float(b.safe) for _, b in pairs]),
        interventions=intervention_stats([a for a, _ in pairs]),
    )


def price_of_safety(records: Mapping[str, Mapping[str, Sequence[EpisodeRecord]]]) -> list[PriceOfSafety]:
    """One :class:`PriceOfSafety` per filtered method whose unfiltered counterpart ran on the same task.

    Rows go task by task (in ``records``' order), the methods in their order within the task; a
    pair without a common start (episode index and reset seed) has no row.

    Args:
        records: ``env id -> method name -> that run's episode records``.
    """
    out = []
    for env_id, by_method in records.items():
        task = get_profile(env_id).short
        for name, filtered in by_method.items():
            base = _counterpart(name, by_method)
            if base is None:
                continue
            row = _price(task, name, base, filtered, by_method[base])
            if row is not None:
                out.append(row)
    return out


def unpriced(records: Mapping[str, Mapping[str, Sequence[EpisodeRecord]]]) -> list[tuple[str, str]]:
    """The ``(task short name, method)`` of every filtered method whose unfiltered counterpart did not run there.

    Args:
        records: As in :func:`price_of_safety`.
    """
    out = []
    for env_id, by_method in records.items():
        for name in by_method:
            method = _method(name)
            if method is not None and method.filtered and _counterpart(name, by_method) is None:
                out.append((get_profile(env_id).short, name))
    return out
