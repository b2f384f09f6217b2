#!/usr/bin/env bash
# Issue-12 follow-up to probe_oracle_budget.sh: two variants of the paper's oracle (PEARL, dense critic, sparse
# context and evaluation) on the far-goal point robot, fast preset, 160 iterations, seed 0, run side by side:
#   lr3e-4: the paper's learning rate 3e-4 instead of the fast preset's 1e-3
#   kl0.1:  kl_lambda 0.1 (PEARL's default) instead of sparse-point-robot's 1.0
# About 11 min on 2 cores. Writes docs/results/htr-point-robot/budget-probe/oracle-variants.md.
set -euo pipefail
cd "$(dirname "$0")/.."
N=${1:-160}
MR=.venv/bin/metarelabel
R=runs/htr-point-robot/budget-probe
OUT=docs/results/htr-point-robot/budget-probe
mkdir -p "$OUT"
COMMON=(--family point-robot-far --preset fast --seed 0 --quiet --algo pearl "collect.num_iterations=$N" eval.every=10
  checkpoint_every=20 tensorboard=false reward.rl=dense)
$MR train "${COMMON[@]}" agent.policy_lr=3e-4 agent.qf_lr=3e-4 agent.vf_lr=3e-4 agent.context_lr=3e-4 \
  --run-dir "$R/oracle-lr3e-4/s0" --overwrite &
$MR train "${COMMON[@]}" agent.kl_lambda=0.1 --run-dir "$R/oracle-kl0.1/s0" --overwrite &
wait
.venv/bin/python scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/oracle-variants.md" \
  -g "oracle, lr 3e-4, $N it" "$R/oracle-lr3e-4" -g "oracle, kl_lambda 0.1, $N it" "$R/oracle-kl0.1"
.venv/bin/python - "$R" >> "$OUT/oracle-variants.md" <<'PY'
import sys
from pathlib import Path

import numpy as np

from metarelabel.logger import read_progress

root = Path(sys.argv[1])
print("\nTest return of the last trajectory (one adaptation run per test task) every 20 iterations:\n")
print("| variant | " + " | ".join(f"it {i}" for i in range(0, 160, 20)) + " | last |")
print("|---|" + "---|" * 9)
for name in ("oracle", "oracle-lr3e-4", "oracle-kl0.1"):
    c = read_progress(root / name / "s0" / "progress.csv")
    ret, it = c["AverageReturn_all_test_tasks"], c["Iteration"]
    cells = [f"{ret[it == i][0]:.3f}" if (it == i).any() else "" for i in range(0, 160, 20)]
    print(f"| {name} | " + " | ".join(cells) + f" | {ret[np.isfinite(ret)][-1]:.3f} |")
PY
cat "$OUT/oracle-variants.md"
