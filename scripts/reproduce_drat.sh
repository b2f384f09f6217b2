#!/usr/bin/env bash
# Regenerates docs/results/drat.md: DRaT, IST, AIR and PEARL (and the baselines HFR, MQL) on DRaT's dense family
# (point-robot-params in the paper's setting, hopper-params) and sparse family (the 3-D reacher), plus the rho_pi
# (Fig. 4) and value-error (Fig. 5) curves of one DRaT run.
#
#   DRAT_ITERS=N      meta-training iterations of every run (default: the presets' own, 40 / 60 / 60)
#   DRAT_PARTS="..."  which sweeps to run (default "point-robot-dense hopper reacher3d"; also reacher3d-r035, the
#                     reacher with a 0.35 m success radius, where random exploration sometimes succeeds)
#   DRAT_OUT=FILE     the page written, with the parts run (default docs/results/drat.md), e.g.
#                     DRAT_PARTS=reacher3d-r035 DRAT_OUT=docs/results/drat-reacher.md
#   DRAT_WORKERS=N    parallel runs (default 2)
#   DRAT_THREADS=N    torch threads of each run (default: the sweep's choice; 1 when other work shares the cores)
#   DRAT_ALGOS="..."  only these algorithms of each part's spec (default: all of them), e.g. without mql, whose
#                     evaluation (TD3 adaptation steps per evaluated task) is the costliest part of a run
#   DRAT_SEEDS="..."  these seeds instead of the spec's (e.g. "0 1 2": a third seed; finished seeds are skipped)
#
# The results page states which parts ran at which budget. Rerunning resumes: finished runs are skipped and
# interrupted ones continue from their checkpoints (a changed DRAT_ITERS starts new run directories).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
PY=.venv/bin/python
PARTS=${DRAT_PARTS:-"point-robot-dense hopper reacher3d"}
WORKERS=${DRAT_WORKERS:-2}
SPECS=runs/drat/specs
mkdir -p "$SPECS"
for part in $PARTS; do
  case $part in
    point-robot-dense) spec=drat_point_robot_dense ;;
    hopper) spec=drat_hopper ;;
    reacher3d) spec=drat_reacher3d ;;
    reacher3d-r035) spec=drat_reacher3d_r035 ;;
    *) echo "unknown part $part (point-robot-dense, hopper, reacher3d, reacher3d-r035)" >&2; exit 2 ;;
  esac
  src=examples/sweeps/$spec.toml
  if [[ -n "${DRAT_ITERS:-}${DRAT_THREADS:-}${DRAT_ALGOS:-}${DRAT_SEEDS:-}" ]]; then  # iterations (own root), ...
    algos="" seeds=""
    if [[ -n "${DRAT_ALGOS:-}" ]]; then
      algos=$(printf '"%s", ' $DRAT_ALGOS)
      algos="[${algos%, }]"
    fi
    if [[ -n "${DRAT_SEEDS:-}" ]]; then
      seeds=$(printf '%s, ' $DRAT_SEEDS)
      seeds="[${seeds%, }]"
    fi
    sed -e "${DRAT_ITERS:+s|^root = \"\(.*\)\"|root = \"\1-it$DRAT_ITERS\"|}" \
      -e "${algos:+s|^algos = .*|algos = $algos|}" \
      -e "${seeds:+s|^seeds = .*|seeds = $seeds|}" \
      -e "s|^\[overrides\]|[overrides]${DRAT_ITERS:+\n\"collect.num_iterations\" = $DRAT_ITERS}${DRAT_THREADS:+\n\"num_threads\" = $DRAT_THREADS}|" \
      "$src" > "$SPECS/$spec.toml"
    src=$SPECS/$spec.toml
  fi
  /usr/bin/time -f "$spec: %e s wall" nice .venv/bin/metarelabel sweep "$src" --workers "$WORKERS"
done
# the parts run, on DRAT_OUT (default docs/results/drat.md)
$PY scripts/drat_results.py --iters "${DRAT_ITERS:-preset}" -o "${DRAT_OUT:-docs/results/drat.md}" --parts $PARTS
