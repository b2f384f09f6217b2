#!/usr/bin/env bash
# Seeds as a batch dimension, statistically: S runs trained together (train --seeds, gradient steps batched)
# against the same S seeds trained one by one, on the dense point robot (fast preset), then
# docs/results/seed-batch.md. Usage: scripts/seed_batch_check.sh [ITERATIONS] [SEEDS]   (default 20, 0-2)
set -euo pipefail
cd "$(dirname "$0")/.."
ITERS=${1:-20}
SEEDS=${2:-0-2}
ROOT=${SEED_BATCH_ROOT:-runs/seed-batch-check-it$ITERS}
MR=${MR:-.venv/bin/metarelabel}
COMMON=(--family point-robot --quiet "collect.num_iterations=$ITERS" num_threads=1)
# each group's wall time is written into its done marker (a rerun reuses finished groups and their times)
if [ ! -f "$ROOT/batched/done" ]; then
  start=$(date +%s)
  "$MR" train "${COMMON[@]}" --seeds "$SEEDS" --run-dir "$ROOT/batched" --overwrite
  echo $(( $(date +%s) - start )) > "$ROOT/batched/done"
fi
if [ ! -f "$ROOT/separate/done" ]; then
  start=$(date +%s)
  "$MR" train "${COMMON[@]}" --seeds "$SEEDS" --sequential --run-dir "$ROOT/separate" --overwrite
  echo $(( $(date +%s) - start )) > "$ROOT/separate/done"
fi
batched_s=$(cat "$ROOT/batched/done")
separate_s=$(cat "$ROOT/separate/done")
.venv/bin/python scripts/seed_batch_results.py "$ROOT" "$ITERS" "$batched_s" "$separate_s" > docs/results/seed-batch.md
.venv/bin/metarelabel plot "$ROOT"/batched/s* -o docs/results/seed-batch/batched.png --title "batched seeds $SEEDS" >/dev/null
.venv/bin/metarelabel plot "$ROOT"/separate/s* -o docs/results/seed-batch/separate.png --title "separate seeds $SEEDS" >/dev/null
echo "wrote docs/results/seed-batch.md"
