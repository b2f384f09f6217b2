#!/usr/bin/env bash
# docs/results/evidence-drat-hopper.md: PEARL and DRaT on Hopper-Params at the fast preset's 60 iterations, 5 seeds
# each (10 runs; PEARL about 7 min a run, DRaT about 18, on one core: about an hour with WORKERS=2), then each run's
# summary into docs/results/evidence-drat-hopper/data/ (re-evaluated with 10 adaptation runs per test task) and the
# page regenerated from it. Rerunning resumes: finished runs are skipped.
#   WORKERS=2 scripts/evidence_drat_hopper.sh
set -euo pipefail
cd "$(dirname "$0")/.."
WORKERS=${WORKERS:-2}
/usr/bin/time -f "sweep: %e s wall" .venv/bin/metarelabel sweep examples/sweeps/evidence/drat_hopper.toml --workers "$WORKERS"
/usr/bin/time -f "collect and render: %e s wall" \
  .venv/bin/python scripts/evidence.py collect docs/results/evidence-drat-hopper
