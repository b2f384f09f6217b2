"""The hopper probes of docs/drat.md: why DRaT and IST fall behind PEARL on Hopper-Params, and which setting changes it.

Each variant is one algorithm with its overrides, trained on ``hopper-params`` ``fast`` for ``--iters`` iterations
(evaluated every 2), one torch thread per run, ``--workers`` runs at a time::

    metarelabel train --family hopper-params --preset fast --algo ALGO --seed S --run-dir RUNS/NAME-sS \\
        collect.num_iterations=ITERS eval.every=2 num_threads=1 OVERRIDES...

``--family`` trains another family instead (e.g. the sparse 3-D reacher) and ``--set KEY=VALUE`` adds an override
to every run of the probe (e.g. that family's ``env.params``).

Then it prints a Markdown table per variant (mean over the seeds that finished, and each seed): the final and the
peak test return, the final ``train/q_mean``, and the mean ``rho_d`` and ``rho_pi`` of the transferred steps over the
run. A finished run (``eval.json``) is not trained again, so ``--table-only`` and reruns are cheap.

    .venv/bin/python scripts/probe_drat_hopper.py --variants pearl air drat drat-rho1 --seeds 0 1 --workers 2
    .venv/bin/python scripts/probe_drat_hopper.py --family reacher3d-goal-params --iters 15 \\
        --set 'env.params={"success_radius": 0.35}' --runs runs/drat/probe-reacher-r035 --variants drat-trunc-rho1
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

VARIANTS: dict[str, tuple[str, tuple[str, ...], str]] = {
    "pearl": ("pearl", (), "PEARL"),
    "air": ("air", (), "PEARL's target on the transferred rows (no correction)"),
    "drat": ("drat", (), "DRaT, the defaults (sigma = the model's std, mix 0.5)"),
    "drat-trunc": ("drat-trunc", (), "DRaT, rho_pi truncated at 1"),
    "ist": ("ist", (), "IST, the defaults"),
    "htr-ser-k0.3": ("htr-ser", ("relabel.k=0.3",), "HTR-SER, K = 0.3 (the best K on the point robot)"),
    "drat-mix0.1": ("drat", ("relabel.mix_ratio=0.1",), "DRaT, mix 0.1"),
    "drat-sigma0.01": ("drat", ("relabel.sigma=0.01",), "DRaT, sigma 0.01"),
    "drat-heads": (
        "drat",
        ("relabel.dynamics_ratio=heads", "relabel.rho_d_max=1"),
        "DRaT, rho_d = min(p_j / p_i, 1) (the source task's head)",
    ),
    "drat-trunc-heads": (
        "drat-trunc",
        ("relabel.dynamics_ratio=heads", "relabel.rho_d_max=1"),
        "DRaT-trunc, rho_d = min(p_j / p_i, 1)",
    ),
    "drat-rho1": (
        "drat",
        ("relabel.sigma=1000", "relabel.rho_d_max=1"),
        "DRaT, sigma 1000 and rho_d <= 1 (rho_d = 1 unless p_j finds s' implausible)",
    ),
    "drat-trunc-rho1": (
        "drat-trunc",
        ("relabel.sigma=1000", "relabel.rho_d_max=1"),
        "DRaT-trunc, sigma 1000 and rho_d <= 1",
    ),
}


def run_dir(runs: Path, name: str, seed: int) -> Path:
    return runs / f"{name}-s{seed}"


def train(
    runs: Path, name: str, seed: int, iters: int, family: str = "hopper-params", extra: tuple[str, ...] = ()
) -> int:
    out = run_dir(runs, name, seed)
    if (out / "eval.json").is_file():
        return 0
    algo, overrides, _ = VARIANTS[name]
    cmd = [
        sys.executable, "-m", "metarelabel", "train", "--family", family, "--preset", "fast",
        "--algo", algo, "--seed", str(seed), "--run-dir", str(out), "--overwrite", "--quiet",
        f"collect.num_iterations={iters}", "eval.every=2", "num_threads=1", *extra, *overrides,
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT / "src"))
    out.parent.mkdir(parents=True, exist_ok=True)
    with (runs / f"{name}-s{seed}.log").open("w") as log:
        return subprocess.run(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, check=False).returncode


def _column(rows: list[dict[str, str]], key: str) -> list[float]:
    return [float(r[key]) for r in rows if r.get(key) not in (None, "") and math.isfinite(float(r[key]))]


def summary(run: Path) -> dict[str, float] | None:
    """Final and peak test return, final q_mean, mean rho_d and rho_pi of a finished run (None if unfinished)."""
    if not (run / "eval.json").is_file():
        return None
    with (run / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    ret = _column(rows, "AverageReturn_all_test_tasks")
    final = json.loads((run / "eval.json").read_text())["summary"]["AverageReturn_all_test_tasks"]
    q = _column(rows, "train/q_mean")
    rho_d, rho_pi = _column(rows, "relabel/rho_d_mean"), _column(rows, "relabel/rho_pi_mean")
    return {
        "final": float(final),
        "peak": max([*ret, final]),
        "q_mean": q[-1] if q else math.nan,
        "rho_d": sum(rho_d) / len(rho_d) if rho_d else math.nan,
        "rho_pi": sum(rho_pi) / len(rho_pi) if rho_pi else math.nan,
    }


def table(runs: Path, names: list[str], seeds: list[int]) -> list[str]:
    lines = [
        "| variant | runs | final test return (per seed) | peak | final `q_mean` | mean `rho_d` | mean `rho_pi` |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    for name in names:
        got = [s for s in (summary(run_dir(runs, name, seed)) for seed in seeds) if s is not None]
        if not got:
            lines.append(f"| {VARIANTS[name][2]} | 0 | not run | | | | |")
            continue

        def mean(k: str, got: list[dict[str, float]] = got) -> float:
            return sum(g[k] for g in got) / len(got)

        per_seed = " / ".join(f"{g['final']:.1f}" for g in got)
        lines.append(
            f"| {VARIANTS[name][2]} | {len(got)} | {mean('final'):.1f} ({per_seed}) | {mean('peak'):.1f} | "
            f"{mean('q_mean'):.1f} | {mean('rho_d'):.2f} | {mean('rho_pi'):.2f} |".replace("nan", "–")
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--family", default="hopper-params", help="the task family every run trains on")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="an override for every run (repeatable)"
    )
    p.add_argument("--runs", type=Path, default=Path("runs/drat/probe-hopper"))
    p.add_argument("--table-only", action="store_true", help="print the table of the runs that exist, train none")
    args = p.parse_args(argv)
    if args.iters < 1 or args.workers < 1:
        p.error("--iters and --workers must be >= 1")
    bad = [kv for kv in args.set if "=" not in kv or not kv.split("=", 1)[0]]
    if bad:
        p.error(f"--set takes KEY=VALUE, got {bad}")
    failed = []
    if not args.table_only:
        jobs = [(n, s) for n in args.variants for s in args.seeds]
        with ThreadPoolExecutor(args.workers) as pool:
            codes = list(
                pool.map(lambda j: train(args.runs, j[0], j[1], args.iters, args.family, tuple(args.set)), jobs)
            )
        failed = [f"{n}-s{s}" for (n, s), rc in zip(jobs, codes, strict=True) if rc != 0]
    print("\n".join(table(args.runs, args.variants, args.seeds)))
    if failed:
        print(f"failed runs (logs in {args.runs}): {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
