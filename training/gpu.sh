#!/usr/bin/env bash
# Stage 6 of the recipe (docs/MODEL_CARD.md: sets A-E, scene-slab ranges, the visibility-aware
# cost) for both networks on one GPU machine in about 10 minutes: data on the machine's
# cores, then both nets side by side on the one GPU.
#
# Here, once:   bash training/gpu_wheels.sh            (Open3D for the renderer -> .whl/)
# There:        device run: command "bash training/gpu.sh", carry [".whl"], timeout_s 600
# Dry run here: GPU_DRY=1 OUT=/tmp/gpu_out bash training/gpu.sh   (CPU, tiny settings)
#
# 1. Open3D from .whl/ (training/gpu_wheels.sh) when python lacks it.
# 2. training/make_data.py: sets A-E with all cores (B-E scaled by DATA_SCALE; E: oblique).
# 3. both nets at once, each from training/NAME_s6/last.pt (the committed stage-6 checkpoint;
#    without one, training/NAME/last.pt restaged with --visibility on) into runs/gpu/NAME:
#    STEPS1 steps at LR1, then STEPS2 at LR2, DataLoader workers, bf16 autocast;
#    --time-limit keeps each phase inside the lease (then it saves and stops).
# 4. $OUT/NAME/{last.pt,history.json} and $OUT/NAME.log come back; copy them to
#    training/NAME_s6/ to continue there; export only after the benches (bench/ablation.py,
#    bench/flight_depth.py). The GPU's step rate is a guess: the time limits cut a phase
#    short on a slow machine, and a fast one ends early (raise STEPS1/STEPS2).
set -euo pipefail
cd "$(dirname "$0")/.."
START=$(date +%s)
OUT=${OUT:?set OUT (the device tool sets it)}
mkdir -p "$OUT"
PY=${PY:-python3}
BUDGET=${BUDGET:-570}        # seconds for the whole script (the device limit is 600)
DATA_SCALE=${DATA_SCALE:-2}
STEPS1=${STEPS1:-4000}
STEPS2=${STEPS2:-1000}
LR1=${LR1:-2e-4}
LR2=${LR2:-5e-5}
WORKERS=${WORKERS:-6}        # per net; 2 nets x (1 + 6) processes on 16 cores
DEVICE=cuda
DATA=data
VAL_CROP=384x192
if [ -n "${GPU_DRY:-}" ]; then  # CPU dry run: tiny data and steps, same code paths
  DEVICE=cpu DATA=/tmp/gpu_dry_data STEPS1=1 STEPS2=1 WORKERS=2 VAL_CROP=256x128 BUDGET=${BUDGET_DRY:-900}
fi
export PYTHONUNBUFFERED=1
left() { echo $(( BUDGET - ($(date +%s) - START) )); }

