#!/usr/bin/env bash
# Idempotent set-up: system libraries, a project venv (.venv) and the pinned Python packages.
# A second run only checks a stamp and returns. Set SDLMVS_OWN_TORCH=1 to keep a torch
# you installed into .venv yourself (e.g. a CUDA build); otherwise the CPU torch 2.13.0 is pinned.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

need_apt=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need_apt+=(libusb-1.0-0)
command -v colmap >/dev/null 2>&1 || need_apt+=(colmap)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "[setup] apt-get install ${need_apt[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >/dev/null
    apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
  else
    echo "[setup] error: missing system packages: ${need_apt[*]} (run: sudo apt-get install ${need_apt[*]})" >&2
    exit 1
  fi
fi

py=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$py" -m venv .venv
stamp_src=$(cat pyproject.toml constraints.txt | sha256sum | cut -c1-16)${SDLMVS_OWN_TORCH:-}
if [ -f .venv/.install-stamp ] && [ "$(cat .venv/.install-stamp)" = "$stamp_src" ]; then
  exit 0
fi
# torch, Open3D and the rest unpack to about 3 GB; say so rather than fail halfway through pip
free_mb=$(( $(df -Pk . | awk 'NR == 2 {print $4}') / 1024 ))
if [ "$free_mb" -lt 5000 ]; then
  echo "[setup] error: only ${free_mb} MiB free on $(pwd); the Python packages need about 5 GB" >&2
  exit 1
fi
echo "[setup] installing Python packages into .venv (pinned by constraints.txt)" >&2
cons=constraints.txt
if [ -n "${SDLMVS_OWN_TORCH:-}" ]; then
  cons=$(mktemp); grep -v '^torch==' constraints.txt > "$cons"
else
  .venv/bin/pip install -q -c "$cons" "torch==2.13.0"
fi
.venv/bin/pip install -q -c "$cons" -e ".[dev]"
.venv/bin/python -c "import torch, pycolmap, open3d, cv2, rasterio, laspy" \
  || { echo "[setup] error: installed packages fail to import" >&2; exit 1; }
echo "$stamp_src" > .venv/.install-stamp
