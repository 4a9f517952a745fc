"""The interval code on cases with known answers: Wilson's formula, constant samples, a normal mean."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats

from agents.harness.statistics import mean_interval, paired_difference, paired_relative_difference, rate_interval


def _wilson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson's score interval written out (Wilson 1927; Agresti & Coull 1998, eq. 2)."""
    z = scipy.stats.norm.ppf(0.5 + confidence / 2)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize(("k", "n"), [(0, 10), (7, 10), (10, 10), (100, 100), (93, 100), (1, 1000)])
def test_rate_interval_is_wilsons_formula(k: int, n: int) -> None:
    got = rate_interval(k, n)
    low, high = _wilson(k, n)
    assert got.estimate == k / n and got.n == n
    assert got.low == pytest.approx(low, abs=1e-12) and got.high == pytest.approx(high, abs=1e-12)


def test_all_safe_is_not_a_point_interval() -> None:
    """100 of 100 safe: [96.3, 100] %, the number a reviewer needs next to '100 %'."""
    ci = rate_interval(100, 100)
    assert ci.high == pytest.approx(1.0) and ci.low == pytest.approx(0.963, abs=5e-4)
    assert ci.format(1, 100.0) == "100.0 [96.3, 100.0]"


@pytest.mark.parametrize("bad", [(-1, 10), (11, 10), (0, 0)])
def test_rate_interval_rejects_impossible_counts(bad: tuple[int, int]) -> None:
    with pytest.raises(ValueError, match="successes"):
        rate_interval(*bad)


def test_constant_sample_has_a_point_interval() -> None:
    ci = mean_interval(np.full(20, 3.25))
    assert (ci.estimate, ci.low, ci.high, ci.n) == (3.25, 3.25, 3.25, 20)


def test_too_few_values_give_no_interval() -> None:
    assert math.isnan(mean_interval([]).estimate)
    one = mean_interval([2.0])
    assert one.estimate == 2.0 and math.isnan(one.low) and one.format() == "2.00"


def test_bootstrap_mean_matches_the_t_interval_on_a_normal_sample() -> None:
    """For 400 normal draws the BCa interval of the mean and Student's t interval agree to a few % of the width."""
    x = np.random.default_rng(3).normal(5.0, 2.0, size=400)
    ci = mean_interval(x)
    low, high = scipy.stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=scipy.stats.sem(x))
    width = high - low
    assert ci.estimate == pytest.approx(x.mean())
    assert abs(ci.low - low) < 0.05 * width and abs(ci.high - high) < 0.05 * width


def test_same_seed_same_interval_and_the_seed_matters() -> None:
    x = np.random.default_rng(0).exponential(size=60)
    assert mean_interval(x, seed=1) == mean_interval(x, seed=1)
    assert mean_interval(x, seed=1) != mean_interval(x, seed=2)


def test_paired_difference_removes_the_shared_start_variance() -> None:
    """b = a + 0.1 exactly: the paired difference is -0.1 with a point interval, however spread a is."""
    a = np.random.default_rng(1).uniform(1.0, 10.0, size=50)
    ci = paired_difference(a, a + 0.1)
    assert ci.estimate == pytest.approx(-0.1) and ci.low == pytest.approx(-0.1) and ci.high == pytest.approx(-0.1)
    noisy = paired_difference(a, a + 0.1 + np.random.default_rng(2).normal(0, 0.01, size=50))
    assert noisy.low < -0.1 < noisy.high and noisy.high - noisy.low < 0.02


def test_bad_samples_raise() -> None:
    with pytest.raises(ValueError, match="same length"):
        paired_difference([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="finite"):
        mean_interval([1.0, float("nan")])
    with pytest.raises(ValueError, match="confidence"):
        rate_interval(1, 2, confidence=1.5)


def test_paired_relative_difference_known_ratio() -> None:
    """a = 0.9 b on every episode: -10 % exactly, a point interval, whatever b's spread."""
    b = np.random.default_rng(4).uniform(1.0, 5.0, size=40)
    ci = paired_relative_difference(0.9 * b, b)
    assert ci.estimate == pytest.approx(-10.0)
    assert ci.low == pytest.approx(-10.0) and ci.high == pytest.approx(-10.0)


def test_pairing_narrows_the_relative_interval() -> None:
    """Shared start difficulty (the common term) cancels in the paired interval, not in separate means."""
    rng = np.random.default_rng(5)
    hard = rng.uniform(1.0, 5.0, size=100)
    a, b = hard + rng.normal(0, 0.05, 100), 1.02 * hard + rng.normal(0, 0.05, 100)
    ci = paired_relative_difference(a, b)
    truth = 100 * (a.mean() / b.mean() - 1)
    assert ci.low < truth < ci.high < 0.0  # the 2 % difference is detected
    unpaired_width = 100 * (mean_interval(a).high - mean_interval(a).low) / b.mean()
    assert ci.high - ci.low < 0.2 * unpaired_width


def test_paired_relative_difference_rejects_a_zero_base() -> None:
    with pytest.raises(ValueError, match="mean"):
        paired_relative_difference([1.0, 2.0], [0.0, 0.0])
