#!/usr/bin/env bash
# Mutation testing of the numeric core with mutmut, one module at a time, each against its own fast test files.
#
#   scripts/mutation.sh                 # every module below
#   scripts/mutation.sh losses posterior  # only these (names of the MODULES table)
#   FUNCTIONS="act observe" scripts/mutation.sh pearl  # only the mutants of these functions of the module(s)
#
# Each module runs in a scratch folder .mutation/<name>/ (git-ignored by its own .gitignore) holding a copy of src/,
# tests/ and pyproject.toml plus a setup.cfg with mutmut's settings for that module, so that the repository itself
# is never touched. mutmut runs one mutant at a time (--max-children 1) under nice; results land in
# .mutation/<name>/results.txt (`mutmut results --all true` output) and a summary line per module on stdout.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PY:-$ROOT/.venv/bin/python}
MUTMUT=${MUTMUT:-$ROOT/.venv/bin/mutmut}

# name | file under src/metarelabel | test files (fast ones only: -m "not slow"); a test file's slow-but-unmarked
# tests are left out by naming the fast ones as file::test (seed_batch's trainer and sweep tests take 1-17 s each)
MODULES=(
  "losses|agents/losses.py|tests/test_oracle_losses.py tests/test_agent.py"
  "posterior|agents/posterior.py|tests/test_oracle_posterior.py tests/test_agent.py"
  "pearl|agents/pearl.py|tests/test_oracle_pearl.py tests/test_oracle_losses.py tests/test_agent.py"
  "networks|agents/networks.py|tests/test_agent.py tests/test_seed_batch.py::test_each_run_of_the_batched_step_is_its_plain_step tests/test_seed_batch.py::test_runs_do_not_leak_into_each_other tests/test_seed_batch.py::test_stacked_layers_apply_each_runs_weights_to_its_rows tests/test_seed_batch.py::test_the_agents_read_their_runs_current_weights tests/test_seed_batch.py::test_refuses_runs_that_cannot_share_a_step"
  "seed_batch|agents/seed_batch.py|tests/test_seed_batch.py::test_each_run_of_the_batched_step_is_its_plain_step tests/test_seed_batch.py::test_runs_do_not_leak_into_each_other tests/test_seed_batch.py::test_stacked_layers_apply_each_runs_weights_to_its_rows tests/test_seed_batch.py::test_the_agents_read_their_runs_current_weights tests/test_seed_batch.py::test_refuses_runs_that_cannot_share_a_step tests/test_seed_batch.py::test_import_stacks_each_runs_own_optimizer_state tests/test_seed_batch.py::test_construction_checks_and_shared_precision tests/test_seed_batch.py::test_batched_bf16_step_is_each_runs_plain_bf16_step"
  "relabel_base|relabel/base.py|tests/test_oracle_relabel.py tests/test_relabel.py"
  "htr_ser|relabel/htr_ser.py|tests/test_oracle_relabel.py tests/test_relabel.py"
  "htr_ec|relabel/htr_ec.py|tests/test_oracle_relabel.py tests/test_relabel.py"
  "evaluate|evaluate.py|tests/test_oracle_eval_protocol.py tests/test_collection.py"
  "replay|data/replay.py|tests/test_oracle_replay.py tests/test_replay.py"
  "types|data/types.py|tests/test_types.py tests/test_oracle_replay.py tests/test_replay.py tests/test_agent.py"
  "collect|collect.py|tests/test_oracle_collection.py tests/test_collection.py"
  "validate|config/validate.py|tests/test_validate.py tests/test_presets.py tests/test_config_cli.py::test_overrides_are_typed tests/test_config_cli.py::test_bad_overrides_raise_clear_errors tests/test_config_cli.py::test_cli_bad_input_exits_2 tests/test_config_cli.py::test_config_round_trip_and_help"
  "sac_losses|agents/sac_losses.py|tests/test_mier.py"
  "drat|relabel/drat.py|tests/test_drat.py"
  "dynamics|models/dynamics.py|tests/test_drat.py"
  "hipi|relabel/hipi.py|tests/test_hfr.py"
  "hfr|relabel/hfr.py|tests/test_hfr.py"
  "random_task|relabel/random_task.py|tests/test_hfr.py"
  "mier_model|models/mier_model.py|tests/test_mier.py"
  "mier|agents/mier.py|tests/test_mier.py"
  "mql|agents/mql.py|tests/test_mql.py"
  "mql_history|relabel/mql_history.py|tests/test_mql.py"
  "base|agents/base.py|tests/test_agent.py tests/test_mql.py tests/test_mier.py tests/test_oracle_eval_protocol.py"
  "fused|agents/fused.py|tests/test_fused.py"
  "adam|agents/adam.py|tests/test_adam.py tests/test_fused.py"
  "precision|agents/precision.py|tests/test_precision.py"
  "model_relabel|models/model_relabel.py|tests/test_mier.py"
  "extrapolate|extrapolate.py|tests/test_extrapolate.py tests/test_mier.py::test_extrapolation_modes_and_the_same_data_baseline_run_from_the_cli tests/test_mier.py::test_extrapolation_settings_are_read_as_their_types_with_clear_errors"
  "identity|relabel/identity.py|tests/test_relabel.py tests/test_oracle_relabel.py"
)

