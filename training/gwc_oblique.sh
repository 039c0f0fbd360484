#!/usr/bin/env bash
# The gwc cost twin (training/twin_gwc, step 5500) continued on oblique views: on the nadir
# family-A flight it beats the shipped weights, on the oblique rig flight it loses to them
# (docs/MODEL_CARD.md, "Cost twins" and "Session 13"), and it never saw an oblique source or a
# scene-slab range,
# both of which densify hands it on such a flight. The twin's recipe (stage-4 augmentations,
# bf16 where the CPU has it, lr 1e-4 as after its drop) plus set E (oblique sources) and, with
# probability 0.5, per-pixel slab ranges; one core, into training/gwc_oblique (Adam state and
# step counter continue from the twin's last.pt). Resumable: rerunning continues from last.pt.
#   nice -n 5 bash training/gwc_oblique.sh [END_STEP]      (data: training/make_data.py)
# Stop cleanly with `kill -TERM <pid of the train process>`: it saves last.pt.
set -euo pipefail
cd "$(dirname "$0")/.."
END=${1:-9500}
PY=${PY:-.venv/bin/python}
exec "$PY" -m sdlmvs_colmap train \
  --data data/whu_train data/whu_flight data/whu_fine data/whu_tall data/whu_oblique --format whu \
  --views 5 --min-views 3 --scale-range 0.5,1 --colmap-range-prob 0.5 --slab-range-prob 0.5 \
  --randomize 0.25 --pss both --pss-stages 1,2 --pss-points 2 --dhd-range on --interval clid \
  --cost gwc --crop 256x128 --threads 1 --precision auto --seed 0 \
  --steps "$END" --lr 1e-4 --init training/twin_gwc/last.pt --out training/gwc_oblique
