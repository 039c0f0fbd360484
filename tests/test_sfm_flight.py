"""SfM + georegistration + view selection on the rendered synthetic flight (known truth)."""
import json
import shutil
import subprocess

import numpy as np
import pycolmap
import pytest

from sdlmvs_colmap.sfm import SfmOptions, run_sfm
from sdlmvs_colmap.views import ViewOptions, select_views


def _centre_errors(ws, truth):
    rec = pycolmap.Reconstruction(ws / "sparse")
    georef = json.loads((ws / "georef.json").read_text())
    assert georef["crs"] == f"EPSG:{truth['epsg']}"
    offset = np.array(georef["offset"], float)
    err = {}
    for t in truth["images"]:
        im = rec.find_image_with_name(t["name"])
        err[t["name"]] = im.projection_center() + offset - np.array(t["utm"])
    return rec, georef, err


@pytest.fixture(scope="module")
def flight_sfm(tiny_flight, tmp_path_factory):
    ws = tmp_path_factory.mktemp("flight_ws")
    res = run_sfm(tiny_flight / "images", ws, SfmOptions(max_image_size=640))
    return ws, res, json.loads((tiny_flight / "truth.json").read_text())


@pytest.mark.slow
def test_registered_camera_centres_within_1m_of_truth_in_utm(flight_sfm):
    ws, res, truth = flight_sfm
    assert res.n_registered == len(truth["images"]) and res.unregistered == []
    rec, georef, err = _centre_errors(ws, truth)
    assert max(np.linalg.norm(e) for e in err.values()) < 1.0
    assert georef["ground_slope_deg"] < 1.0


@pytest.mark.slow
def test_view_selection_picks_the_geometric_neighbours(flight_sfm):
    ws, _, truth = flight_sfm
    rec = pycolmap.Reconstruction(ws / "sparse")
    sel = select_views(rec, ViewOptions(num_views=3))
    centres = {t["name"]: np.array(t["centre_local"]) for t in truth["images"]}
    for name, s in sel.items():
        dist = sorted((np.linalg.norm(centres[o] - centres[name]), o) for o in centres if o != name)
        nearest = {o for _, o in dist[:3]}
        assert s.sources[0] in nearest, name
        assert not s.fallback
        # the true depth of the ground (about 80 m below) lies inside the range
        assert s.depth_min < 70 and s.depth_max > 90


@pytest.mark.slow
def test_altitude_drift_does_not_tilt_the_model(tmp_path):
    from sdlmvs_colmap.synth import FlightOptions, write_flight

    root = tmp_path / "drift"
    truth = write_flight(root, FlightOptions(n_images=10, width=480, height=360, seed=3, alt_drift=3.0))
    ws = tmp_path / "ws"
    res = run_sfm(root / "images", ws, SfmOptions(max_image_size=480, num_threads=1))  # deterministic
    assert res.n_registered == 10
    rec, georef, err = _centre_errors(ws, truth)
    horizontal = max(np.linalg.norm(e[:2]) for e in err.values())
    vertical = np.array([e[2] for e in err.values()])
    assert horizontal < 1.5  # 10 fixes with 0.8 m noise per axis; the 1 m check is the 12-image flight
    # drift 0..27 m: the model moves up by the median drift but stays level and nadir
    assert np.ptp(vertical) < 1.0
    assert abs(np.median(vertical) - 13.5) < 3.0
    assert georef["ground_slope_deg"] < 1.0 and georef["median_off_nadir_deg"] < 3.0
    assert georef["gps_altitude_spread_m"] > 20


@pytest.mark.slow
def test_densify_accepts_a_workspace_made_by_colmap_image_undistorter(flight_sfm, tmp_path):
    from sdlmvs_colmap.densify import DensifyOptions, densify
    from sdlmvs_colmap.io.colmap_bin import read_array

    ws, res, _ = flight_sfm
    dense = tmp_path / "colmap_dense"
    subprocess.run([shutil.which("colmap"), "image_undistorter", "--image_path", str(ws / "images"),
                    "--input_path", str(ws / "sparse"), "--output_path", str(dense), "--max_image_size", "200"],
                   check=True, capture_output=True, timeout=120)
    out = densify(dense, DensifyOptions(views=3, max_size=64, weights=None, device="cpu"))
    assert len(out.computed) == res.n_registered and out.dense == dense
    names = (dense / "stereo" / "fusion.cfg").read_text().split()
    assert len(names) == res.n_registered
    for name in names:
        assert read_array(dense / "stereo" / "depth_maps" / f"{name}.geometric.bin").shape[1] == 64
    # and COLMAP itself reads every map back (a random-init network: few fused points, no error)
    subprocess.run([shutil.which("colmap"), "stereo_fusion", "--workspace_path", str(dense),
                    "--input_type", "photometric", "--output_path", str(tmp_path / "fused.ply")],
                   check=True, capture_output=True, timeout=120)
    assert (tmp_path / "fused.ply").exists()