# mutmut's settings for one module: what to mutate, which test files to run
write_setup_cfg() {
  local dir=$1 file=$2 tests=$3
  {
    echo "[mutmut]"
    echo "source_paths = src/"
    echo "only_mutate = src/metarelabel/$file"
    printf 'pytest_add_cli_args =\n    -q\n    -p\n    no:cacheprovider\n    -m\n    not slow\n'
    # the test files read the example configs (tests/test_presets.py: the sweep specs)
    printf 'also_copy =\n    examples/\n'
    echo "pytest_add_cli_args_test_selection ="
    for t in $tests; do echo "    $t"; done
    # a mutant's run is stopped after (its tests' clean time + 10 s) x 30 of wall time (the machine is shared);
    # MUTATION_TIMEOUT="MULTIPLIER CONSTANT" lowers it for modules whose mutants can loop forever
    read -r mult const <<<"${MUTATION_TIMEOUT:-30 10}"
    echo "timeout_multiplier = $mult"
    echo "timeout_constant = $const"
  } >"$dir/setup.cfg"
  cp "$dir/setup.cfg" "$dir/mutants/setup.cfg" 2>/dev/null || true
}

# --survivors NAME...: rerun the survivors (and untested or unchecked mutants) of an earlier run of these modules against the current tests
# (the tests are copied in again; mutmut re-collects which tests cover what for the changed test files)
if [[ "${1:-}" == "--survivors" ]]; then
  shift
  for name in "$@"; do
    dir=$ROOT/.mutation/$name
    [[ -f $dir/results.txt ]] || { echo "$name: no earlier run in $dir"; continue; }
    names=$(grep -E ': (survived|no tests|not checked)' "$dir/results.txt" | sed -E 's/: (survived|no tests|not checked)//')
    for row in "${MODULES[@]}"; do
      IFS='|' read -r n file tests <<<"$row"
      if [[ $n == "$name" ]]; then write_setup_cfg "$dir" "$file" "$tests"; fi
    done
    mutated=$(sed -n 's/^only_mutate = //p' "$dir/setup.cfg")
    for d in "$dir" "$dir/mutants"; do
      rm -rf "$d/tests" && cp -r tests "$d/" && rm -f "$d/tests/test_mutants.py"
      find "$d/tests" -name __pycache__ -prune -exec rm -rf {} +
      # the other source files as they are now (the tests may use code added since the first run); the mutated
      # file keeps the first run's mutants
      (cd src && find . -name '*.py' ! -path "./${mutated#src/}" -exec cp --parents {} "$d/src/" \;)
    done
    start=$(date +%s)
    # shellcheck disable=SC2086
    (cd "$dir" && OMP_NUM_THREADS=1 nice -n 19 "$MUTMUT" run --max-children 1 $names >"$dir/rerun.log" 2>&1) || true
    cp "$dir/results.txt" "$dir/results.before.txt"
    (cd "$dir" && "$MUTMUT" results --all true >"$dir/results.rerun.txt" 2>&1) || true
    # mutmut forgets the other results when tests change: keep them from the earlier run (adding tests cannot
    # make a killed mutant survive), take the rerun's status for the rerun mutants
    "$PY" - "$dir" $names <<'PYEOF'
