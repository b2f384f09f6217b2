"""Re-evaluate groups of finished runs with more adaptation runs per task, as a Markdown table.

    .venv/bin/python scripts/reevaluate_runs.py --num-evals 10 -o table.md -g "PEARL-sparse" runs/x/pearl -g ...

Each ``-g LABEL DIR`` names a group; ``DIR`` is a run directory or a directory searched for them (a sweep root). Every
run is evaluated again with its own protocol but ``--num-evals`` runs per test task (``Run.evaluate``, seed 0), which
shrinks the evaluation noise of a ``fast`` run's single final run per task. The table gives, over the group's seeds,
the mean and a 95% percentile-bootstrap CI of the last trajectory's sparse return, its success, and the share of
adaptation runs that entered the goal in any trajectory.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from metarelabel.api import load_run
from metarelabel.evaluate import summarize
from metarelabel.experiments.report import find_runs
from metarelabel.experiments.stats import aggregate_estimates
from metarelabel.io import atomic_write_text

COLUMNS = (
    ("AverageReturn_all_test_tasks", "test return (last)", False),
    ("eval_test/success_last", "test success (last)", True),
    ("eval_test/success_any", "test success (any trajectory)", True),
)


def fmt(x: float, pct: bool) -> str:
    return f"{float(x):.1%}" if pct else f"{float(x):.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-g", "--group", nargs=2, action="append", required=True, metavar=("LABEL", "DIR"))
    ap.add_argument("--num-evals", type=int, default=10)
    ap.add_argument("-o", "--output", required=True)
    args = ap.parse_args(argv)
    if args.num_evals < 1:
        ap.error(f"--num-evals must be >= 1, got {args.num_evals}")
    groups = [(label, find_runs([path])) for label, path in args.group]
    lines = [
        f"| group | seeds | {' | '.join(f'{title} | 95% CI' for _, title, _ in COLUMNS)} |",
        "|---|---:|" + "---:|---|" * len(COLUMNS),
    ]
    for label, dirs in groups:
        rows = []
        for d in dirs:
            summary = summarize(load_run(d).evaluate(num_evals=args.num_evals))
            rows.append([summary[k] for k, _, _ in COLUMNS])
            print(
                f"{label}: {d}: "
                + ", ".join(f"{t} {fmt(v, p)}" for (_, t, p), v in zip(COLUMNS, rows[-1], strict=True))
            )
        x = np.asarray(rows, np.float64)
        cells = [label, str(len(dirs))]
        for j, (_, _, pct) in enumerate(COLUMNS):
            mean, lo, hi = aggregate_estimates({"g": x[:, j]})["g"]["mean"]  # rliable, seeded bootstrap
            cells += [fmt(mean, pct), f"[{fmt(lo, pct)}, {fmt(hi, pct)}]" if len(dirs) > 1 else "n/a"]
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines) + "\n"
    atomic_write_text(Path(args.output), table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
