"""One rule for every claim of a results page: when a baseline has converged, and when "X is better than Y" or
"X is as good as Y" holds.

The rule, as the pages state it (:data:`CONVERGENCE_RULE`, :data:`CLAIM_RULE`):

- **Converged.** A run's learning curve (its own evaluations, one value per evaluated iteration) has converged when
  (a) it has *plateaued*: the mean over its last 10% of evaluations differs from the mean over the 10% before by at
  most 5% of the final level or two standard errors of that difference (the evaluation's noise), whichever is
  larger; and (b) it has *not collapsed*: its final mean is not below the mean of its first 10% of evaluations by
  more than two standard errors. A group has converged when every seed has.
- **Claims.** Each seed's score is its re-evaluated metric (the mean over test tasks and adaptation runs). The
  probability of improvement ``P(X > Y)`` (rliable: a random run of X scores above a random run of Y, ties count
  half) gets a 95% stratified-bootstrap CI. "X better than Y" *holds* when the CI's lower end is above 0.5; "X as
  good as Y" *holds* when it is above 0.3 (X loses to Y in at most 70% of pairs, at 95% confidence); otherwise the
  claim *does not hold*. A claim is *not tested* when either side has fewer than 5 seeds, when the baseline Y has
  not converged, or when every seed of both sides scores the same (e.g. no success anywhere: the budget cannot tell).

Everything here is a pure function of arrays, so the rule is tested on its own (``tests/test_claims.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from metarelabel.experiments.stats import N_BOOT, probability_of_improvement

__all__ = [
    "AS_GOOD_MARGIN",
    "CLAIM_KINDS",
    "CLAIM_RULE",
    "CONVERGENCE_RULE",
    "MIN_SEEDS",
    "Convergence",
    "Verdict",
    "convergence",
    "judge",
]

MIN_SEEDS = 5
"""The fewest seeds per side that a claim is judged on."""

AS_GOOD_MARGIN = 0.3
""""X as good as Y" holds when the lower end of P(X > Y)'s 95% CI is above this."""

WINDOW = 0.1
"""Share of a curve's evaluations in each window of the convergence rule."""

REL_TOL = 0.05
"""A plateau may move by this share of its final level (or by two standard errors, whichever is larger)."""

CLAIM_KINDS = {"better": 0.5, "as-good": AS_GOOD_MARGIN}
"""Claim kind -> the value that the lower end of P(X > Y)'s CI must exceed."""

CONVERGENCE_RULE = (
    "A run has converged when (a) the mean of its own evaluations over the last 10% of them differs from the mean "
    "over the 10% before by at most 5% of the final level or two standard errors of that difference, whichever is "
    "larger (a plateau), and (b) its final mean is not below the mean of its first 10% of evaluations by more than "
    "two standard errors (no collapse). A method has converged when every seed has."
)

CLAIM_RULE = (
    "Each seed scores its re-evaluated metric. P(X > Y) is rliable's probability of improvement with a 95% "
    'stratified-bootstrap CI. "X better than Y" holds when the CI\'s lower end is above 0.5; "X as good as Y" '
    f"holds when it is above {AS_GOOD_MARGIN}; otherwise the claim does not hold. A claim is not tested when a side "
    f"has fewer than {MIN_SEEDS} seeds, when the baseline Y has not converged, or when every seed of both sides "
    "scores the same (no success anywhere, say)."
)


@dataclass(frozen=True)
class Convergence:
    """The convergence rule applied to one curve."""

    plateau: bool
    collapsed: bool
    final: float
    change: float
    """Final window's mean minus the previous window's."""
    tolerance: float
    """What :attr:`change` may be in absolute value: ``max(REL_TOL * |final|, 2 SE)``."""

    @property
    def converged(self) -> bool:
        return self.plateau and not self.collapsed


def _se(a: np.ndarray, b: np.ndarray) -> float:
    """Standard error of ``mean(a) - mean(b)`` (independent windows, sample variances)."""
    return float(np.sqrt(np.var(a, ddof=1) / a.size + np.var(b, ddof=1) / b.size))


def convergence(curve: Sequence[float] | np.ndarray) -> Convergence:
    """Apply :data:`CONVERGENCE_RULE` to one learning curve (NaN entries, iterations without evaluation, dropped).

    Windows hold ``max(2, round(0.1 n))`` evaluations; a curve needs at least three windows of them.
    """
    x = np.asarray(curve, dtype=np.float64)
    x = x[np.isfinite(x)]
    k = max(2, int(round(WINDOW * x.size)))
    if x.size < 3 * k:
        raise ValueError(f"a learning curve needs at least {3 * k} evaluations for the convergence rule, got {x.size}")
    last, before, first = x[-k:], x[-2 * k : -k], x[:k]
    final = float(last.mean())
    change = final - float(before.mean())
    tolerance = max(REL_TOL * abs(final), 2.0 * _se(last, before))
    collapsed = float(first.mean()) - final > 2.0 * _se(last, first)
    return Convergence(abs(change) <= tolerance, bool(collapsed), final, change, tolerance)


@dataclass(frozen=True)
class Verdict:
    """One claim judged by :data:`CLAIM_RULE`."""

    verdict: str
    """``holds``, ``does not hold`` or ``not tested``."""
    reason: str
    poi: tuple[float, float, float] | None
    """``(P(X > Y), CI low, CI high)``; None when not tested for lack of seeds."""


def judge(
    kind: str,
    x: Sequence[float] | np.ndarray,
    y: Sequence[float] | np.ndarray,
    y_converged: bool,
    reps: int = N_BOOT,
    seed: int = 0,
) -> Verdict:
    """Judge "X <kind> Y" from the seeds' scores ``x`` and ``y`` by :data:`CLAIM_RULE`.

    Args:
        kind: ``better`` or ``as-good`` (:data:`CLAIM_KINDS`).
        x, y: one score per seed.
        y_converged: whether the baseline's every seed converged (:func:`convergence`).
    """
    if kind not in CLAIM_KINDS:
        raise ValueError(f"claim kind must be one of {sorted(CLAIM_KINDS)}, got {kind!r}")
    xs, ys = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if min(xs.size, ys.size) < MIN_SEEDS:
        return Verdict("not tested", f"fewer than {MIN_SEEDS} seeds ({xs.size} and {ys.size})", None)
    poi = probability_of_improvement(xs, ys, reps=reps, seed=seed)
    if not y_converged:
        return Verdict("not tested", "the baseline has not converged", poi)
    if np.all(np.concatenate([xs, ys]) == xs[0]):
        return Verdict("not tested", f"every seed of both scores {xs[0]:g}", poi)
    bar = CLAIM_KINDS[kind]
    if poi[1] > bar:
        return Verdict("holds", f"P(X > Y) CI lower end {poi[1]:.2f} > {bar}", poi)
    return Verdict("does not hold", f"P(X > Y) CI lower end {poi[1]:.2f} <= {bar}", poi)
