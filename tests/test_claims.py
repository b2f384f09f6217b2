"""The claims rule (metarelabel.experiments.claims) and rliable's probability of improvement, against values computed
by hand or by an independent brute-force count and bootstrap."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from metarelabel.experiments.claims import AS_GOOD_MARGIN, MIN_SEEDS, convergence, judge
from metarelabel.experiments.stats import probability_of_improvement


def _poi_by_pairs(x, y) -> float:
    """P(X > Y) + P(X = Y) / 2 over every pair, counted."""
    pairs = list(itertools.product(x, y))
    return sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in pairs) / len(pairs)


def test_probability_of_improvement_point_is_the_pair_count():
    x = np.array([0.10, 0.20, 0.05, 0.30, 0.15])
    y = np.array([0.12, 0.02, 0.00, 0.01, 0.15])
    p, lo, hi = probability_of_improvement(x, y, reps=200)
    assert p == pytest.approx(_poi_by_pairs(x, y))
    assert p == pytest.approx(20.5 / 25) and lo <= p <= hi  # by hand: 20 wins and one tie (0.15, 0.15) of 25 pairs


def test_probability_of_improvement_ci_is_an_independent_bootstrap():
    rng = np.random.default_rng(3)
    x, y = rng.normal(0.3, 0.2, 6), rng.normal(0.0, 0.2, 5)
    _, lo, hi = probability_of_improvement(x, y, reps=4000, seed=1)
    boots = []
    for _ in range(4000):  # each side's runs resampled with replacement, on their own
        boots.append(_poi_by_pairs(rng.choice(x, x.size), rng.choice(y, y.size)))
    ref_lo, ref_hi = np.percentile(boots, [2.5, 97.5])
    assert lo == pytest.approx(ref_lo, abs=0.04) and hi == pytest.approx(ref_hi, abs=0.04)


def test_probability_of_improvement_separated_and_equal():
    assert probability_of_improvement(np.arange(1.0, 6.0), np.zeros(5), reps=100) == (1.0, 1.0, 1.0)
    assert probability_of_improvement(np.zeros(5), np.arange(1.0, 6.0), reps=100) == (0.0, 0.0, 0.0)
    p, lo, hi = probability_of_improvement(np.arange(5.0), np.arange(5.0), reps=500)
    assert p == 0.5 and lo < 0.5 < hi
    with pytest.raises(ValueError, match="same tasks"):
        probability_of_improvement(np.zeros((5, 2)), np.zeros((5, 3)))


def test_flat_and_noisy_flat_curves_converge():
    assert convergence(np.zeros(40)).converged
    rng = np.random.default_rng(0)
    c = convergence(0.1 + 0.02 * rng.standard_normal(40))
    assert c.plateau and not c.collapsed and c.converged


def test_a_rising_curve_has_not_converged():
    c = convergence(np.linspace(0.0, 1.0, 40))
    # windows of 4: last = mean(x[36:40]), before = mean(x[32:36]): change 4/39; 2 SE of two windows of a line
    assert c.change == pytest.approx(4 / 39)
    se = np.sqrt(2 * np.var(np.arange(4) / 39, ddof=1) / 4)
    assert c.tolerance == pytest.approx(max(0.05 * np.linspace(0, 1, 40)[-4:].mean(), 2 * se))
    assert not c.plateau and not c.converged


def test_the_plateau_tolerance_is_five_percent_of_the_final_level():
    # noise-free windows (SE 0): the tolerance is exactly 5% of the final level, 0.05
    head = np.full(32, 1.0)
    assert convergence(np.r_[head, np.full(4, 0.951), np.full(4, 1.0)]).plateau
    assert not convergence(np.r_[head, np.full(4, 0.949), np.full(4, 1.0)]).plateau
    assert not convergence(np.r_[head, np.full(4, 1.051), np.full(4, 1.0)]).plateau


def test_the_noise_floor_is_two_standard_errors():
    before = np.array([0.0, 0.2, 0.0, 0.2])
    last = np.array([0.3, 0.1, 0.3, 0.1])  # change 0.1; SE = sqrt(var/4 + var/4), var = 0.04/3 each
    se = np.sqrt(2 * (0.04 / 3) / 4)
    assert 2 * se > 0.1 > 0.05 * 0.2
    c = convergence(np.r_[np.full(32, 0.2), before, last])
    assert c.tolerance == pytest.approx(2 * se) and c.plateau
    assert not convergence(np.r_[np.full(32, 0.2), before - 0.1, last]).plateau  # change 0.2 > 2 SE


def test_a_collapsed_curve_has_not_converged():
    c = convergence(np.r_[np.full(4, 0.4), np.zeros(36)])
    assert c.plateau and c.collapsed and not c.converged
    # a drop of 4.9 standard errors is one: first and last windows +-0.05 around 0.3 and 0.1
    wiggle = np.array([-0.05, 0.05, -0.05, 0.05])
    c = convergence(np.r_[0.3 + wiggle, np.tile(0.1 + wiggle, 9)])
    assert 0.2 / np.sqrt(2 * np.var(wiggle, ddof=1) / 4) == pytest.approx(4.9, abs=0.01)
    assert c.collapsed and not c.converged
    # a drop within two standard errors of noisy windows is no collapse
    rng = np.random.default_rng(1)
    assert not convergence(0.1 + 0.05 * rng.standard_normal(40)).collapsed


def test_convergence_needs_three_windows():
    convergence(np.zeros(6))
    with pytest.raises(ValueError, match="at least 6 evaluations"):
        convergence(np.r_[np.zeros(5), np.nan])


def test_judge_holds_and_does_not_hold():
    x = np.array([0.08, 0.10, 0.09, 0.07, 0.11])
    zeros = np.zeros(5)
    assert judge("better", x, zeros, True).verdict == "holds"
    assert judge("better", zeros, x, True).verdict == "does not hold"
    tie = np.array([0.09, 0.10, 0.08, 0.07, 0.11])
    v = judge("better", x, tie, True)
    assert v.verdict == "does not hold" and v.poi is not None and v.poi[1] <= 0.5


def test_as_good_uses_its_own_margin():
    x = np.array([0.08, 0.10, 0.09, 0.07, 0.11])
    y = np.array([0.06, 0.09, 0.05, 0.10, 0.04])
    v_better, v_as_good = judge("better", x, y, True), judge("as-good", x, y, True)
    assert v_better.poi == v_as_good.poi
    lo = v_better.poi[1]
    assert AS_GOOD_MARGIN < lo <= 0.5  # x above y in most pairs, but not surely
    assert (v_better.verdict, v_as_good.verdict) == ("does not hold", "holds")


def test_judge_not_tested():
    x, y = np.arange(1.0, 6.0), np.zeros(5)
    assert judge("better", x[: MIN_SEEDS - 1], y, True).verdict == "not tested"
    assert judge("better", x, y[: MIN_SEEDS - 1], True).poi is None
    v = judge("better", x, y, False)
    assert v.verdict == "not tested" and "not converged" in v.reason
    v = judge("better", np.zeros(5), np.zeros(5), True)
    assert v.verdict == "not tested" and "every seed" in v.reason
    with pytest.raises(ValueError, match="claim kind"):
        judge("worse", x, y, True)
