#!/usr/bin/env bash
# Pack Open3D (the synthetic renderer's ray caster) for the GPU machine, which lacks it:
# .whl/open3d.tar.gz + .whl/open3d_pybind.so.xz (git-ignored; name .whl in the device
# run's carry), which training/gpu.sh unpacks into a folder on PYTHONPATH.
# The wheel's 95 MB are over the 64 MiB that travels, so only what the renderer imports
# is kept (no GUI resources, examples, Jupyter extensions or ML ops), xz-compressed, and
# draw_plotly (which imports dash and plotly at import time) is replaced by a stub; the
# system libraries it links come as .deb files.
#   bash training/gpu_wheels.sh        (needs pip access; run once, here)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
VERSION=${VERSION:-0.19.0}   # the newest open3d-cpu with a cp312 wheel
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$PY" -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_31_x86_64 --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
  -d "$tmp" "open3d-cpu==$VERSION"
"$PY" -c "import sys, zipfile; zipfile.ZipFile(sys.argv[1]).extractall(sys.argv[2])" "$tmp"/open3d_cpu-*.whl "$tmp/site"
o3d="$tmp/site/open3d"
rm -rf "$o3d/resources" "$o3d/examples" "$o3d/labextension" "$o3d/nbextension" "$o3d/cpu/open3d_torch_ops.so"
cat > "$o3d/visualization/draw_plotly.py" <<'EOF'
"""Stub: plotly/dash are not installed on the training machine."""


def draw_plotly(*args, **kwargs):
    raise ImportError("draw_plotly needs plotly and dash")


draw_plotly_server = draw_plotly
EOF
mkdir -p .whl
so=open3d/cpu/pybind.cpython-312-x86_64-linux-gnu.so  # 220 MB of the 225: xz, the rest gzip
tar -C "$tmp/site" --exclude "$so" -czf .whl/open3d.tar.gz open3d
xz -9 -T2 -c "$tmp/site/$so" > .whl/open3d_pybind.so.xz
# libraries pybind.so links that the GPU image may lack (Debian amd64 packages)
apt_o="-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64"
mkdir -p /tmp/amd64/partial
# shellcheck disable=SC2086
apt-get $apt_o update -qq
# shellcheck disable=SC2086
(cd .whl && apt-get $apt_o download libx11-6 libxcb1 libxau6 libxdmcp6 libbsd0 libmd0 libudev1 \
  libgl1 libglx0 libglvnd0 libgomp1 && for f in *%3a*; do [ -e "$f" ] && mv "$f" "${f//%3a/-}"; done; true)
ls -la .whl
