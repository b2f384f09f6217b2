"""Aggregate statistics of few-seed runs, with rliable (Agarwal et al., "Deep RL at the Edge of the Statistical
Precipice", NeurIPS 2021): interquartile mean (IQM) and mean, each with a stratified-bootstrap confidence interval,
and performance profiles.

rliable is the field's reference implementation for these estimates (its bootstrap is arch's
``StratifiedBootstrap``); it replaces the library's earlier hand-written percentile bootstrap of the mean. A score
matrix is ``[runs, tasks]``: rows are seeds, columns the strata that are resampled independently (rliable's
tasks). A report group is one configuration of one family, so its matrix is ``[seeds, 1]`` and the bootstrap
resamples the seeds. Learning-curve bands (:func:`curve_band`) resample whole curves: ``[seeds, 1, x]``.

rliable is imported when a function here is first called (it takes a few seconds: pandas, scipy, arch).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np

__all__ = [
    "AGGREGATES",
    "N_BOOT",
    "aggregate_estimates",
    "compare_claim",
    "curve_band",
    "performance_profiles",
    "probability_of_improvement",
]

N_BOOT = 2000
"""Bootstrap replications of a report's intervals (rliable's performance-profile default)."""

AGGREGATES: tuple[str, ...] = ("iqm", "mean")
"""The aggregates :func:`aggregate_estimates` returns, in this order."""


def _rliable() -> tuple[Any, Any]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its dependencies' import-time deprecation notices
        from rliable import library, metrics
    return library, metrics


@contextmanager
def _global_numpy_seed(seed: int) -> Iterator[None]:
    """Seed NumPy's global generator for the duration, then restore its state.

    rliable's bootstraps draw their resampling indices with ``np.random.choice`` (the global generator) and ignore
    the ``random_state`` they are given (rliable 1.2 with arch 7), so a seeded interval is reproducible only this
    way; restoring the state keeps the caller's global stream as it was.
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _matrix(scores: np.ndarray) -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim < 2 or x.shape[0] == 0:
        raise ValueError(f"scores must be [runs, tasks, ...] with at least one run, got shape {x.shape}")
    return x


