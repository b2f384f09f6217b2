#!/usr/bin/env bash
# Regenerates docs/results/htr-point-robot.md's numbers and figures (about 65 min on 2 cores).
# Rerunning resumes: finished runs are skipped, interrupted ones continue from their checkpoints.
set -euo pipefail
cd "$(dirname "$0")/.."
MR=.venv/bin/metarelabel
OUT=docs/results/htr-point-robot
mkdir -p "$OUT"
for spec in htr_point_robot htr_point_robot_oracle htr_point_robot_oracle_dense_context htr_point_robot_k \
  htr_point_robot_k02 htr_point_robot_variants htr_point_robot_k03 htr_point_robot_k_ec; do
  /usr/bin/time -f "$spec: %e s wall" $MR sweep "examples/sweeps/$spec.toml" --workers 2
done
# final test return/success table and learning curves: PEARL-sparse, oracle (HTR's: dense critic, sparse context
# and evaluation), the privileged dense-context variant, HTR-SER, HTR-EC
R=runs/htr-point-robot
$MR report $R/main $R/oracle $R/oracle-dense-context -o "$OUT/main" --group-by algo,reward.rl,reward.context
$MR report $R/main $R/oracle $R/oracle-dense-context $R/k02 -o "$OUT/with-k02" \
  --group-by algo,relabel.k,reward.rl,reward.context
# the main table: every group re-evaluated with 10 adaptation runs per test task (the runs' own final
# evaluation has 1 per task), mean and bootstrap CI of last-trajectory and any-trajectory success
.venv/bin/python scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/reeval10.md" \
  -g "PEARL-sparse" $R/main/pearl -g "PEARL-dense (oracle: sparse context)" $R/oracle/pearl \
  -g "PEARL-dense, dense context (privileged)" $R/oracle-dense-context/pearl \
  -g "HTR-SER, K = 0.8" $R/main/htr-ser -g "HTR-SER, K = 0.3" $R/k03/htr-ser -g "HTR-SER, K = 0.2" $R/k02/htr-ser \
  -g "HTR-EC, K = 0.8" $R/main/htr-ec -g "HTR-EC, K = 0.3" $R/k03/htr-ec -g "HTR-EC, K = 0.2" $R/k02/htr-ec
# goal-conditioned competence and the spread of the prior's behaviour, seed 0 of each method
.venv/bin/python scripts/probe_goal_reaching.py $R/oracle/pearl/s0 $R/main/pearl/s0 $R/main/htr-ser/s0 \
  $R/main/htr-ec/s0 $R/k03/htr-ec/s0 > "$OUT/probe.json"
# §4.4 variants: K annealing x only-unrewarded
$MR report runs/htr-point-robot/variants -o "$OUT/variants" --group-by relabel.k_anneal_iterations,relabel.only_unrewarded
# K sweep
$MR report runs/htr-point-robot/k-sweep -o "$OUT/k-sweep" --group-by relabel.k
$MR report runs/htr-point-robot/k-sweep-ec -o "$OUT/k-sweep-ec" --group-by relabel.k
E=runs/htr-point-robot/k-sweep-ec/htr-ec
.venv/bin/python scripts/reevaluate_runs.py --num-evals 10 -o "$OUT/k-sweep-ec/reeval10.md" \
  -g "K = 0.1" "$E/k=0.1" -g "K = 0.3" "$E/k=0.3" -g "K = 0.5" "$E/k=0.5" -g "K = 0.8" "$E/k=0.8" -g "K = 1.0" "$E/k=1.0"
# exploration: 300 pre-adaptation trajectories with z from the prior (paper Fig. 6), seed 0 of each method
.venv/bin/python - <<'PY'
from pathlib import Path
from metarelabel.exploration import plot_exploration
root = Path("runs/htr-point-robot")
plot_exploration(
    {
        "PEARL dense (oracle: sparse context)": root / "oracle/pearl/s0",
        "PEARL sparse": root / "main/pearl/s0",
        "HTR-SER": root / "main/htr-ser/s0",
        "HTR-EC": root / "main/htr-ec/s0",
        "HTR-EC, K = 0.3": root / "k03/htr-ec/s0",
    },
    Path("docs/results/htr-point-robot/exploration.png"),
)
PY
