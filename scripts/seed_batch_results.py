"""Markdown for docs/results/seed-batch.md from the runs of scripts/seed_batch_check.sh (see that script)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from metarelabel.logger import read_progress

KEY = "AverageReturn_all_test_tasks"


def final(run: Path) -> tuple[float, float]:
    s = json.loads((run / "eval.json").read_text())["summary"]
    return float(s[KEY]), float(s.get("eval_test/success_last", float("nan")))


def curve(run: Path) -> np.ndarray:
    return np.asarray(read_progress(run / "progress.csv")[KEY], float)


def main() -> None:
    root, iters, batched_s, separate_s = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    groups = {g: sorted((root / g).glob("s*"), key=lambda p: int(p.name[1:])) for g in ("batched", "separate")}
    seeds = [p.name for p in groups["batched"]]
    out = [
        "# Seeds as a batch dimension: batched runs against separate runs",
        "",
        "```bash",
        f"scripts/seed_batch_check.sh {iters} {seeds[0][1:]}-{seeds[-1][1:]}",
        "```",
        "",
        f"`point-robot` (dense reward), `fast` preset, {iters} iterations, 1 torch thread. `batched`: "
        "`metarelabel train --seeds`, the runs' gradient steps taken as one step over stacked weights; "
        "`separate`: the same seeds with `--sequential` (each run exactly as `metarelabel train --seed`). "
        "The batched step equals each run's plain step to float rounding (tests/test_seed_batch.py); over a "
        "run the rounding differences grow, so the runs are compared statistically.",
        "",
        "| seed | batched: final test return | separate: final test return | batched: success (last) | "
        "separate: success (last) |",
        "|---|---:|---:|---:|---:|",
    ]
    fb = {p.name: final(p) for p in groups["batched"]}
    fs = {p.name: final(p) for p in groups["separate"]}
    for s in seeds:
        out.append(f"| {s} | {fb[s][0]:.2f} | {fs[s][0]:.2f} | {fb[s][1]:.0%} | {fs[s][1]:.0%} |")
    rb = np.array([fb[s][0] for s in seeds])
    rs = np.array([fs[s][0] for s in seeds])
    out.append(f"| mean | {rb.mean():.2f} | {rs.mean():.2f} | | |")
    lo, hi = rs.min(), rs.max()
    inside = int(((rb >= lo) & (rb <= hi)).sum())
    cb = np.stack([curve(p) for p in groups["batched"]])
    cs = np.stack([curve(p) for p in groups["separate"]])
    evaluated = np.isfinite(cb).all(0) & np.isfinite(cs).all(0)  # the iterations with an evaluation
    cb, cs = cb[:, evaluated], cs[:, evaluated]
    gap = np.mean(np.abs(cb.mean(0) - cs.mean(0)))
    spread = np.mean(cs.std(0, ddof=1))
    out += [
        "",
        f"- {inside} of {len(seeds)} batched runs end inside the separate runs' range [{lo:.2f}, {hi:.2f}]; the "
        f"mean final returns differ by {abs(rb.mean() - rs.mean()):.2f}.",
        f"- Over the learning curves (test return at each of the {evaluated.sum()} evaluations), the mean of the "
        "batched runs is on "
        f"average {gap:.2f} from the mean of the separate runs, against a seed-to-seed standard deviation of "
        f"{spread:.2f} among the separate runs.",
        f"- {len(seeds)} seeds per side can only reveal a gross difference between the two; the precise check is the "
        "per-step equality in the test suite.",
        f"- Wall time on the machine that ran the script: batched {batched_s} s, separate {separate_s} s "
        "(one process each, one after the other; other jobs may have shared the machine).",
        "",
        "![batched](seed-batch/batched.png) ![separate](seed-batch/separate.png)",
        "",
    ]
    print("\n".join(out))


if __name__ == "__main__":
    main()
