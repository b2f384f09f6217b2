#!/usr/bin/env bash
# Regenerates docs/results/htr-mujoco.md: the HTR paper's wheeled and ant goal reaching (its Figs. 4-5) at a reduced
# budget. Per family (wheeled-goal, ant-goal-semicircle; both sparse): PEARL-sparse, the paper's oracle (PEARL, dense
# critic, sparse context and evaluation), HTR-SER and HTR-EC at K = 0.3; fast presets, seeds 0 and 1, every test
# task and 5 train tasks evaluated (examples/sweeps/htr_{wheeled,ant}{_pearl_sparse,_oracle,}.toml).
#   scripts/reproduce_htr_mujoco.sh [WHEELED_ITERS=20] [ANT_ITERS=20] [PARTS="wheeled ant"]
# The three may also be given in the environment (an argument wins). HTR_ALGOS (default "htr-ser htr-ec") picks the
# HTR variants of the htr_<part>.toml spec (the baselines always run). WORKERS (default 2) runs are trained at once,
# THREADS (default: the sweep's choice) torch threads each. RUNS (default runs/htr-mujoco) is where the runs go,
# RUNS/<family>-it<iters>/{main,oracle,k03}/<algo>/s<seed>, with the budgeted copies of the specs in RUNS/specs;
# OUT (default docs/results) is where the page (OUT/htr-mujoco.md) and each part's report table and curves
# (OUT/htr-mujoco/<part>/) go. A smoke run points both elsewhere:
#   RUNS=/tmp/smoke/runs OUT=/tmp/smoke/out THREADS=1 WORKERS=1 nice -n 19 scripts/reproduce_htr_mujoco.sh 1 1 wheeled
# Rerunning resumes (metarelabel sweep skips finished runs and continues interrupted ones); a changed budget starts
# new run directories. The page reports every family with runs under RUNS (a budget not run falls back to the
# largest one that was) and says "Not run" for a family without any.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
WHEELED_ITERS=${1:-${WHEELED_ITERS:-20}}
ANT_ITERS=${2:-${ANT_ITERS:-20}}
PARTS=${3:-${PARTS:-"wheeled ant"}}
RUNS=${RUNS:-runs/htr-mujoco}
OUT=${OUT:-docs/results}
MR=.venv/bin/metarelabel
PY=.venv/bin/python
SPECS=$RUNS/specs
# report needs every strategy-specific key named when it groups runs of different strategies
G=algo,reward.rl,relabel,relabel.k,relabel.ec_buffer_size,relabel.ec_cell_size,relabel.ec_exploration_ratio
G=$G,relabel.ec_max_cells,relabel.hindsight_state,relabel.k_anneal_iterations,relabel.only_unrewarded
mkdir -p "$SPECS" "$OUT/htr-mujoco"
status=0

for part in $PARTS; do
  case $part in
    wheeled) family=wheeled-goal iters=$WHEELED_ITERS ;;
    ant) family=ant-goal-semicircle iters=$ANT_ITERS ;;
    *) echo "unknown part $part (wheeled, ant)" >&2; exit 2 ;;
  esac
  root=$RUNS/$family-it$iters
  for spec in "htr_${part}_pearl_sparse" "htr_${part}_oracle" "htr_${part}"; do
    # the committed spec with the budget (own root), THREADS if given, and HTR_ALGOS for the HTR spec
    algos=""
    if [[ $spec == "htr_$part" && -n ${HTR_ALGOS:-} ]]; then
      algos=$(printf '"%s", ' $HTR_ALGOS)
      algos="[${algos%, }]"
    fi
    sed -e "s|^root = \"runs/htr-mujoco/$family/\(.*\)\"|root = \"$root/\1\"|" \
      -e "${algos:+s|^algos = .*|algos = $algos|}" \
      -e "s|^\[overrides\]|[overrides]\n\"collect.num_iterations\" = $iters${THREADS:+\n\"num_threads\" = $THREADS}|" \
      "examples/sweeps/$spec.toml" > "$SPECS/$spec.toml"
    grep -q "^root = \"$root/" "$SPECS/$spec.toml" || { echo "$spec.toml: its root was not rewritten" >&2; exit 1; }
    /usr/bin/time -f "$part $spec: %e s wall" nice $MR sweep "$SPECS/$spec.toml" --workers "${WORKERS:-2}" \
      || status=1  # a failed point is reported by the sweep; the others and the page go on
  done
  done_runs=()
  for run in "$root"/{main,oracle,k03}/*/s*; do
    [[ -f $run/eval.json ]] && done_runs+=("$run")
  done
  [[ ${#done_runs[@]} -gt 0 ]] || continue
  out=$OUT/htr-mujoco/$part
  # only the strategy keys that some finished run has (report refuses a key no run has, e.g. EC's without htr-ec)
  g=$($PY -c '
import json, sys
from metarelabel.config import flatten_dict
have = set()
for run in sys.argv[2:]:
    with open(run + "/config.json") as f:
        have |= set(flatten_dict(json.load(f)))
print(",".join(k for k in sys.argv[1].split(",") if not k.startswith("relabel.") or k in have))
' "$G" "${done_runs[@]}")
  $MR report "${done_runs[@]}" -o "$out" --group-by "$g" > /dev/null
  for y in AverageReturn_all_test_tasks eval_test/success_last eval_test/success_any; do
    $MR plot "${done_runs[@]}" -o "$out/${y//\//_}.png" --y "$y" \
      --title "$family, $iters iterations (mean and 95% band over seeds)" > /dev/null
  done
done

$PY scripts/htr_mujoco_results.py --runs "$RUNS" --wheeled-iters "$WHEELED_ITERS" --ant-iters "$ANT_ITERS" \
  -o "$OUT/htr-mujoco.md"
exit $status
