"""Aggregate statistics (rliable): IQM and mean with stratified-bootstrap intervals, curve bands and performance
profiles, against values computed by hand or in closed form; the report writes them and the profiles."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from metarelabel.cli import main
from metarelabel.experiments.stats import aggregate_estimates, curve_band, performance_profiles
from tests.test_sweep_report import fake_run


def test_iqm_and_mean_point_estimates_by_hand():
    x = np.array([9.0, -4.0, 1.0, 3.0, 100.0, 2.0, 5.0, 4.0])  # sorted: -4 1 | 2 3 4 5 | 9 100
    est = aggregate_estimates({"a": x, "one": np.array([7.0])}, reps=200)
    assert est["a"]["iqm"][0] == pytest.approx((2 + 3 + 4 + 5) / 4)
    assert est["a"]["mean"][0] == pytest.approx(x.mean())
    assert est["one"] == {"iqm": (7.0, 7.0, 7.0), "mean": (7.0, 7.0, 7.0)}  # one seed: no interval
    m = np.array([[0.0, 10.0], [1.0, 11.0], [2.0, 12.0], [3.0, 13.0]])  # [runs, tasks]: the IQM pools all 8
    assert aggregate_estimates({"m": m}, reps=50)["m"]["iqm"][0] == pytest.approx((2 + 3 + 10 + 11) / 4)


def test_intervals_closed_forms():
    # two seeds: resampled means a, (a+b)/2, b with probabilities 1/4, 1/2, 1/4 -> the 95% interval is [a, b]
    est = aggregate_estimates({"two": np.array([1.0, 3.0])}, reps=2000)["two"]
    assert est["mean"] == pytest.approx((2.0, 1.0, 3.0)) and est["iqm"] == pytest.approx((2.0, 1.0, 3.0))
    # many seeds: the mean's interval is the normal one, 1.96 sigma / sqrt(n) each side
    x = np.random.default_rng(1).normal(5.0, 2.0, size=300)
    _, lo, hi = aggregate_estimates({"n": x}, reps=2000)["n"]["mean"]
    assert (hi - lo) / 2 == pytest.approx(1.96 * x.std(ddof=1) / np.sqrt(x.size), rel=0.15)


def test_the_bootstrap_is_stratified_over_tasks():
    """Rows (0, 10) and (10, 0): resampling whole rows keeps every mean at 5; resampling each task's column on its
    own gives task means in {0, 5, 10} (1/4, 1/2, 1/4) and a pooled mean of 0 with probability 1/16 > 2.5%, so the
    stratified 95% interval is [0, 10]."""
    est = aggregate_estimates({"s": np.array([[0.0, 10.0], [10.0, 0.0]])}, reps=4000)["s"]["mean"]
    assert est == pytest.approx((5.0, 0.0, 10.0))


def test_curve_band_resamples_whole_curves():
    c = np.array([[0.0, 1.0, 5.0], [2.0, 1.0, 3.0]])
    mean, lo, hi = curve_band(c, reps=2000)
    np.testing.assert_array_equal(mean, c.mean(0))
    np.testing.assert_allclose(lo, c.min(0)) and np.testing.assert_allclose(hi, c.max(0))  # two curves: [min, max]
    one = curve_band(c[:1])
    for arr in one:
        np.testing.assert_array_equal(arr, c[0])


def test_performance_profile_by_hand():
    scores = {"a": np.array([1.0, 2.0, 3.0, 4.0]), "b": np.array([2.5])}
    taus = [0.5, 1.5, 2.5, 3.5, 4.5]
    prof, band = performance_profiles(scores, taus, reps=500)
    np.testing.assert_allclose(prof["a"], [1.0, 0.75, 0.5, 0.25, 0.0])  # fraction of seeds with score > tau
    np.testing.assert_allclose(prof["b"], [1.0, 1.0, 0.0, 0.0, 0.0])  # strictly greater: 2.5 is not > 2.5
    np.testing.assert_array_equal(band["b"], [prof["b"], prof["b"]])
    assert (band["a"][0] <= prof["a"]).all() and (prof["a"] <= band["a"][1]).all()
    assert band["a"][0][0] == band["a"][1][0] == 1.0 and band["a"][1][-1] == 0.0  # every / no resample exceeds


def test_report_writes_iqm_and_mean_and_the_profiles(tmp_path):
    runs = tmp_path / "runs"
    rets = [1.0, 2.0, 3.0, 4.0, 50.0]
    for seed, ret in enumerate(rets):
        fake_run(runs / f"s{seed}", seed, ret, 0.2 * seed)
    out = tmp_path / "rep"
    assert main(["report", str(runs), "-o", str(out), "--profiles"]) == 0
    with open(out / "report.csv", newline="") as f:
        (row,) = list(csv.DictReader(f))
    assert float(row["return_mean"]) == pytest.approx(np.mean(rets))
    assert float(row["return_iqm"]) == pytest.approx(np.mean([2.0, 3.0, 4.0]))  # 5 seeds: 1.25 cut at each end
    assert float(row["return_iqm_ci_low"]) <= float(row["return_iqm"]) <= float(row["return_iqm_ci_high"])
    for name in ("profile_test_return.png", "profile_test_success.png", "curve_test_return.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    md = (out / "report.md").read_text()
    assert "| return IQM |" in md and "rliable" in md and "(profile_test_return.png)" in md


def test_compare_claim_reads_the_intervals():
    from metarelabel.experiments.stats import compare_claim

    assert compare_claim((0.5, 0.4, 0.6, 3), (0.2, 0.1, 0.3, 3)) == "holds (CIs disjoint)"
    assert compare_claim((0.5, 0.3, 0.6, 3), (0.2, 0.1, 0.3, 3)).startswith("higher mean, CIs overlap")  # touching
    assert compare_claim((0.2, 0.1, 0.3, 3), (0.5, 0.4, 0.6, 3)) == "does not hold (CIs disjoint, the other way)"
    assert compare_claim((0.2, 0.1, 0.4, 3), (0.5, 0.4, 0.6, 3)).startswith("lower mean, CIs overlap")
    assert compare_claim((0.5, 0.5, 0.5, 1), (0.2, 0.1, 0.3, 3)).startswith("higher mean, but a single seed")
    assert compare_claim((0.1, 0.1, 0.5, 2), (0.2, 0.1, 0.3, 1)).startswith("lower mean, but a single seed")
    assert compare_claim((0.0, 0.0, 0.0, 2), (0.0, 0.0, 0.0, 2)).startswith("equal means")


def test_intervals_are_reproducible_whatever_the_global_numpy_state():
    # rliable resamples with np.random.choice (the global generator) and ignores its random_state argument
    from metarelabel.experiments.stats import aggregate_estimates, probability_of_improvement

    x, y = np.array([0.0, 0.095, 0.082, 0.1, 0.083]), np.array([0.0, 0.0, 0.001, 0.006, 0.08])
    np.random.seed(1)
    a = aggregate_estimates({"x": x}, reps=300), probability_of_improvement(x, y, reps=300)
    np.random.seed(2)
    before = np.random.get_state()[1].copy()
    b = aggregate_estimates({"x": x}, reps=300), probability_of_improvement(x, y, reps=300)
    assert a == b
    assert np.array_equal(np.random.get_state()[1], before)  # the caller's global stream is left as it was
    assert aggregate_estimates({"x": x}, reps=300, seed=1) != a[0]  # the seed is what fixes them
