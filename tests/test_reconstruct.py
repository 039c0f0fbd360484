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

import numpy as np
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
def _children(pid: int) -> list[int]:
    """PIDs whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    """Running, not gone or a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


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
    workers = _children(proc.pid)  # densify's pool (and its resource tracker)
    assert workers, "densify ran without worker processes"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    deadline = time.time() + 15
    while time.time() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.2)
    assert not [p for p in workers if _alive(p)], "densify's workers outlived the killed process"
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
    assert 0 < report["primary_points"] < report["points"]  # further samples ride along (emit_once off)
    assert 0 <= report["interpolated_points"] < report["points"] - report["primary_points"]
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


@pytest.fixture(scope="module")
def no_gps_flight(tmp_path_factory) -> Path:
    """8 photos without any GPS tag (the EXIF a camera without a receiver writes)."""
    from sdlmvs_colmap.synth import FlightOptions, write_flight

    root = tmp_path_factory.mktemp("no_gps")
    write_flight(root, FlightOptions(n_images=8, width=480, height=360, seed=11, gps="none"))
    return root / "images"


@pytest.mark.slow
def test_no_gps_run_writes_a_local_frame_dsm_and_survives_a_failed_stage(no_gps_flight, tmp_path, monkeypatch):
    """No GPS, no GCPs: the model is levelled and the DSM written without CRS; a stage that
    cannot make its product (mesh here) is reported and the later ones still run."""
    import rasterio

    from sdlmvs_colmap import reconstruct as rc
    from sdlmvs_colmap.errors import SdlmvsError
    from sdlmvs_colmap.images import read_gps

    assert read_gps(sorted(no_gps_flight.iterdir())[0]) is None

    def broken_mesh(*args, **kwargs):
        raise SdlmvsError("no surface to mesh")

    monkeypatch.setattr(rc, "mesh", broken_mesh)
    out = tmp_path / "out"
    report = rc.reconstruct(no_gps_flight, out, rc.ReconstructOptions(max_size=480, views=3)).report
    assert report["georef"]["crs"] is None and report["georef"]["frame"] == "local-levelled"
    assert report["mesh"] is None and report["stages"]["mesh"]["failed"] == "no surface to mesh"
    assert report["dsm"] is not None and report["dsm"]["crs"] is None and report["dsm"]["frame"] == "local-levelled"
    assert "dsm.tif" in report["products"] and "mesh.ply" not in report["products"]
    assert "fused.laz" not in report["products"]  # no CRS, no LAZ
    assert any("mesh: no surface to mesh" in w for w in report["warnings"])
    assert any("not georeferenced" in w for w in report["warnings"])
    with rasterio.open(out / "dsm.tif") as ds:
        assert ds.crs is None and ds.read(1, masked=True).count() > 100
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "sparse"))
    views = np.array([im.viewing_direction() for im in rec.images.values()])
    assert np.degrees(np.arccos(-np.median(views[:, 2]))) < 3.0  # levelled: the nadir photos look down
    assert (out / "report.html").exists() and "local-levelled" in (out / "report.html").read_text()
