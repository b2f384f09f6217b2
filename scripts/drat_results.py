"""Write docs/results/drat.md from the runs of scripts/reproduce_drat.sh.

Per family: the final test return (mean over seeds, 95% stratified-bootstrap CI of the mean: rliable's, as in
``metarelabel report``) and learning curves with bootstrap bands, then the rho_pi curve (paper Fig. 4) and the
value-error curves (Fig. 5) of DRaT's seed 0 on the dense point robot, and which of the paper's qualitative claims
hold at this budget, computed from the table.
Only runs that exist are reported; a part that was not run says so.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np

from metarelabel.experiments.naming import budget_root
from metarelabel.experiments.plot import plot_runs
from metarelabel.experiments.stats import aggregate_estimates, compare_claim

PARTS = {
    "point-robot-dense": ("runs/drat/point-robot-dense", "Point-Robot-Params, dense, one goal (Fig. 3a)"),
    "hopper": ("runs/drat/hopper-params", "Hopper-Params (Fig. 3b)"),
    "reacher3d": ("runs/drat/reacher3d", "3-D reacher, goals and parameters, sparse (Fig. 2)"),
    "reacher3d-r035": (
        "runs/drat/reacher3d-r035",
        "3-D reacher, goals and parameters, sparse, success radius 0.35 (Fig. 2)",
    ),
}
CLAIMS = {
    "point-robot-dense": [("drat", "pearl"), ("drat", "ist"), ("drat", "mql")],
    "hopper": [("drat", "pearl"), ("drat", "ist")],
    "reacher3d": [("drat", "pearl"), ("pearl", "air"), ("drat", "air"), ("drat", "hfr"), ("drat", "mql")],
    "reacher3d-r035": [
        ("drat", "pearl"),
        ("drat", "htr-ser"),
        ("pearl", "air"),
        ("htr-ser", "air"),
        ("drat", "air"),
        ("drat", "hfr"),
    ],
}


def _iterations(root: Path) -> str:
    """The ``collect.num_iterations`` of the runs under ``root`` (from their config.json)."""
    found = {json.loads(c.read_text())["collect"]["num_iterations"] for c in root.rglob("config.json")}
    return ", ".join(str(n) for n in sorted(found)) or "?"


def _curve(run: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    with (run / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    x = np.array([float(r["Iteration"]) for r in rows])
    y = np.array([float(r[key]) if r.get(key) not in (None, "") else math.nan for r in rows])
    return x, y


def _figures(run: Path, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(*_curve(run, "relabel/rho_pi_mean"), marker="o")
    ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax.set(xlabel="iteration", ylabel="mean rho_pi on transferred steps", title="rho_pi (cf. paper Fig. 4)")
    fig.tight_layout()
    fig.savefig(out / "rho_pi.png", dpi=120)
    plt.close(fig)
    names.append("rho_pi.png")
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(*_curve(run, "relabel/value_error_dr"), marker="o", label="DRaE (transferred V~)")
    ax.plot(*_curve(run, "relabel/value_error_v"), marker="s", label="PEARL's target V")
    ax.set(xlabel="iteration", ylabel="|mean estimate - mean MC return|", title="value error (cf. paper Fig. 5)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "value_error.png", dpi=120)
    plt.close(fig)
    names.append("value_error.png")
    return names


def _table(root: Path, out: Path, part: str) -> tuple[list[str], dict[str, tuple[float, float, float, int]]]:
    """Markdown table of the finished runs under ``root`` (``<algo>/s<seed>``), the learning-curve figure, and
    per-algorithm ``(mean, ci_low, ci_high, n_seeds)`` of the final test return."""
    finished: dict[str, list[Path]] = {}
    unfinished: list[str] = []
    for algo_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        for run in sorted(algo_dir.glob("s*")):
            (finished.setdefault(algo_dir.name, []) if (run / "eval.json").exists() else unfinished).append(
                run if (run / "eval.json").exists() else str(run)
            )
    lines = [
        "| algorithm | seeds | final test return | 95% CI | first-trajectory return | runs |",
        "|---|---:|---:|---|---:|---|",
    ]
    stats = {}
    for algo, runs in finished.items():
        ev = [json.loads((r / "eval.json").read_text())["summary"] for r in runs]
        ret = np.array([e["AverageReturn_all_test_tasks"] for e in ev])
        first = np.array([e["eval_test/return_first"] for e in ev])
        mean, lo, hi = aggregate_estimates({algo: ret})[algo]["mean"]  # rliable's bootstrap, as the report's
        if len(runs) < 2:
            lo = hi = math.nan
        stats[algo] = (mean, lo, hi, len(runs))
        ci = f"[{lo:.3f}, {hi:.3f}]" if len(runs) > 1 else "n/a (1 seed)"
        where = ", ".join(f"`{r}`" for r in runs)
        lines.append(f"| {algo} | {len(runs)} | {mean:.3f} | {ci} | {first.mean():.3f} | {where} |")
    lines.append("")
    if unfinished:
        lines += ["Unfinished (not in the table): " + ", ".join(f"`{u}`" for u in unfinished) + ".", ""]
    dirs = [r for runs in finished.values() for r in runs]
    if dirs:
        name = f"{part}_test_return.png"
        plot_runs(
            dirs,
            out / name,
            label_by=lambda d, _cfg: d.parent.name,
            title="test return (mean and 95% bootstrap band over seeds)",
            ignore_keys=("seed", "relabel"),
        )
        lines += [f"![test return]({out.name}/{name})", ""]
    return lines, stats


def _claim(stats: dict[str, tuple[float, float, float, int]], a: str, b: str) -> str:
    if a not in stats or b not in stats:
        return f"{a} > {b}: not measured"
    return f"{a} > {b}: {compare_claim(stats[a], stats[b])}; {a} {stats[a][0]:.3f} vs {b} {stats[b][0]:.3f}"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--iters", default="preset", help="DRAT_ITERS of the runs ('preset': the presets' own)")
    p.add_argument("-o", "--output", type=Path, default=Path("docs/results/drat.md"))
    p.add_argument("--parts", nargs="+", choices=list(PARTS), default=list(PARTS), help="parts on the page (all)")
    args = p.parse_args(argv)
    out_dir = args.output.with_suffix("")
    out_dir.mkdir(parents=True, exist_ok=True)
    budget = (
        "reduced budgets stated per part (the presets' own: 40 iterations for point-robot-params dense-fast, 60 for"
        " hopper-params and reacher3d-goal-params fast)"
    )
    lines = [
        "# DRaT reproduction at a reduced budget",
        "",
        f"Generated by `scripts/reproduce_drat.sh` (`scripts/drat_results.py`), {budget}, CPU. Every number below"
        " comes from the runs listed under each table; a part that was not run is marked so.",
        "",
    ]
    for part in args.parts:
        root = budget_root(Path(PARTS[part][0]), None if args.iters == "preset" else int(args.iters))
        title = PARTS[part][1]
        lines += [f"## {title}", ""]
        if not root.exists():
            lines += [f"Not run (`{root}` does not exist).", ""]
            continue
        table, stats = _table(root, out_dir, part)
        lines += [f"Budget: {_iterations(root)} iterations per run (`{root}`).", ""]
        lines += [*table, "Qualitative claims of the paper at this budget (final test return):", ""]
        lines += [f"- {_claim(stats, a, b)}" for a, b in CLAIMS[part]]
        lines.append("")
        run = root / "drat" / "s0"
        if part == "point-robot-dense" and (run / "progress.csv").exists():
            figs = _figures(run, out_dir)
            lines += [f"DRaT seed 0 (`{run}`): the diagnostics of the paper's Figs. 4-5.", ""]
            lines += [f"![{f}]({out_dir.name}/{f})" for f in figs]
            x, rho = _curve(run, "relabel/rho_pi_mean")
            _, e_dr = _curve(run, "relabel/value_error_dr")
            _, e_v = _curve(run, "relabel/value_error_v")
            ok = np.isfinite(rho)
            if ok.sum() >= 2:
                lines += [
                    "",
                    f"- rho_pi: {rho[ok][0]:.3f} at iteration {int(x[ok][0])}, {rho[ok][-1]:.3f} at iteration "
                    f"{int(x[ok][-1])} ({'rising' if rho[ok][-1] > rho[ok][0] else 'not rising'}).",
                ]
            both = np.isfinite(e_dr) & np.isfinite(e_v)
            if both.any():
                below = float((e_dr[both] < e_v[both]).mean())
                lines.append(
                    f"- value error: DRaE below PEARL's V in {below:.0%} of the {int(both.sum())} iterations "
                    f"(mean {np.mean(e_dr[both]):.1f} vs {np.mean(e_v[both]):.1f}, reward-scaled units)."
                )
            lines.append("")
    args.output.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
