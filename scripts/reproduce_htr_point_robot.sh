#!/usr/bin/env bash
# Regenerates docs/results/htr-point-robot.md's tables and figures.
#   scripts/reproduce_htr_point_robot.sh [PART ...]        (default: main)
#   WORKERS=2 scripts/reproduce_htr_point_robot.sh main dense-context figures
# Parts:
#   main           the main table: PEARL-sparse, the paper's oracle (dense critic, sparse context and evaluation),
#                  HTR-SER and HTR-EC at K = 0.3, 3 seeds each (12 runs, about 50 min on one core), their report
#                  and learning curves (OUT/main) and the re-evaluation with 10 adaptation runs per test task
#                  (OUT/reeval10.md)
#   dense-context  the privileged dense-context oracle (adapts on the dense reward), 3 seeds, re-evaluated
#                  (OUT/dense-context/reeval10.md); an extra, not the paper's baseline
#   figures        goal-reaching probe (OUT/probe.json) and exploration figure (OUT/exploration.png), seed 0 of
#                  each method of the main table (needs main)
#   oracle-probe   budget probe: the paper's oracle with oyster's sparse-point-robot data protocol on the fast
#                  networks, 60 iterations, seed 0 (about 20-30 min on one core); its curve (OUT/oracle-probe/curve.md)
#                  and re-evaluation (OUT/oracle-probe/reeval10.md)
#   oracle-probe-90  the same for 90 iterations with the compiled fused step (about 25-30 min; OUT/oracle-probe-90/)
#   future         the overshoot test: HTR-SER, K = 0.3, hindsight states from anywhere in the episode, seed 0,
#                  re-evaluated and probed against seed 0 of the main table's HTR-SER (OUT/future/)
#   k-sweep k02 variants k-sweep-ec k08
#                  the K sweeps, K = 0.2, the paper's §4.4 remedies and K = 0.8 (both HTR variants); the page reports
#                  these only as measured with the earlier code and task counts (see there)
# WORKERS (default 1) runs of a sweep run in parallel, one torch thread each. Rerunning resumes: finished runs are
# skipped, interrupted ones continue from their checkpoints.
set -euo pipefail
cd "$(dirname "$0")/.."
MR=.venv/bin/metarelabel
PY=.venv/bin/python
OUT=docs/results/htr-point-robot
R=runs/htr-point-robot
WORKERS=${WORKERS:-1}
PARTS=("$@")
[ ${#PARTS[@]} -gt 0 ] || PARTS=(main)
mkdir -p "$OUT"

sweep() {  # sweep SPEC...: run each spec, printing its wall time
  for spec in "$@"; do
    /usr/bin/time -f "$spec: %e s wall" $MR sweep "examples/sweeps/$spec.toml" --workers "$WORKERS"
  done
}

curve() {  # curve RUN: the run's own evaluations as a markdown table (its progress.csv)
  $PY - "$1" <<'PY'
import sys
from pathlib import Path

import numpy as np

from metarelabel.logger import read_progress

c = read_progress(Path(sys.argv[1]) / "progress.csv")
print("Seed 0, 100 test tasks, one adaptation run each (the run's own evaluations): last trajectory's sparse return,")
print("success of the last trajectory and of any trajectory; wall time since the start.\n")
print("| iteration | env steps | gradient steps | test return (last) | success (last) | success (any) | wall (min) |")
print("|---:|---:|---:|---:|---:|---:|---:|")
for i in np.flatnonzero(np.isfinite(c["AverageReturn_all_test_tasks"])):
    print(f"| {int(c['Iteration'][i])} | {int(c['Number of env steps total'][i])} "
          f"| {int(c['Number of train steps total'][i])} | {c['AverageReturn_all_test_tasks'][i]:.3f} "
          f"| {c['eval_test/success_last'][i]:.0%} | {c['eval_test/success_any'][i]:.0%} "
          f"| {c['time/total_s'][i] / 60:.1f} |")
PY
}

for part in "${PARTS[@]}"; do
  case "$part" in
  main)
    sweep htr_point_robot_pearl_sparse htr_point_robot_oracle htr_point_robot_k03
    # report needs every strategy-specific key named when it groups runs of different strategies
    G=algo,reward.rl,relabel,relabel.k,relabel.ec_buffer_size,relabel.ec_cell_size,relabel.ec_exploration_ratio
    G=$G,relabel.ec_max_cells,relabel.hindsight_state,relabel.k_anneal_iterations,relabel.only_unrewarded
    $MR report $R/main/pearl $R/oracle $R/k03 -o "$OUT/main" --group-by $G
    /usr/bin/time -f "re-evaluation of the main table: %e s wall" \
      $PY scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/reeval10.md" \
      -g "PEARL-sparse" $R/main/pearl -g "oracle: PEARL, dense critic, sparse context and evaluation" $R/oracle/pearl \
      -g "HTR-SER, K = 0.3" $R/k03/htr-ser -g "HTR-EC, K = 0.3" $R/k03/htr-ec
    ;;
  dense-context)
    sweep htr_point_robot_oracle_dense_context
    mkdir -p "$OUT/dense-context"
    $PY scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/dense-context/reeval10.md" \
      -g "privileged oracle: PEARL, dense critic and dense context, sparse evaluation" $R/oracle-dense-context/pearl
    ;;
  figures)
    # goal-conditioned competence and the spread of the prior's behaviour, seed 0 of each method
    $PY scripts/probe_goal_reaching.py $R/oracle/pearl/s0 $R/main/pearl/s0 $R/k03/htr-ser/s0 $R/k03/htr-ec/s0 \
      > "$OUT/probe.json"
    # exploration: 300 pre-adaptation trajectories with z from the prior (paper Fig. 6)
    $PY - <<'PY'
