#!/usr/bin/env bash
# Stages 4 and 5 on the CPU: both networks, the same recipe, alternating in chunks of CHUNK
# steps in one process at a time (one core). Resumes from training/NAME/last.pt (the stage-3
# checkpoints at step 3000 on the first run), so rerunning this script continues the run.
#   nice -n 10 bash training/stage4_cpu.sh [END_STEP] [CHUNK]     (data: training/make_data.py)
# Stage 5 (docs/MODEL_CARD.md) adds the oblique set E and stronger randomisation:
#   STAGE=5 nice -n 10 bash training/stage4_cpu.sh 20000 250
# Stage 6 (docs/MODEL_CARD.md) starts training/NAME_s6 from NAME's last.pt, restaged with the
# visibility-aware cost, and adds per-pixel scene-slab depth ranges (--slab-range-prob, what
# densify hands the network); its step counter starts at 0. NAMES picks the networks:
#   STAGE=6 NAMES=default nice -n 10 bash training/stage4_cpu.sh 4000 250
# Stop cleanly with `kill -TERM <pid of this script>`: the running chunk saves last.pt.
set -euo pipefail
cd "$(dirname "$0")/.."
END=${1:-20000}
CHUNK=${2:-500}
LR=${LR:-1e-4}   # the run so far: 2e-4 to steps 4000 / 3659 (default / baseline), then 1e-4
PY=${PY:-.venv/bin/python}
DATA="data/whu_train data/whu_flight data/whu_fine data/whu_tall"
RANDOMIZE=0.25
EXTRA=""
if [ "${STAGE:-4}" -ge 5 ]; then
  DATA="$DATA data/whu_oblique"
  RANDOMIZE=0.4
fi
SUFFIX=""
if [ "${STAGE:-4}" -ge 6 ]; then
  EXTRA="--slab-range-prob 0.5 --visibility on"
  SUFFIX="_s6"
fi
AUG="--views 5 --min-views 3 --scale-range 0.5,1 --colmap-range-prob 0.5 --randomize $RANDOMIZE $EXTRA"
declare -A FLAGS=(
  [default]="--pss both --pss-stages 1,2 --pss-points 2 --dhd-range on --interval clid"
  [baseline]="--pss off --dhd-range off --interval uniform"
)
child=0
trap '[ "$child" -gt 0 ] && kill -TERM "$child" && wait "$child"; exit 143' TERM INT
step_of() {  # the step stored in a checkpoint (3000 = stage 3's end)
  "$PY" -c "import torch,sys; print(torch.load(sys.argv[1], map_location='cpu', weights_only=True)['step'])" "$1"
}
while :; do
  done_all=1
  for name in ${NAMES:-default baseline}; do
    run="training/$name$SUFFIX"
    if [ -n "$SUFFIX" ] && [ ! -f "$run/last.pt" ] && [ ! -f "$run/init.pt" ]; then
      "$PY" training/restage.py "training/$name/last.pt" "$run/init.pt" --visibility on
    fi
    init="training/$name/last.pt"
    [ -f "$run/init.pt" ] && init="$run/init.pt"
    step=0
    [ -f "$run/last.pt" ] && step=$(step_of "$run/last.pt")
    [ "$step" -ge "$END" ] && continue
    done_all=0
    target=$(( (step / CHUNK + 1) * CHUNK ))
    [ "$target" -gt "$END" ] && target=$END
    # shellcheck disable=SC2086
    "$PY" -m sdlmvs_colmap train --data $DATA --format whu $AUG ${FLAGS[$name]} --steps "$target" \
      --lr "$LR" --crop 256x128 --threads 1 --precision auto --init "$init" --out "$run" &
    child=$!
    wait "$child"
    child=0
  done
  [ "$done_all" -eq 1 ] && break
done
