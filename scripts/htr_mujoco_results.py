"""Write docs/results/htr-mujoco.md from the runs of scripts/reproduce_htr_mujoco.sh.

.venv/bin/python scripts/htr_mujoco_results.py [--runs RUNS] [--wheeled-iters N] [--ant-iters N] [-o PAGE]

Per family (the sparse wheeled robot, the sparse ant on the goal semicircle; HTR paper Figs. 4-5): a table of
PEARL-sparse, the paper's oracle (PEARL, dense critic, sparse context and evaluation), HTR-SER and HTR-EC with the
final sparse test return and the test success of the last trajectory and of any trajectory (mean over seeds and 95%
stratified-bootstrap CI of the mean: rliable's, as in ``metarelabel report``), the run directories, the learning
curves the reproduction script drew next to the page, and the paper's two qualitative claims with a verdict per
metric read from the intervals. Runs are read from ``RUNS/<family>-it<iters>/{main,oracle,k03}/<algo>/s<seed>``; a
budget that was not run falls back to the largest one that was, and a family with no runs at all says "Not run".
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from metarelabel.experiments.naming import budget_root
from metarelabel.experiments.stats import aggregate_estimates, compare_claim

PARTS: dict[str, tuple[str, str]] = {
    "wheeled": ("wheeled-goal", "Sparse wheeled robot (`wheeled-goal`)"),
    "ant": ("ant-goal-semicircle", "Sparse ant, goals on a semicircle (`ant-goal-semicircle`)"),
}
"""Part -> (family, section title)."""
GROUPS: tuple[tuple[str, str], ...] = (
    ("PEARL-sparse", "main/pearl"),
    ("oracle", "oracle/pearl"),
    ("HTR-SER", "k03/htr-ser"),
    ("HTR-EC", "k03/htr-ec"),
)
"""(name on the page, directory under the part's root holding its ``s<seed>`` runs)."""
HTR = ("HTR-SER", "HTR-EC")
METRICS: tuple[tuple[str, str, str], ...] = (
    ("success_last", "eval_test/success_last", "last-trajectory success"),
    ("success_any", "eval_test/success_any", "any-trajectory success"),
    ("return", "AverageReturn_all_test_tasks", "sparse test return"),
)
"""(short name, ``eval.json`` summary key, words); the success metrics first: they decide the verdicts."""
FIGURES: tuple[tuple[str, str], ...] = (
    ("AverageReturn_all_test_tasks.png", "sparse test return"),
    ("eval_test_success_last.png", "test success of the last trajectory"),
    ("eval_test_success_any.png", "test success of any trajectory"),
)
"""Figures ``scripts/reproduce_htr_mujoco.sh`` draws into ``<page dir>/htr-mujoco/<part>/`` (linked if present)."""

Stats = tuple[float, float, float, int]
"""``(mean, ci_low, ci_high, n_seeds)`` of one metric of one group; the CI is ``nan`` with a single seed."""


def collect(root: Path) -> tuple[dict[str, list[Path]], list[Path]]:
    """Finished runs (with ``eval.json``) of each group under ``root``, and the unfinished ones."""
    finished: dict[str, list[Path]] = {}
    unfinished: list[Path] = []
    for name, sub in GROUPS:
        for run in sorted((root / sub).glob("s*")):
            if (run / "eval.json").is_file():
                finished.setdefault(name, []).append(run)
            elif run.is_dir():
                unfinished.append(run)
    return finished, unfinished


def group_stats(runs: Sequence[Path]) -> dict[str, Stats]:
    """Per metric, the mean over the runs' final evaluations and its 95% bootstrap CI (``nan`` for one run)."""
    summaries = [json.loads((r / "eval.json").read_text())["summary"] for r in runs]
    out: dict[str, Stats] = {}
    for short, key, _ in METRICS:
        values = np.array([float(s[key]) for s in summaries])
        mean, lo, hi = aggregate_estimates({short: values})[short]["mean"]
        if len(values) < 2:
            lo = hi = math.nan
        out[short] = (mean, lo, hi, len(values))
    return out


def better_htr(stats: dict[str, dict[str, Stats]]) -> str | None:
    """The HTR variant with the higher mean last-trajectory success (ties: any-trajectory success, then return)."""
    present = [h for h in HTR if h in stats]
    if not present:
        return None
    return max(present, key=lambda h: tuple(stats[h][m][0] for m, _, _ in METRICS))


def _all_zero(s: Stats) -> bool:
    """A success rate (never negative) whose mean is 0: no seed succeeded on any test task."""
    return s[0] == 0.0


def above(a: Stats, b: Stats, metric: str) -> str:
    """Verdict on "a above b" (``compare_claim``), except where no seed of either succeeds (a success metric)."""
    if metric != "return" and _all_zero(a) and _all_zero(b):
        return "not tested (no seed of either succeeds at this budget)"
    return compare_claim(a, b)


def close_to(a: Stats, oracle: Stats, metric: str) -> str:
    """Verdict on "a is close to the oracle": a's mean inside the oracle's 95% CI."""
    ma, la, ha, na = a
    mo, lo, ho, no = oracle
    if metric != "return" and _all_zero(a) and _all_zero(oracle):
        return "not tested (no seed of either succeeds at this budget)"
    if min(na, no) < 2:
        return "not resolved (a single seed on one side: no CI)"
    if lo <= ma <= ho:
        return "holds (HTR's mean inside the oracle's CI)"
    if la > ho:
        return "exceeded (HTR above the oracle, CIs disjoint)"
    if ha < lo:
        return "does not hold (HTR below the oracle, CIs disjoint)"
    return "not resolved (CIs overlap, HTR's mean outside the oracle's CI)"


def _fmt(x: float, metric: str) -> str:
    return f"{x:.1%}" if metric != "return" else f"{x:.3g}"


def table(finished: dict[str, list[Path]], stats: dict[str, dict[str, Stats]]) -> list[str]:
    lines = [
        "| method | seeds | sparse test return | 95% CI | success (last trajectory) | 95% CI "
        "| success (any trajectory) | 95% CI | runs |",
        "|---|---:|---:|---|---:|---|---:|---|---|",
    ]
    for name, _ in GROUPS:
        if name not in stats:
            continue
        cells = [name, str(len(finished[name]))]
        for metric in ("return", "success_last", "success_any"):
            mean, lo, hi, n = stats[name][metric]
            cells += [_fmt(mean, metric), f"[{_fmt(lo, metric)}, {_fmt(hi, metric)}]" if n > 1 else "n/a (1 seed)"]
        cells.append(", ".join(f"`{r}`" for r in finished[name]))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


CLAIMS: tuple[tuple[str, str, str], ...] = (
    ("PEARL-sparse", "> PEARL-sparse", "HTR meta-trains where PEARL-sparse does not"),
    ("oracle", "close to the oracle", "HTR comes close to the dense-critic oracle"),
)
"""The paper's claims: (the group HTR is compared with, the relation, the claim in words)."""


def verdict(a: Stats, other_group: str, b: Stats, metric: str) -> str:
    return (above if other_group == "PEARL-sparse" else close_to)(a, b, metric)


def claims(stats: dict[str, dict[str, Stats]]) -> list[str]:
    """The paper's claims for the better HTR variant, one verdict per metric; the other variant's on the
    last-trajectory success."""
    best = better_htr(stats)
    if best is None:
        return ["- No HTR run finished: the claims are not measured."]
    if sum(h in stats for h in HTR) == 1:
        lines = [f"Only **{best}** of the HTR variants was run (`HTR_ALGOS`).", ""]
    else:
        lines = [
            f"Better HTR variant at this budget: **{best}** (higher mean last-trajectory success; ties: any-trajectory"
            " success, then return). It is picked after the fact, which favours HTR a little.",
            "",
        ]
    for other, relation, words in CLAIMS:
        what = f"**{best} {relation}** ({words})"
        if other not in stats:
            lines.append(f"- {what}: not measured ({other} has no finished run).")
            continue
        for i, (metric, _, name) in enumerate(METRICS):
            a, b = stats[best][metric], stats[other][metric]
            line = f"{verdict(a, other, b, metric)}; {best} {_fmt(a[0], metric)} vs {other} {_fmt(b[0], metric)}"
            if i == 0:  # the headline: the last trajectory's success
                lines.append(f"- {what}, {name}: {line}")
            else:
                note = (
                    " (also counts the control cost: not a verdict on reaching the goal)" if metric == "return" else ""
                )
                lines.append(f"  - {name}{note}: {line}")
    for rest in (h for h in HTR if h in stats and h != best):
        m = "success_last"
        found = [
            f"{relation}: {verdict(stats[rest][m], other, stats[other][m], m)}"
            for other, relation, _ in CLAIMS
            if other in stats
        ]
        if found:
            lines.append(f"- {rest} (the other variant), last-trajectory success: " + "; ".join(found) + ".")
    return lines


def _budget(runs: Sequence[Path]) -> str:
    """Iterations, gradient steps per iteration and test tasks of ``runs`` (their ``config.json``), and their wall
    time (the last ``time/total_s`` of their ``progress.csv``)."""
    iters, steps, tests, wall = set(), set(), set(), []
    for r in runs:
        cfg = json.loads((r / "config.json").read_text())
        iters.add(cfg.get("collect", {}).get("num_iterations"))
        steps.add(cfg.get("collect", {}).get("num_train_steps_per_itr"))
        tests.add(cfg.get("env", {}).get("n_test_tasks"))
        if (r / "progress.csv").is_file():
            with (r / "progress.csv").open() as f:
                rows = list(csv.DictReader(f))
            if rows and rows[-1].get("time/total_s") not in (None, ""):
                wall.append(float(rows[-1]["time/total_s"]))

    def join(vals: set) -> str:
        return ", ".join(str(v) for v in sorted(v for v in vals if v is not None)) or "?"

    text = f"{join(iters)} iteration{'' if iters == {1} else 's'} per run"
    if any(s is not None for s in steps):
        text += f" of {join(steps)} gradient steps"
    if any(t is not None for t in tests):
        text += f", evaluated on {join(tests)} test tasks"
    if wall:
        text += f"; wall time per run {min(wall) / 60:.1f}-{max(wall) / 60:.1f} min"
    return text


def section(part: str, root: Path, fig_dir: Path, fig_link: str) -> list[str]:
    """The page's section of one part: "Not run", or its budget, table, figures and claims."""
    lines = [f"## {PARTS[part][1]}", ""]
    if not root.is_dir():
        pattern = root.parent / f"{PARTS[part][0]}-it*"
        return [*lines, f"Not run (no run directory `{pattern}`).", ""]
    finished, unfinished = collect(root)
    if not finished:
        return [*lines, f"Not run (no finished run under `{root}`).", ""]
    stats = {name: group_stats(runs) for name, runs in finished.items()}
    lines += [f"Budget: {_budget([r for runs in finished.values() for r in runs])} (`{root}`).", ""]
    lines += [*table(finished, stats), ""]
    if unfinished:
        lines += ["Unfinished (not in the table): " + ", ".join(f"`{u}`" for u in unfinished) + ".", ""]
    figs = [(name, what) for name, what in FIGURES if (fig_dir / name).is_file()]
    for name, what in figs:
        lines += [f"![{what}]({fig_link}/{name})", ""]
    if figs:
        lines += ["In the figures `pearl ... [rl=sparse]` is PEARL-sparse and `pearl ... [rl=dense]` the oracle.", ""]
    if (fig_dir / "report.md").is_file():
        lines += [f"`metarelabel report`'s table and curves (IQM and mean): [report.md]({fig_link}/report.md).", ""]
    lines += ["### The paper's claims at this budget", "", *claims(stats), ""]
    return lines


def page(runs: Path, iters: dict[str, int], out: Path) -> str:
    fig_base = out.with_suffix("")
    lines = [
        "# HTR on the sparse MuJoCo goal families at a reduced budget",
        "",
        "Generated by `scripts/reproduce_htr_mujoco.sh` (`scripts/htr_mujoco_results.py`): the HTR paper's"
        " wheeled and ant goal reaching (its Figs. 4-5) with PEARL-sparse, the paper's oracle (PEARL whose critic"
        " trains on the dense reward while its context and evaluation see the sparse reward only), HTR-SER and/or"
        " HTR-EC at K = 0.3 (each table lists what ran), fast presets, seeds 0 and 1, at the iteration budget"
        " stated per family. Every number below comes from the runs listed in the tables; a family that was not run"
        " says so.",
        "",
        "Each value is the run's final evaluation on the test tasks (one adaptation run per task), as mean over"
        " seeds with a 95% stratified-bootstrap CI (rliable; with 2 seeds it spans the two seeds' values). Success"
        " is the family's own test (the robot's distance to the goal within the success radius: 0.5 for the"
        " wheeled robot, 0.8 for the ant). The verdicts read the success metrics first: the sparse reward is never"
        " exactly zero here (it also carries the control cost, and for the ant the contact cost and the survive"
        " bonus), so the sparse return ranks methods partly by how they move, not only by whether they reach the"
        ' goal. "Above" holds only where the CIs are disjoint; "close to the oracle" holds where HTR\'s mean lies'
        " inside the oracle's CI.",
        "",
    ]
    for part in PARTS:
        link = f"{fig_base.name}/{part}"
        lines += section(part, budget_root(runs / PARTS[part][0], iters[part]), fig_base / part, link)
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=Path, default=Path("runs/htr-mujoco"), help="the reproduction's RUNS")
    p.add_argument("--wheeled-iters", type=int, default=20)
    p.add_argument("--ant-iters", type=int, default=20)
    p.add_argument("-o", "--output", type=Path, default=Path("docs/results/htr-mujoco.md"))
    args = p.parse_args(argv)
    text = page(args.runs, {"wheeled": args.wheeled_iters, "ant": args.ant_iters}, args.output)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