from pathlib import Path
from metarelabel.exploration import plot_exploration
root = Path("runs/htr-point-robot")
plot_exploration(
    {
        "oracle (sparse context)": root / "oracle/pearl/s0",
        "PEARL sparse": root / "main/pearl/s0",
        "HTR-SER, K = 0.3": root / "k03/htr-ser/s0",
        "HTR-EC, K = 0.3": root / "k03/htr-ec/s0",
    },
    Path("docs/results/htr-point-robot/exploration.png"),
)
PY
    ;;
  oracle-probe)
    sweep htr_point_robot_oracle_probe
    mkdir -p "$OUT/oracle-probe"
    curve $R/oracle-probe/pearl/s0 > "$OUT/oracle-probe/curve.md"
    $PY scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/oracle-probe/reeval10.md" \
      -g "oracle, sparse-point-robot data protocol, 60 iterations" $R/oracle-probe/pearl
    ;;
  oracle-probe-90)
    sweep htr_point_robot_oracle_probe90
    mkdir -p "$OUT/oracle-probe-90"
    curve $R/oracle-probe-90/pearl/s0 > "$OUT/oracle-probe-90/curve.md"
    $PY scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/oracle-probe-90/reeval10.md" \
      -g "oracle, sparse-point-robot data protocol, 90 iterations" $R/oracle-probe-90/pearl
    ;;
  future)
    sweep htr_point_robot_future
    mkdir -p "$OUT/future"
    $PY scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/future/reeval10.md" \
      -g "HTR-SER, K = 0.3, final hindsight state" $R/k03/htr-ser/s0 \
      -g "HTR-SER, K = 0.3, hindsight state from anywhere in the episode" $R/future/htr-ser/s0
    $PY scripts/probe_goal_reaching.py $R/k03/htr-ser/s0 $R/future/htr-ser/s0 > "$OUT/future/probe.json"
    ;;
  k-sweep)
    sweep htr_point_robot_k
    $MR report $R/k-sweep -o "$OUT/k-sweep" --group-by relabel.k
    ;;
  k-sweep-ec)
    sweep htr_point_robot_k_ec
    $MR report $R/k-sweep-ec -o "$OUT/k-sweep-ec" --group-by relabel.k
    E=$R/k-sweep-ec/htr-ec
    $PY scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/k-sweep-ec/reeval10.md" \
      -g "K = 0.1" "$E/k=0.1" -g "K = 0.3" "$E/k=0.3" -g "K = 0.5" "$E/k=0.5" -g "K = 0.8" "$E/k=0.8" \
      -g "K = 1.0" "$E/k=1.0"
    ;;
  k02)
    sweep htr_point_robot_k02
    $MR report $R/k02 -o "$OUT/with-k02" --group-by algo,relabel.k
    ;;
  k08)
    sweep htr_point_robot
    $PY scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/k08-reeval10.md" \
      -g "HTR-SER, K = 0.8" $R/main/htr-ser -g "HTR-EC, K = 0.8" $R/main/htr-ec
    ;;
  variants)
    sweep htr_point_robot_variants
    $MR report $R/variants -o "$OUT/variants" --group-by relabel.k_anneal_iterations,relabel.only_unrewarded
    ;;
  *)
    echo "unknown part: $part (main, dense-context, figures, oracle-probe, future, k-sweep, k-sweep-ec, k02, k08, variants)" >&2
    exit 2
    ;;
  esac
done
