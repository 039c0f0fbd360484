#!/usr/bin/env bash
# Quickstart: install, generate a small synthetic drone flight (EXIF GPS, ground-truth DSM),
# reconstruct it end to end, and score the DSM against the truth.
# Rerunning resumes: the flight is kept and finished stages are skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH"
work=${1:-examples/out}
[ -f "$work/flight/truth.json" ] || sdlmvs synth flight "$work/flight" --n-images 16 --width 1024 --height 768 --seed 101
sdlmvs reconstruct "$work/flight/images" -o "$work/reconstruction" --max-size 1024
# --align: also after removing the vertical datum bias (consumer GPS altitude: tens of cm here)
sdlmvs eval-dsm "$work/reconstruction/dsm.tif" "$work/flight/dsm_gt.tif" --align --json "$work/dsm_eval.json"
echo "open $work/reconstruction/report.html in a browser; DSM: $work/reconstruction/dsm.tif"
