"""``sdlmvs reconstruct`` end to end on a tiny flight: kill during densify, resume, untouched inputs."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sdlmvs_colmap.io.colmap_bin import read_array

LAYOUT = ["sparse/cameras.bin", "sparse/images.bin", "sparse/points3D.bin", "georef.json", "dense/stereo/fusion.cfg",
          "fused.ply", "fused.laz", "mesh.ply", "mesh.glb", "dsm.tif", "dsm_uncertainty.tif", "dsm_hillshade.png",
          "report.json", "report.html", "log.txt"]


def _hashes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _cmd(images: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "sdlmvs_colmap", "reconstruct", str(images), "-o", str(out),
            "--max-size", "640", "--views", "3"]


@pytest.fixture(scope="module")
def odd_input(tiny_flight, tmp_path_factory) -> Path:
    """The tiny flight's photos plus a truncated JPEG and a non-ASCII file name."""
    d = tmp_path_factory.mktemp("photos")
    for p in sorted((tiny_flight / "images").iterdir()):
        shutil.copy2(p, d / p.name)
    first = sorted(d.iterdir())[0]
    first.rename(d / f"Überflug_{first.name}")
    data = sorted(d.iterdir())[1].read_bytes()
    (d / "broken.JPG").write_bytes(data[: len(data) // 3])
    return d


@pytest.mark.slow
def test_kill_during_densify_then_resume(odd_input, tmp_path):
    out = tmp_path / "out"
    before = _hashes(odd_input)
    maps = out / "dense" / "stereo" / "depth_maps"
    proc = subprocess.Popen(_cmd(odd_input, out), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if len(list(maps.glob("*.photometric.bin"))) >= 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "reconstruct ended before it could be killed: " + proc.stderr.read().decode()[-2000:]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    done = {p.name: p.stat().st_mtime_ns for p in maps.glob("*.photometric.bin")}
    assert done, "no depth map was finished before the kill"
    for p in maps.glob("*.bin"):  # every map under its final name is complete: atomic writes
        if not p.name.startswith("."):  # a killed write's temp file may remain; it is never read
            read_array(p)

    rerun = subprocess.run(_cmd(odd_input, out), capture_output=True, text=True, timeout=900)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "sfm] already done, skipped" in rerun.stderr
    for name, mtime in done.items():
        assert (maps / name).stat().st_mtime_ns == mtime, f"{name} was recomputed after the resume"
    for rel in LAYOUT:
        assert (out / rel).is_file() and (out / rel).stat().st_size > 0, rel

    report = json.loads((out / "report.json").read_text())
    assert report["images"]["total"] == 12 and report["images"]["registered"] == 12
    assert [s[0] for s in report["images"]["skipped"]] == ["broken.JPG"]
    assert any("broken.JPG" in w for w in report["warnings"])
    # Fused point counts measure the network's accuracy (bench/end_to_end.py); here only that
    # the products hold data.
    assert report["points"] > 0 and report["mesh"]["triangles"] > 0
    assert report["dsm"]["crs"].startswith("EPSG:326")
    assert report["weights_sha256"] and len(report["weights_sha256"]) == 64
    assert set(report["stages"]) == {"sfm", "undistort", "densify", "fuse", "mesh", "dsm"}
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "<svg" in html

    # A third run finds everything done; the input folder never changed.
    again = subprocess.run(_cmd(odd_input, out), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert all(s["skipped"] for s in json.loads((out / "report.json").read_text())["stages"].values())
    assert _hashes(odd_input) == before
