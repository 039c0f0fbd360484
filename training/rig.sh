#!/usr/bin/env bash
# The shipped `default` (stage 3, step 3000) fine-tuned on oblique rig views. Every training set
# before had nadir references, while a 5-camera rig flight's photos are 80 % oblique, and where
# the rig flights' DSM misses a roof, nearly half the photos that see it put its depth on what
# stands behind it (docs/MODEL_CARD.md, "Session 22"). Set F (training/make_data.py --sets F: the reference and
# its sources one 30° rig camera at five stations) with A (WHU-like, validation) and D (tall,
# hilly), stage 4's augmentations plus per-pixel slab ranges with probability 0.5, the ranges
# densify hands an oblique photo; lr 1e-4, fresh Adam, one core, bf16 where the CPU has it,
# into training/rig. Resumable: rerunning continues from training/rig/last.pt.
#   python training/make_data.py data --sets A D F && nice -n 5 bash training/rig.sh [END_STEP]
# SIGMA_LOSS=W adds the DHD sigma calibration term (train.py sigma_calibration_loss) with weight
# W; OUT=DIR picks the run folder (training/rig_sigma: SIGMA_LOSS=0.5, the same data and seed);
# DATA="ROOTS" the training sets (training/nadir_sigma: SIGMA_LOSS=0.5 DATA="data/whu_train
# data/whu_tall", A + D without the rig views, which lost on the held-out B rig flight).
# RETEXTURE=P retextures a sample's views with probability P (model/augment.py retexture_views;
# training/retexture: SIGMA_LOSS=0.5 RETEXTURE=0.5 and nadir_sigma's data, to compare at equal steps).
# PHOTOS=DIR lays photos over the scene in the retexture instead of a procedural pattern
# (training/texture_photos.py DIR fetches them; training/photo_tex: ZNCC=10 SIGMA_LOSS=0.5 RETEXTURE=0.5
# PHOTOS=data/texture_photos and nadir_sigma's data, to compare with training/zncc at equal steps;
# training/photo_fg: the same with PHOTOS=data/texture_photos2, 269 photos from
# `training/texture_photos.py data/texture_photos2 --sources skimage,flightgear,mate,plasma`,
# from the shipped photo_tex step 3000; training/photo_fg_rig: photo_fg's with set F added to DATA).
# ZNCC=W trains with the classical prior of model/zncc.py at weight W (training/zncc: ZNCC=10
# SIGMA_LOSS=0.5 and nadir_sigma's data, to compare at equal steps).
# LR=X sets the learning rate and INIT=CKPT the starting weights (snapshots hold no Adam state, so
# the run counts from step 0; training/zncc_lr3e5: ZNCC=10 SIGMA_LOSS=0.5 and nadir_sigma's data from
# training/zncc's step-1000 snapshot at LR=3e-5; training/photo_tex_lr3e5: photo_tex's variables at
# LR=3e-5 from the shipped default).
# CROP=WxH sets the training crop (default 256x128) and VAL_EVERY=N the steps between validations
# (default 500); training/photo_tex_crop512: photo_tex_lr3e5's variables with CROP=512x256
# VAL_EVERY=250, from the shipped default: four times the context per sample. THREADS=N: torch
# threads (default 1, leaving the other core to benches). training/towers_crop512 and
# training/towers_256: photo_tex_crop512's and photo_tex_lr3e5's variables with set G (make_data.py
# --sets G: 25-60 m towers, references tilted 0-15 deg) added, DATA="data/whu_train data/whu_tall
# data/whu_towers", from the shipped default. training/towers_s3: photo_tex's variables (LR=1e-4) with set G
# added, from the stage-3 default (`git show d476e89:sdlmvs_colmap/weights/default.pt > training/towers_s3/init.pt`,
# INIT=training/towers_s3/init.pt), as session 29's photo_tex started; training/towers_s3_lr3e5: the same at
# LR=3e-5 from its step-3000 snapshot (INIT=training/towers_s3/snapshots/step_003000.pt), as photo_tex_lr3e5 went on.
# Stop cleanly with `kill -TERM <pid of the train process>`: it saves last.pt.
set -euo pipefail
cd "$(dirname "$0")/.."
END=${1:-3000}
OUT=${OUT:-training/rig}
SIGMA_LOSS=${SIGMA_LOSS:-0}
RETEXTURE=${RETEXTURE:-0}
ZNCC=${ZNCC:-0}
LR=${LR:-1e-4}
INIT=${INIT:-sdlmvs_colmap/weights/default.pt}
DATA=${DATA:-data/whu_train data/whu_tall data/whu_rig}
PY=${PY:-.venv/bin/python}
CROP=${CROP:-256x128}
VAL_EVERY=${VAL_EVERY:-500}
THREADS=${THREADS:-1}
PHOTO_ARGS=()
if [ -n "${PHOTOS:-}" ]; then PHOTO_ARGS=(--texture-photos "$PHOTOS"); fi
# shellcheck disable=SC2086  # DATA is a list of roots
exec "$PY" -m sdlmvs_colmap train \
  --data $DATA --format whu \
  --views 5 --min-views 3 --scale-range 0.5,1 --colmap-range-prob 0.5 --slab-range-prob 0.5 \
  --randomize 0.25 --pss both --pss-stages 1,2 --pss-points 2 --dhd-range on --interval clid \
  --crop "$CROP" --val-every "$VAL_EVERY" --threads "$THREADS" --precision auto --seed 0 --checkpoint-every 600 \
  --steps "$END" --lr "$LR" --sigma-loss "$SIGMA_LOSS" --retexture "$RETEXTURE" "${PHOTO_ARGS[@]}" --zncc-weight "$ZNCC" --init "$INIT" --out "$OUT"