def _estimates(
    scores: Mapping[str, np.ndarray], func: Any, reps: int, ci: float, seed: int
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """rliable's ``get_interval_estimates``; with a single run, the interval is the point estimate."""
    if not 0.0 < ci < 1.0:
        raise ValueError(f"ci must be in (0, 1), got {ci}")
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    points: dict[str, np.ndarray] = {}
    intervals: dict[str, np.ndarray] = {}
    for name, x in scores.items():
        if x.shape[0] == 1:
            p = np.asarray(func(x), dtype=np.float64)
            points[name], intervals[name] = p, np.stack([p, p])
            continue
        library, _ = _rliable()  # not for a single run: a one-seed learning curve needs no import of rliable
        with warnings.catch_warnings(), _global_numpy_seed(seed):
            warnings.simplefilter("ignore", FutureWarning)  # arch: random_state -> generator (rliable passes it)
            p, i = library.get_interval_estimates(
                {name: x}, func, reps=reps, confidence_interval_size=ci, random_state=np.random.RandomState(seed)
            )
        points[name], intervals[name] = np.asarray(p[name], np.float64), np.asarray(i[name], np.float64)
    return points, intervals


def aggregate_estimates(
    scores: Mapping[str, np.ndarray], reps: int = N_BOOT, ci: float = 0.95, seed: int = 0
) -> dict[str, dict[str, tuple[float, float, float]]]:
    """IQM and mean of each group's scores with stratified-bootstrap confidence intervals.

    Args:
        scores: group name -> ``[runs]`` or ``[runs, tasks]`` scores.
        reps: bootstrap replications.
        ci: coverage of the intervals.
        seed: seed of the bootstrap (the same for every group: deterministic).

    Returns:
        group -> ``{"iqm": (point, low, high), "mean": (point, low, high)}``. The IQM is the mean of the middle 50%
        of all ``runs x tasks`` scores (``scipy.stats.trim_mean(..., 0.25)``: with fewer than 4 scores it trims
        nothing and equals the mean). A single run gives ``low == high == point``.
    """
    _, metrics = _rliable()

    def func(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    points, intervals = _estimates({k: _matrix(v) for k, v in scores.items()}, func, reps, ci, seed)
    return {
        name: {
            agg: (float(points[name][j]), float(intervals[name][0, j]), float(intervals[name][1, j]))
            for j, agg in enumerate(AGGREGATES)
        }
        for name in scores
    }


def curve_band(
    curves: np.ndarray, reps: int = N_BOOT, ci: float = 0.95, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean learning curve over seeds and a pointwise bootstrap band (whole curves are resampled).

    Args:
        curves: ``[seeds, x]`` values of each seed's curve on a common x grid.

    Returns:
        ``(mean, low, high)``, each ``[x]``; ``mean`` is exactly ``curves.mean(0)``; one seed gives no band.
    """
    x = np.asarray(curves, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"curves must be [seeds, x] with at least one seed, got shape {x.shape}")
    points, intervals = _estimates({"c": x[:, None, :]}, lambda s: s.mean(axis=0)[0], reps, ci, seed)
    return x.mean(axis=0), intervals["c"][0], intervals["c"][1]


def performance_profiles(
    scores: Mapping[str, np.ndarray],
    taus: Sequence[float] | np.ndarray,
    reps: int = N_BOOT,
    ci: float = 0.95,
    seed: int = 0,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Score distributions: for each group and threshold tau, the fraction of runs (x tasks) with score > tau,
    and a stratified-bootstrap interval of it (what rliable's ``create_performance_profile`` computes, with a
    seeded bootstrap: rliable's own takes no seed).

    Returns:
        ``(profiles, intervals)``: group -> ``[len(taus)]``, and group -> ``[2, len(taus)]`` (low, high).
    """
    library, _ = _rliable()
    tau = np.asarray(taus, dtype=np.float64)

    def profile(x: np.ndarray) -> np.ndarray:  # rliable's run-score distribution, with our seeded bootstrap
        return np.array([library.run_score_deviation(x, t) for t in tau])

    return _estimates({k: _matrix(v) for k, v in scores.items()}, profile, reps, ci, seed)


def probability_of_improvement(
    x: np.ndarray, y: np.ndarray, reps: int = N_BOOT, ci: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """rliable's probability of improvement of X over Y and its stratified-bootstrap CI.

    ``P(X > Y) + P(X = Y) / 2`` for a random run of X and a random run of Y (the Mann-Whitney U statistic over the
    ``n_x * n_y`` pairs), averaged over tasks. The bootstrap resamples X's runs and Y's runs independently, within
    each task (rliable's ``StratifiedIndependentBootstrap``).

    Args:
        x, y: ``[runs]`` or ``[runs, tasks]`` scores, the same number of tasks.

    Returns:
        ``(point, low, high)``.
    """
    if not 0.0 < ci < 1.0:
        raise ValueError(f"ci must be in (0, 1), got {ci}")
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    xm, ym = _matrix(x), _matrix(y)
    if xm.shape[1:] != ym.shape[1:]:
        raise ValueError(f"x and y must score the same tasks, got shapes {xm.shape} and {ym.shape}")
    library, metrics = _rliable()
    with warnings.catch_warnings(), _global_numpy_seed(seed):
        warnings.simplefilter("ignore", FutureWarning)
        p, i = library.get_interval_estimates(
            {"xy": [xm, ym]},
            metrics.probability_of_improvement,
            reps=reps,
            confidence_interval_size=ci,
            random_state=np.random.RandomState(seed),
        )
    lo, hi = np.asarray(i["xy"], np.float64).reshape(2)
    return float(np.asarray(p["xy"], np.float64).reshape(())), float(lo), float(hi)


def compare_claim(a: tuple[float, float, float, int], b: tuple[float, float, float, int]) -> str:
    """What two groups' ``(mean, ci_low, ci_high, n_seeds)`` say about the claim "a is above b", in words:
    ``holds`` only when the intervals are disjoint, ``does not hold`` when they are disjoint the other way, else
    the means' order with "not resolved" (overlapping intervals, or a single seed on one side)."""
    ma, la, ha, na = a
    mb, lb, hb, nb = b
    if ma == mb:
        return "equal means (not resolved at this budget)"
    if min(na, nb) < 2:
        return f"{'higher' if ma > mb else 'lower'} mean, but a single seed on one side (no CI)"
    if ma > mb and la > hb:
        return "holds (CIs disjoint)"
    if ma > mb:
        return "higher mean, CIs overlap (not resolved at this budget)"
    if ha < lb:
        return "does not hold (CIs disjoint, the other way)"
    return "lower mean, CIs overlap (not resolved at this budget)"
