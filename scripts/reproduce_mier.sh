#!/usr/bin/env bash
# Regenerates docs/results/mier.md: MIER vs PEARL on cheetah-vel (in distribution), and extrapolation on the
# cheetah-vel OOD split (train velocities U(0, 1), test 0.5 ... 2.5) and cheetah-negated-joints: MIER, MIER without
# cross-task relabeling, and PEARL adapted on the same test-task data; SEEDS seeds each.
# The budget is set by the environment (defaults: the CPU-sized `fast` preset's length, about 10 h on 2 cores):
#   ITERS (meta-training iterations), STEPS (gradient steps per iteration), SEEDS, TEST_TASKS (test tasks
#   extrapolated), EPOCHS and SAC_STEPS (extrapolation epochs and SAC steps per epoch); RUNS and OUT move the
#   run directories and the results; SETTINGS picks among cheetah-vel, cheetah-vel-ood, cheetah-negated-joints.
# Rerunning resumes: finished runs are skipped, interrupted ones continue from their checkpoints.
set -euo pipefail
cd "$(dirname "$0")/.."
ITERS=${ITERS:-80}
STEPS=${STEPS:-750}
SEEDS=${SEEDS:-"0 1"}
TEST_TASKS=${TEST_TASKS:-5}
EPOCHS=${EPOCHS:-10}
SAC_STEPS=${SAC_STEPS:-1000}
SETTINGS=${SETTINGS:-"cheetah-vel cheetah-vel-ood cheetah-negated-joints"}
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
PY=.venv/bin/python
R=${RUNS:-runs/mier-repro}
OUT=${OUT:-docs/results/mier}
mkdir -p "$OUT"

train() {  # train FAMILY ALGO NAME SEED [overrides...]
  local family=$1 algo=$2 name=$3 seed=$4
  shift 4
  local dir=$R/$name/$algo/s$seed
  if [ -f "$dir/eval.json" ]; then return; fi
  local mode=(--run-dir "$dir")
  if [ -f "$dir/checkpoints/last.pt" ]; then mode=(--resume "$dir"); fi
  if [ "${mode[0]}" = "--resume" ]; then
    $PY -m metarelabel.cli train --resume "$dir" --quiet
  else
    $PY -m metarelabel.cli train --family "$family" --algo "$algo" --preset fast --seed "$seed" "${mode[@]}" --overwrite --quiet \
      collect.num_iterations="$ITERS" collect.num_train_steps_per_itr="$STEPS" progress_bar=false "$@"
  fi
}

extrapolate() {  # extrapolate NAME SEED MIER_RELABEL [extra args...]
  local name=$1 seed=$2 relabel=$3
  shift 3
  local common=(--n-test-tasks "$TEST_TASKS" --epochs "$EPOCHS" --sac-steps-per-epoch "$SAC_STEPS" --seed "$seed")
  [ -f "$R/$name/mier/s$seed/extrapolation_$relabel.json" ] ||
    $PY -m metarelabel.extrapolate "$R/$name/mier/s$seed" "${common[@]}" --relabel "$relabel" "$@"
  [ -f "$R/$name/mier/s$seed/extrapolation_none.json" ] ||
    $PY -m metarelabel.extrapolate "$R/$name/mier/s$seed" "${common[@]}" --relabel none "$@"
  [ -f "$R/$name/pearl/s$seed/extrapolation_baseline.json" ] ||
    $PY -m metarelabel.extrapolate "$R/$name/pearl/s$seed" "${common[@]}"
}

want() { [[ " $SETTINGS " == *" $1 "* ]]; }
for seed in $SEEDS; do
  for algo in mier pearl; do
    if want cheetah-vel; then train cheetah-vel "$algo" cheetah-vel "$seed"; fi
    if want cheetah-vel-ood; then train cheetah-vel "$algo" cheetah-vel-ood "$seed" 'env.params={"split": "mier"}'; fi
    if want cheetah-negated-joints; then train cheetah-negated-joints "$algo" cheetah-negated-joints "$seed"; fi
  done
  # the reference's extrapolation configs (env config over exp config): cheetah-vel OOD is reward-only, so
  # mier-extrapolate-sep-models.json (2 context steps, 100 model steps) with cheetah-vel-{medium,hard}.json's
  # off-policy relabeling; negated joints change the dynamics, so mier-extrapolate.json (10 context steps) with
  # cheetah-negated-joints.json's 0 model steps. One difference is kept: 400 adaptation steps (2 trajectories, as
  # the paper's cheetah-vel OOD experiment) where the released cheetah-vel configs collect 200.
  if want cheetah-vel-ood; then extrapolate cheetah-vel-ood "$seed" off_policy --context-steps 2; fi
  if want cheetah-negated-joints; then extrapolate cheetah-negated-joints "$seed" model --model-steps 0; fi
done

$PY scripts/mier_results.py "$R" "$OUT"
