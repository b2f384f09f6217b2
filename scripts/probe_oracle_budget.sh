#!/usr/bin/env bash
# Issue-12 budget probe: does the paper's oracle (PEARL, dense critic, sparse context and evaluation) plateau on the
# far-goal point robot, and where? One long run of the oracle and of HTR-EC (K = 0.3, the main job's method) side by
# side, evaluated every 10 iterations, then both re-evaluated with 10 adaptation runs per test task.
#   scripts/probe_oracle_budget.sh [ITERATIONS=160] [SEED=0]      (160 iterations: about 10 min on 2 cores)
# Writes docs/results/htr-point-robot/budget-probe/{curve.md,reeval10.md}.
set -euo pipefail
cd "$(dirname "$0")/.."
N=${1:-160}
SEED=${2:-0}
MR=.venv/bin/metarelabel
R=runs/htr-point-robot/budget-probe
OUT=docs/results/htr-point-robot/budget-probe
mkdir -p "$OUT"
COMMON=(--family point-robot-far --preset fast --seed "$SEED" --quiet "collect.num_iterations=$N" eval.every=10
  checkpoint_every=20 tensorboard=false)
$MR train --algo pearl "${COMMON[@]}" reward.rl=dense --run-dir "$R/oracle/s$SEED" --overwrite &
$MR train --algo htr-ec "${COMMON[@]}" relabel.k=0.3 --run-dir "$R/htr-ec/s$SEED" --overwrite &
wait
.venv/bin/python - "$R" "$SEED" > "$OUT/curve.md" <<'PY'
import sys
from pathlib import Path

import numpy as np

from metarelabel.logger import read_progress

root, seed = Path(sys.argv[1]), sys.argv[2]
cols = {name: read_progress(root / name / f"s{seed}" / "progress.csv") for name in ("oracle", "htr-ec")}
print(f"Test tasks (100), one adaptation run each, seed {seed}: return of the last trajectory / success last / any\n")
print("| iteration | env steps | oracle return | oracle success last | oracle success any | HTR-EC return "
      "| HTR-EC success last | HTR-EC success any |")
print("|---|---|---|---|---|---|---|---|")
o, h = cols["oracle"], cols["htr-ec"]
for i in np.flatnonzero(np.isfinite(o["AverageReturn_all_test_tasks"])):
    row = [int(o["Iteration"][i]), int(o["Number of env steps total"][i])]
    for c in (o, h):
        row += [f"{c['AverageReturn_all_test_tasks'][i]:.3f}", f"{c['eval_test/success_last'][i]:.0%}",
                f"{c['eval_test/success_any'][i]:.0%}"]
    print("| " + " | ".join(map(str, row)) + " |")
PY
.venv/bin/python scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/reeval10.md" \
  -g "PEARL-dense (oracle: sparse context), $N it" "$R/oracle" -g "HTR-EC, K = 0.3, $N it" "$R/htr-ec"
cat "$OUT/curve.md" "$OUT/reeval10.md"
