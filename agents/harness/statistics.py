"""Confidence intervals for the tables: rates (Wilson), means (bootstrap) and paired differences.

Everything here is ``scipy.stats`` (``binomtest(...).proportion_ci(method="wilson")`` and
``bootstrap``) behind three functions with fixed, documented conventions, so that every
table cell and every claim states its uncertainty the same way:

- a *rate* (safety rate, goal rate) of ``k`` successes in ``n`` episodes gets the Wilson score
  interval, which stays inside ``[0, 1]`` and is not degenerate at ``k = 0`` or ``k = n``
  (100 of 100 safe episodes is ``[96.3, 100] %``, not ``[100, 100]``);
- a *mean* (the cost over safe episodes) gets the bias-corrected and accelerated (BCa)
  bootstrap interval of the mean, seeded, so the same records give the same interval;
- a *paired difference* (two methods on the same starts, e.g. GMPC-CBF against MPPI-CBF)
  is the mean of the per-episode differences ``a_i - b_i`` with the same bootstrap
  interval, and a *paired relative difference* ``100 (mean(a) / mean(b) - 1)`` % is
  bootstrapped with the episodes resampled as pairs: pairing removes the between-start
  variance, which dominates here (every method finds some starts hard).

A sample whose values are all equal has the degenerate interval ``[c, c]`` (the bootstrap
distribution is a point); fewer than two values give ``[nan, nan]`` (no interval is possible).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.stats

__all__ = [
    "Interval",
    "format_interval",
    "mean_interval",
    "paired_difference",
    "paired_relative_difference",
    "rate_interval",
]

#: Bootstrap resamples: at 10,000 the BCa end points move by < 1 % of the interval's width between seeds.
N_RESAMPLES = 10_000
#: Resamples per vectorised batch: bounds the bootstrap's memory (``_BATCH x n`` values) for long runs.
_BATCH = 500


@dataclass(frozen=True)
class Interval:
    """An estimate with its confidence interval.

    Attributes:
        estimate: The point estimate (a rate in ``[0, 1]``, a mean, a mean difference).
        low: Lower end of the interval (``nan`` if none can be given).
        high: Upper end.
        n: Number of observations it rests on.
        confidence: The interval's confidence level, e.g. ``0.95``.
    """

    estimate: float
    low: float
    high: float
    n: int
    confidence: float

    def format(self, digits: int = 2, scale: float = 1.0) -> str:
        """``"3.28 [3.21, 3.35]"``: the estimate and interval times ``scale`` (100 for a rate in %)."""
        return format_interval(self.estimate, self.low, self.high, digits, scale)


def format_interval(estimate: float, low: float, high: float, digits: int = 2, scale: float = 1.0) -> str:
    """``"3.28 [3.21, 3.35]"`` (times ``scale``); the estimate alone without an interval, ``"n/a"`` without it."""
    if math.isnan(estimate):
        return "n/a"
    est = f"{estimate * scale:.{digits}f}"
    if math.isnan(low) or math.isnan(high):
        return est
    return f"{est} [{low * scale:.{digits}f}, {high * scale:.{digits}f}]"


def _bootstrap(
    data: tuple[np.ndarray, ...], statistic: Callable[..., np.ndarray], confidence: float, seed: int
) -> tuple[float, float]:
    """The BCa interval of ``statistic`` over ``data`` (resampled as pairs if several), percentile if BCa fails."""
    with warnings.catch_warnings():
        # BCa on a sample with very few distinct values can warn and give NaN; the percentile method covers it.
        warnings.simplefilter("ignore")
        for method in ("BCa", "percentile"):
            res = scipy.stats.bootstrap(
                data,
                statistic,
                paired=len(data) > 1,
                confidence_level=confidence,
                n_resamples=N_RESAMPLES,
                batch=_BATCH,
                method=method,
                random_state=np.random.default_rng(seed),
            )
            low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
            if math.isfinite(low) and math.isfinite(high):
                break
    return low, high


def _check_confidence(confidence: float) -> float:
    if not (0.0 < confidence < 1.0):
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    return float(confidence)


def rate_interval(successes: int, n: int, confidence: float = 0.95) -> Interval:
    """The Wilson score interval of ``successes`` in ``n`` trials.

    Raises:
        ValueError: ``n < 1``, ``successes`` outside ``[0, n]``, or ``confidence`` outside ``(0, 1)``.
    """
    confidence = _check_confidence(confidence)
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n and n >= 1, got successes={successes}, n={n}")
    ci = scipy.stats.binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return Interval(successes / n, float(ci.low), float(ci.high), int(n), confidence)


def mean_interval(values: Sequence[float] | np.ndarray, confidence: float = 0.95, seed: int = 0) -> Interval:
    """The mean of ``values (n,)`` with its BCa bootstrap interval (``N_RESAMPLES`` resamples, seeded).

    Raises:
        ValueError: a non-finite value, or ``confidence`` outside ``(0, 1)``.
    """
    confidence = _check_confidence(confidence)
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(x)):
        raise ValueError("values must be finite")
    n = int(x.size)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, confidence)
    mean = float(x.mean())
    if n < 2:
        return Interval(mean, math.nan, math.nan, n, confidence)
    if np.all(x == x[0]):
        return Interval(mean, mean, mean, n, confidence)
    low, high = _bootstrap((x,), np.mean, confidence, seed)
    return Interval(mean, low, high, n, confidence)


def paired_difference(
    a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray, confidence: float = 0.95, seed: int = 0
) -> Interval:
    """The mean paired difference ``mean(a_i - b_i)`` over the same episodes, with its bootstrap interval.

    Args:
        a: One value per episode ``(n,)`` (e.g. GMPC-CBF's cost), finite.
        b: The other method's values on the same episodes ``(n,)``.
        confidence: Confidence level.
        seed: The bootstrap's seed.

    Raises:
        ValueError: ``a`` and ``b`` of different lengths, or as :func:`mean_interval`.
    """
    x, y = (np.asarray(v, dtype=np.float64).reshape(-1) for v in (a, b))
    if x.shape != y.shape:
        raise ValueError(f"paired samples must have the same length, got {x.size} and {y.size}")
    return mean_interval(x - y, confidence, seed)


def _relative(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
    return 100.0 * (np.mean(a, axis=axis) / np.mean(b, axis=axis) - 1.0)


def paired_relative_difference(
    a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray, confidence: float = 0.95, seed: int = 0
) -> Interval:
    """``100 (mean(a) / mean(b) - 1)`` in % over the same episodes, with the paired BCa bootstrap interval.

    The relative cost change of one method against another on the same starts (negative: ``a``
    is cheaper). Pairs all of whose differences are equal have a point interval; fewer than two
    pairs give ``[nan, nan]``.

    Raises:
        ValueError: different lengths, a non-finite value, ``mean(b) == 0``, or a bad ``confidence``.
    """
    confidence = _check_confidence(confidence)
    x, y = (np.asarray(v, dtype=np.float64).reshape(-1) for v in (a, b))
    if x.shape != y.shape:
        raise ValueError(f"paired samples must have the same length, got {x.size} and {y.size}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("values must be finite")
    n = int(x.size)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, confidence)
    if float(np.mean(y)) == 0.0:
        raise ValueError("the relative difference needs mean(b) != 0")
    estimate = float(_relative(x, y))
    if n < 2:
        return Interval(estimate, math.nan, math.nan, n, confidence)
    if np.all(x == x[0]) and np.all(y == y[0]):
        return Interval(estimate, estimate, estimate, n, confidence)
    low, high = _bootstrap((x, y), _relative, confidence, seed)
    return Interval(estimate, low, high, n, confidence)