import sys
from pathlib import Path
d, rerun = Path(sys.argv[1]), set(sys.argv[2:])
def read(p):
    return dict(line.strip().rsplit(": ", 1) for line in p.read_text().splitlines() if ": " in line)
before, after = read(d / "results.before.txt"), read(d / "results.rerun.txt")
final = {"killed", "survived", "no tests", "timeout", "suspicious", "segfault"}
merged = {k: (after[k] if k in rerun and after.get(k) in final else v) for k, v in before.items()}
(d / "results.txt").write_text("".join(f"    {k}: {v}\n" for k, v in merged.items()))
PYEOF
    (cd "$dir" && for m in $(grep ': survived' results.txt | sed 's/: survived//'); do
       echo "== $m"; "$MUTMUT" show "$m" 2>/dev/null | grep '^[-+][^-+]' || true
     done >survivors.txt)
    total=$(grep -c ': ' "$dir/results.txt" || true)
    killed=$(grep -c ': killed' "$dir/results.txt" || true)
    survived=$(grep -c ': survived' "$dir/results.txt" || true)
    echo "$name (rerun of $(wc -w <<<"$names") survivors): $total mutants, $killed killed, $survived survived, $((total - killed - survived)) other; $(( $(date +%s) - start )) s"
  done
  exit 0
fi

want=("$@")
for row in "${MODULES[@]}"; do
  IFS='|' read -r name file tests <<<"$row"
  if ((${#want[@]})) && [[ ! " ${want[*]} " =~ " $name " ]]; then continue; fi
  dir=$ROOT/.mutation/$name
  rm -rf "$dir"
  mkdir -p "$dir"
  echo '*' >"$ROOT/.mutation/.gitignore"
  cp -r src tests examples pyproject.toml "$dir"/
  find "$dir" -name __pycache__ -prune -exec rm -rf {} +
  # the guard test runs mutants of its own; mutmut must not collect it
  rm -f "$dir/tests/test_mutants.py"
  write_setup_cfg "$dir" "$file" "$tests"
  # FUNCTIONS="f g": only the mutants of these functions or methods (mutmut's names: x_f__mutmut_N for a module
  # function, xǁClassǁf__mutmut_N for a method)
  patterns=()
  for f in ${FUNCTIONS:-}; do patterns+=("*.x_${f}__mutmut_*" "*ǁ${f}__mutmut_*"); done
  start=$(date +%s)
  (cd "$dir" && OMP_NUM_THREADS=1 nice -n 19 "$MUTMUT" run --max-children 1 "${patterns[@]}" \
      >"$dir/run.log" 2>&1) || true
  (cd "$dir" && "$MUTMUT" results --all true >"$dir/results.txt" 2>&1) || true
  if ((${#patterns[@]})); then
    "$PY" - "$dir/results.txt" "${patterns[@]}" <<'PYEOF'
import fnmatch
import sys
from pathlib import Path
path, patterns = Path(sys.argv[1]), sys.argv[2:]
keep = [l for l in path.read_text().splitlines() if any(fnmatch.fnmatch(l.strip().rsplit(": ", 1)[0], p) for p in patterns)]
path.write_text("".join(l + "\n" for l in keep))
PYEOF
  fi
  # the diff of every surviving mutant, for docs/testing.md (each must get a test or be argued equivalent)
  (cd "$dir" && for m in $(grep ': survived' results.txt | sed 's/: survived//'); do
     echo "== $m"; "$MUTMUT" show "$m" 2>/dev/null | grep '^[-+][^-+]' || true
   done >survivors.txt)
  total=$(grep -c ': ' "$dir/results.txt" || true)
  killed=$(grep -c ': killed' "$dir/results.txt" || true)
  survived=$(grep -c ': survived' "$dir/results.txt" || true)
  other=$((total - killed - survived))
  echo "$name ($file): $total mutants, $killed killed, $survived survived, $other other (timeout/suspicious/not checked); $(( $(date +%s) - start )) s"
done