if ! "$PY" -c "import open3d" 2>/dev/null; then
  # the system libraries Open3D links (X11, GL, udev, gomp), unpacked beside, not into /
  for deb in .whl/*.deb; do dpkg -x "$deb" /tmp/gl; done
  export LD_LIBRARY_PATH="/tmp/gl/usr/lib/x86_64-linux-gnu:/tmp/gl/lib/x86_64-linux-gnu${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  mkdir -p /tmp/site
  tar -C /tmp/site -xzf .whl/open3d.tar.gz
  xz -dc .whl/open3d_pybind.so.xz > /tmp/site/open3d/cpu/pybind.cpython-312-x86_64-linux-gnu.so
  export PYTHONPATH="/tmp/site${PYTHONPATH:+:$PYTHONPATH}"
fi
"$PY" -c "import open3d, torch; print('open3d', open3d.__version__, 'torch', torch.__version__, 'cuda', torch.cuda.is_available())"

if [ -n "${GPU_DRY:-}" ]; then
  "$PY" - "$DATA" <<'EOF'
import sys
from sdlmvs_colmap.synth import TownOptions, WhuOptions, write_whu_dataset
small = WhuOptions(width=256, height=128, samples_per_scene=2, town=TownOptions(size=140.0))
for name, seed in (("whu_train", 1000), ("whu_flight", 2000), ("whu_fine", 3000), ("whu_tall", 3100)):
    write_whu_dataset(f"{sys.argv[1]}/{name}", scenes=3, views=5, seed=seed, options=small)
oblique = WhuOptions(width=256, height=128, samples_per_scene=2, oblique_deg=35.0, altitude=100.0, gsd=0.08,
                     town=TownOptions(size=140.0))
write_whu_dataset(f"{sys.argv[1]}/whu_oblique", scenes=3, views=5, seed=3200, options=oblique)
EOF
else
  "$PY" training/make_data.py "$DATA" --workers 14 --scenes-scale "$DATA_SCALE"
fi
echo "data ready after $(( $(date +%s) - START )) s"
export OMP_NUM_THREADS=2

declare -A FLAGS=(
  [default]="--pss both --pss-stages 1,2 --pss-points 2 --dhd-range on --interval clid"
  [baseline]="--pss off --dhd-range off --interval uniform"
)
step_of() { "$PY" -c "import torch,sys; print(torch.load(sys.argv[1], map_location='cpu', weights_only=True)['step'])" "$1"; }
train() {  # NAME TOTAL_STEPS LR TIME_LIMIT
  # shellcheck disable=SC2086
  "$PY" -m sdlmvs_colmap train --data $DATA/whu_train $DATA/whu_flight $DATA/whu_fine $DATA/whu_tall \
    $DATA/whu_oblique --format whu --views 5 --min-views 3 --scale-range 0.5,1 --colmap-range-prob 0.5 \
    --randomize 0.4 --slab-range-prob 0.5 --visibility on \
    ${FLAGS[$1]} --crop 256x128 --threads 2 --device "$DEVICE" --precision auto --workers "$WORKERS" \
    --steps "$2" --lr "$3" --time-limit "$4" --checkpoint-every 60 --val-crop "$VAL_CROP" \
    --init "runs/gpu/$1.init.pt" \
    --out "runs/gpu/$1" >> "$OUT/$1.log" 2>&1
}
declare -A BASE
mkdir -p runs/gpu
for name in default baseline; do  # a fixed copy: the start does not move if training/ does
  if [ -f "training/${name}_s6/last.pt" ]; then
    cp "training/${name}_s6/last.pt" "runs/gpu/$name.init.pt"
  else
    "$PY" training/restage.py "training/$name/last.pt" "runs/gpu/$name.init.pt" --visibility on
  fi
  BASE[$name]=$(step_of "runs/gpu/$name.init.pt")
done
# phase 1 gets 80 % of the time left, less 40 s for phase 2's start and the copy-out
T1=$(( ($(left) - 40) * 4 / 5 ))
phase() {  # STEPS LR TIME_LIMIT: both nets side by side; a failed net is reported, not fatal
  local pids=() name
  for name in default baseline; do train "$name" $(( BASE[$name] + $1 )) "$2" "$3" & pids+=($!); done
  for pid in "${pids[@]}"; do wait "$pid" || echo "a training run failed: see $OUT/*.log"; done
}
phase "$STEPS1" "$LR1" "$T1"
phase $(( STEPS1 + STEPS2 )) "$LR2" $(( $(left) - 20 ))
for name in default baseline; do
  mkdir -p "$OUT/$name"
  cp "runs/gpu/$name/last.pt" "runs/gpu/$name/history.json" "$OUT/$name/"
  echo "$name: step $(step_of "runs/gpu/$name/last.pt") (from ${BASE[$name]})"
  tr '\r' '\n' < "$OUT/$name.log" | grep -v "step/s\|s/step" | tail -n 5
done
echo "done after $(( $(date +%s) - START )) s"
