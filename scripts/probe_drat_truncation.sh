#!/usr/bin/env bash
# The measurement behind drat-trunc (docs/drat.md, "truncating rho_pi"): PEARL, DRaT with the paper's untruncated
# policy ratio (drat, the default: the numerical clamp only) and DRaT truncated at 1 (drat-trunc), on
# point-robot-params dense-fast, 5 iterations x 150 gradient steps, 10 test tasks, seeds 0-2. Prints the final test
# return of each run (about 15 min on 2 quiet cores).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
OPTS=(--family point-robot-params --preset dense-fast --quiet --overwrite)
OVERRIDES=(collect.num_iterations=5 collect.num_train_steps_per_itr=150 eval.every=100 eval.num_evals=1
  env.n_test_tasks=10 tensorboard=false progress_bar=false device=cpu)
for seed in 0 1 2; do
  for algo in pearl drat drat-trunc; do
    dir=runs/drat/probe-truncation/$algo/s$seed
    nice .venv/bin/metarelabel train "${OPTS[@]}" --algo "$algo" --run-dir "$dir" seed=$seed "${OVERRIDES[@]}"
    .venv/bin/python -c "import json,sys; e=json.load(open(sys.argv[1]))['summary']; print(sys.argv[2], round(e['AverageReturn_all_test_tasks'], 3))" \
      "$dir/eval.json" "$dir"
  done
done
