#!/usr/bin/env bash
# Issue 12's design question, variance vs group-wise correlation cost: two `default`-layout
# networks (PSS 3D+2D, 2 points, stages 1-2; DHD, CLID) trained from scratch with the same
# recipe, seed and data (sets A-D, stage-4 augmentations, bf16 where the CPU has it), one per
# core, into training/twin_variance and training/twin_gwc (docs/MODEL_CARD.md, "Cost twins").
# Resumable: rerunning continues from each run's last.pt.
#   nice -n 5 bash training/cost_twins.sh [END_STEP] [LR_DROP_STEP]    (data: training/make_data.py)
# Compare at equal steps (snapshots every 250 steps): bench/cost_twins.py --steps 4500 5500
# Stop cleanly with `kill -TERM <pid of this script>`: each run saves last.pt.
set -euo pipefail
cd "$(dirname "$0")/.."
END=${1:-5500}
DROP=${2:-4500}   # lr 1e-3 to this step, then 1e-4
PY=${PY:-.venv/bin/python}
DATA="data/whu_train data/whu_flight data/whu_fine data/whu_tall"
COMMON="--data $DATA --format whu --views 5 --min-views 3 --scale-range 0.5,1 --colmap-range-prob 0.5
  --randomize 0.25 --pss both --pss-stages 1,2 --pss-points 2 --dhd-range on --interval clid
  --crop 256x128 --threads 1 --precision auto --seed 0"
trap 'trap - TERM INT; kill -TERM 0' TERM INT   # the whole process group: both trainers save
for cost in variance gwc; do
  (
    # shellcheck disable=SC2086
    "$PY" -m sdlmvs_colmap train $COMMON --cost "$cost" --steps "$(( DROP < END ? DROP : END ))" --lr 1e-3 \
      --out "training/twin_$cost"
    if [ "$DROP" -lt "$END" ]; then
      # shellcheck disable=SC2086
      "$PY" -m sdlmvs_colmap train $COMMON --cost "$cost" --steps "$END" --lr 1e-4 --out "training/twin_$cost"
    fi
  ) > "${LOGS:-/tmp}/twin_$cost.log" 2>&1 &
done
wait
