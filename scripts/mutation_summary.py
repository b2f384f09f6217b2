"""Markdown table of the mutmut results left by scripts/mutation.sh in .mutation/<module>/results.txt.

.venv/bin/python scripts/mutation_summary.py [module ...]
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / ".mutation"


def main(names: list[str]) -> None:
    dirs = [ROOT / n for n in names] if names else sorted(p for p in ROOT.iterdir() if (p / "results.txt").is_file())
    print("| module | mutants | killed | survived | no test covers it | other |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for d in dirs:
        lines = [ln.strip() for ln in (d / "results.txt").read_text().splitlines() if ": " in ln]
        c = Counter(ln.rsplit(": ", 1)[1] for ln in lines)
        other = sum(v for k, v in c.items() if k not in ("killed", "survived", "no tests"))
        print(f"| {d.name} | {len(lines)} | {c['killed']} | {c['survived']} | {c['no tests']} | {other} |")


if __name__ == "__main__":
    main(sys.argv[1:])
