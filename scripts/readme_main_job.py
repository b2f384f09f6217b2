"""The README's main job and what it prints, from one command.

    .venv/bin/python scripts/readme_main_job.py run      # run `metarelabel train` (no arguments), commit its output
    .venv/bin/python scripts/readme_main_job.py readme   # rewrite the README's block from the committed output

``run`` trains the main job exactly as the README's first command does (only ``--run-dir`` is given, so that the
run lands in ``runs/readme-main-job``), timing it, and keeps under ``docs/results/main-job/``: ``stdout.txt`` (what
it printed), ``eval.json`` (its final evaluation), ``progress.csv`` (the iteration and train-goal columns) and
``run.json`` (the wall time, the machine, and the run re-evaluated with 10 adaptation runs per test task). It then
rewrites the README's block between ``<!-- main-job:begin -->`` and ``<!-- main-job:end -->`` from those files.
``tests/test_readme_main_job.py`` fails when the README's block, the printed table and the committed evaluation
disagree.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "main-job"
RUN = ROOT / "runs" / "readme-main-job"
README = ROOT / "README.md"
BEGIN, END = "<!-- main-job:begin -->", "<!-- main-job:end -->"
PLACEHOLDER = "runs/point-robot-far/htr-ec/<timestamp>_s0"
"""Where the main job writes without ``--run-dir``; the committed output shows this instead of RUN."""
FOUND = "collect/train_tasks_found"


def printed_output() -> str:
    """The committed stdout with the run directory shown as the default one."""
    text = (OUT / "stdout.txt").read_text(encoding="utf-8")
    return text.replace(str(RUN.relative_to(ROOT)), PLACEHOLDER).strip("\n")


def table_from_data() -> str:
    """The final lines ``train`` prints, rebuilt from the committed ``eval.json`` and ``progress.csv``."""
    from metarelabel.evaluate import AdaptationResult
    from metarelabel.logger import read_progress
    from metarelabel.train import format_eval_table

    ev = json.loads((OUT / "eval.json").read_text())
    results = {}
    for name, returns in ev["returns"].items():  # the table reads the first trajectory, which every run plays
        fewest = min(sum(v is not None for v in run) for task in returns for run in task)
        results[name] = AdaptationResult.from_json(returns, ev["success"][name], fewest)
    found = read_progress(OUT / "progress.csv")[FOUND][-1]
    return "\n".join(
        [
            f"Train tasks whose success region a collected episode entered during meta-training: {found:.0%}",
            f"Final evaluation ({ev['protocol']['eval_reward']} return, {PLACEHOLDER}):",
            format_eval_table(results),
        ]
    )


def block() -> str:
    """The README's block, from the committed output alone."""
    info = json.loads((OUT / "run.json").read_text())
    wall = info["wall_s"]
    r = info["reeval10"]
    return "\n".join(
        [
            BEGIN,
            f"What to expect from the main job (seed 0; {wall // 60:.0f} min {wall % 60:.0f} s on a "
            f"{info['cores']}-core {info['cpu']}, torch {info['torch']}; `scripts/readme_main_job.py run` reruns it "
            "and rewrites this block):",
            "",
            "```",
            printed_output(),
            "```",
            "",
            "The final evaluation plays one adaptation run per test task, so it is noisy. Re-evaluated with 10 runs "
            "per task",
            f"(`metarelabel eval RUN --num-evals 10`), the same run succeeds in {r['success_last']:.1%} of runs on the "
            f"last trajectory and in {r['success_any']:.1%}",
            f"on some trajectory (test return {r['return_last']:.3f}).",
            END,
        ]
    )


def replace_block(readme: str, new: str) -> str:
    pattern = re.compile(re.escape(BEGIN) + r".*?" + re.escape(END), re.S)
    if len(pattern.findall(readme)) != 1:
        raise SystemExit(f"{README}: expected one block between {BEGIN} and {END}")
    return pattern.sub(lambda _: new, readme)


def readme_block(readme: str) -> str:
    m = re.search(re.escape(BEGIN) + r".*?" + re.escape(END), readme, re.S)
    if m is None:
        raise SystemExit(f"{README}: no block between {BEGIN} and {END}")
    return m.group(0)


def run() -> None:
    from metarelabel.api import load_run
    from metarelabel.evaluate import summarize
    from metarelabel.experiments.bench import machine
    from metarelabel.io import atomic_write_json, atomic_write_text
    from metarelabel.logger import read_progress

    shutil.rmtree(RUN, ignore_errors=True)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [str(ROOT / ".venv" / "bin" / "metarelabel"), "train", "--run-dir", str(RUN.relative_to(ROOT))],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        check=True,
    )
    wall = time.perf_counter() - t0
    OUT.mkdir(parents=True, exist_ok=True)
    atomic_write_text(OUT / "stdout.txt", proc.stdout)
    shutil.copyfile(RUN / "eval.json", OUT / "eval.json")
    prog = read_progress(RUN / "progress.csv")
    pairs = zip(prog["Iteration"], prog[FOUND], strict=True)
    rows = ["Iteration," + FOUND] + [f"{int(i)},{float(f)!r}" for i, f in pairs]
    atomic_write_text(OUT / "progress.csv", "\n".join(rows) + "\n")
    s = summarize(load_run(RUN).evaluate(num_evals=10))
    m = machine()
    atomic_write_json(
        OUT / "run.json",
        {
            "wall_s": round(wall, 1),
            "cores": len(os.sched_getaffinity(0)),
            "cpu": m["cpu_capabilities"].get("model", m["cpu"]),
            "torch": m["torch"],
            "reeval10": {
                "success_last": s["eval_test/success_last"],
                "success_any": s["eval_test/success_any"],
                "return_last": s["AverageReturn_all_test_tasks"],
            },
        },
    )
    print(proc.stdout)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cmd", choices=("run", "readme"))
    args = ap.parse_args(argv)
    if args.cmd == "run":
        run()
    README.write_text(replace_block(README.read_text(encoding="utf-8"), block()), encoding="utf-8")
    print(f"rewrote the main-job block of {README.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
