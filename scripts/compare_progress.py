"""Compare two runs' ``progress.csv`` on every column except timings: the check that a refactor changed nothing.

    python scripts/compare_progress.py RUN_A RUN_B      # exit 0 and "identical" when every row matches

Columns under ``time/`` differ from run to run and are ignored; any other difference (a missing column, a row
count, one cell) is printed and the exit status is 1.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path


def differences(a: Path, b: Path, ignore: tuple[str, ...] = ("time/",)) -> list[str]:
    """Human-readable differences between two progress files (empty when identical outside ``ignore``)."""
    rows = [list(csv.DictReader(p.open())) for p in (a, b)]
    cols = [[c for c in (r[0] if r else {}) if not c.startswith(ignore)] for r in rows]
    out = []
    if cols[0] != cols[1]:
        out.append(
            f"columns differ: only in A {sorted(set(cols[0]) - set(cols[1]))}, "
            f"only in B {sorted(set(cols[1]) - set(cols[0]))}, or in another order"
        )
    if len(rows[0]) != len(rows[1]):
        out.append(f"row counts differ: {len(rows[0])} vs {len(rows[1])}")
    shared = [c for c in cols[0] if c in cols[1]]
    for i, (ra, rb) in enumerate(zip(*rows, strict=False)):
        out += [f"row {i} {c}: {ra[c]!r} vs {rb[c]!r}" for c in shared if ra[c] != rb[c]]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="run directory (or progress.csv)")
    ap.add_argument("b", type=Path, help="run directory (or progress.csv)")
    args = ap.parse_args(argv)
    paths = [p / "progress.csv" if p.is_dir() else p for p in (args.a, args.b)]
    diff = differences(*paths)
    if diff:
        print("\n".join(diff[:50]) + (f"\n... {len(diff) - 50} more" if len(diff) > 50 else ""))
        return 1
    n = sum(1 for _ in paths[0].open()) - 1
    print(f"identical: {n} rows, every column but time/*")
    return 0


if __name__ == "__main__":
    sys.exit(main())
