"""The baselines' claims, read from the reports that ``scripts/reproduce_baselines.sh`` writes.

.venv/bin/python scripts/baselines_claims.py PART...   (PART: pr, near, wheeled, cheetah)

Per part, one line per claim and metric (final test return, last-trajectory test success): what the means and their
95% bootstrap intervals over the seeds say (``metarelabel.experiments.stats.compare_claim``).
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

from metarelabel.experiments.stats import compare_claim

OUT = Path(__file__).resolve().parents[1] / "docs" / "results" / "baselines"
RELABELING = [("hfr", "random-relabel"), ("hfr", "pearl"), ("htr-ser", "pearl"), ("hfr", "htr-ser"), ("hipi", "pearl")]
CLAIMS = {"pr": RELABELING, "near": RELABELING, "wheeled": RELABELING, "cheetah": [("mql", "pearl")]}
METRICS = [("return", "test return"), ("success", "last-trajectory test success")]


def read(part: str) -> dict[str, dict[str, str]]:
    with open(OUT / part / "report.csv", newline="") as f:
        return {row["algo"]: row for row in csv.DictReader(f)}


def stats(row: dict[str, str], key: str) -> tuple[float, float, float, int]:
    """``(mean, ci_low, ci_high, n_seeds)`` of one metric of one group."""
    mean, lo, hi = (float(row[f"{key}_mean{end}"]) for end in ("", "_ci_low", "_ci_high"))
    return mean, lo, hi, int(row["n_seeds"])


def claims(part: str) -> list[str]:
    rows, lines = read(part), []
    for a, b in CLAIMS[part]:
        if a not in rows or b not in rows:
            continue
        for key, what in METRICS:
            sa, sb = stats(rows[a], key), stats(rows[b], key)
            verdict = compare_claim(sa, sb)
            if part == "cheetah":  # the claim is "competitive": not below PEARL with disjoint intervals
                ok = not verdict.startswith("does not hold")
                verdict = f"{'competitive' if ok else 'not competitive'} ({verdict})"
            lines.append(f"- {a} ≥ {b}, {what}: {verdict}; {a} {sa[0]:.3g} vs {b} {sb[0]:.3g}")
    return lines


if __name__ == "__main__":
    for p in sys.argv[1:]:
        print("\n".join(claims(p)))
