#!/usr/bin/env bash
# docs/results/evidence-htr-point-robot.md: PEARL-sparse, the paper's oracle, HTR-SER and HTR-EC on the far-goal
# sparse point robot at the fast budget, 5 seeds each (20 runs, about 12-20 min on 2 cores with WORKERS=2), then
# each run's summary into docs/results/evidence-htr-point-robot/data/ (re-evaluated with 10 adaptation runs per test
# task) and the page regenerated from that data. Rerunning resumes: finished runs are skipped.
#   WORKERS=2 scripts/evidence_htr_point_robot.sh [main] [probe]
# Parts: main   the evidence page (the 20 runs above)
#        probe  docs/results/evidence-htr-oracle-budget.md: the oracle at 160 iterations, 5 seeds (about 15 min with
#               WORKERS=2), judged by the convergence rule beside the main page's oracle (needs main)
set -euo pipefail
cd "$(dirname "$0")/.."
WORKERS=${WORKERS:-2}
PARTS=("$@")
[ ${#PARTS[@]} -gt 0 ] || PARTS=(main)
sweep() {
  for spec in "$@"; do
    /usr/bin/time -f "$spec: %e s wall" .venv/bin/metarelabel sweep "examples/sweeps/evidence/$spec.toml" \
      --workers "$WORKERS"
  done
}
for part in "${PARTS[@]}"; do
  case "$part" in
  main)
    sweep htr_point_robot_htr htr_point_robot_pearl_sparse htr_point_robot_oracle
    /usr/bin/time -f "collect and render: %e s wall" \
      .venv/bin/python scripts/evidence.py collect docs/results/evidence-htr-point-robot
    ;;
  probe)
    sweep htr_point_robot_oracle_160
    .venv/bin/python scripts/evidence.py collect docs/results/evidence-htr-oracle-budget
    ;;
  *) echo "unknown part $part (main, probe)" >&2; exit 2 ;;
  esac
done
