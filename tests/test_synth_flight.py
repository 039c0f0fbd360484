"""Synthetic drone flights: EXIF, truth.json, dsm_gt.tif, and SfM from the EXIF alone."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from sdlmvs_colmap.geometry import camera_centre, project
from sdlmvs_colmap.synth import FlightOptions, write_flight
from sdlmvs_colmap.synth.flight import flight_plan, focal_pixels, utm_epsg


def _deg(dms, ref):
    v = float(dms[0]) + float(dms[1]) / 60 + float(dms[2]) / 3600
    return -v if ref in ("S", "W") else v


def test_exif_gps_and_camera_tags_read_back(tiny_flight):
    truth = json.loads((tiny_flight / "truth.json").read_text())
    assert len(truth["images"]) == 12
    for rec in truth["images"]:
        with Image.open(tiny_flight / "images" / rec["name"]) as im:
            assert im.size == (640, 480) and im.format == "JPEG"
            exif = im.getexif()
        assert exif[0x010F] == "SDLMVS" and exif[0x0110] == "SynthCam S1"
        sub, gps = exif.get_ifd(0x8769), exif.get_ifd(0x8825)
        assert sub[0xA405] == 24
        f_mm = focal_pixels(FlightOptions(width=640, height=480)) * 13.2 / 640
        assert float(sub[0x920A]) == pytest.approx(f_mm, abs=1e-3)
        lat, lon = _deg(gps[2], gps[1]), _deg(gps[4], gps[3])
        assert lat == pytest.approx(rec["exif_lat"], abs=1e-7)
        assert lon == pytest.approx(rec["exif_lon"], abs=1e-7)
        assert float(gps[6]) == pytest.approx(rec["exif_alt"], abs=1e-3)
        # Noisy, but within a few metres of the truth (0.8 m / 1.5 m sigma by default).
        assert abs(lat - rec["lat"]) * 111e3 < 5 and abs(lon - rec["lon"]) * 75e3 < 5
        assert abs(float(gps[6]) - rec["alt"]) < 8


def test_truth_json_is_consistent(tiny_flight):
    import pyproj

    truth = json.loads((tiny_flight / "truth.json").read_text())
    assert truth["epsg"] == 32632 == utm_epsg(47.37, 8.54)
    off = np.array(truth["offset"])
    assert off.dtype.kind == "i"
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    for rec in truth["images"]:
        T, K = np.array(rec["cam_from_world"]), np.array(rec["K"])
        c = camera_centre(T)
        assert np.allclose(c, rec["centre_local"]) and np.allclose(c + off, rec["utm"])
        e, n = to_utm.transform(rec["lon"], rec["lat"])
        assert (e, n) == (pytest.approx(rec["utm"][0], abs=1e-3), pytest.approx(rec["utm"][1], abs=1e-3))
        assert rec["alt"] == pytest.approx(rec["utm"][2])
        assert (rec["width"], rec["height"]) == (640, 480)
        assert K[0, 2] == pytest.approx(319.5) and K[1, 2] == pytest.approx(239.5)  # pixel-centre
        assert c[2] == pytest.approx(80.0, abs=0.01)
        # Nadir within the attitude jitter: the optical axis points down.
        assert -T[2, 2] > np.cos(np.radians(6))


def test_dsm_gt_crs_nodata_and_heights(tiny_flight):
    import rasterio

    truth = json.loads((tiny_flight / "truth.json").read_text())
    with rasterio.open(tiny_flight / "dsm_gt.tif") as ds:
        assert ds.crs.to_epsg() == truth["epsg"]
        assert ds.nodata == -9999
        assert ds.res == (0.25, 0.25)
        z = ds.read(1)
        bounds = ds.bounds
        # The pixel at a camera's nadir point holds the surface height under it.
        row, col = ds.index(*truth["images"][0]["utm"][:2])
        ds_xy = ds.xy(row, col)
    valid = z[z != -9999]
    assert valid.size > 0.99 * z.size
    ground = truth["offset"][2]
    assert ground - 5 < np.percentile(valid, 5) and np.percentile(valid, 50) < ground + 10
    assert valid.max() > ground + 5  # buildings
    for rec in truth["images"]:
        e, n = rec["utm"][:2]
        assert bounds.left < e < bounds.right and bounds.bottom < n < bounds.top
    # Georeferencing agrees with the cameras: the DSM point under camera 0 projects near the
    # image centre (nadir within the attitude jitter), at the depth that height implies.
    rec = truth["images"][0]
    T, K = np.array(rec["cam_from_world"]), np.array(rec["K"])
    e, n = ds_xy
    p = np.array([e, n, z[row, col]]) - truth["offset"]
    u, v, depth = project(p, K, T)
    assert abs(u - 319.5) < 40 and abs(v - 239.5) < 40
    assert depth == pytest.approx(rec["centre_local"][2] - p[2], rel=0.01)


def test_flight_plan_overlaps_and_serpentine():
    o = FlightOptions()
    plan = flight_plan(o)
    assert len(plan) == 20
    gsd = o.altitude_agl / focal_pixels(o)
    centres = np.array([p for p, _ in plan])
    headings = np.array([h for _, h in plan])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    along = steps[np.diff(headings) == 0]
    # Consecutive shots of a line are (1 - 0.75) of the along-track footprint apart.
    assert np.allclose(along, 0.25 * o.height * gsd)
    turns = np.flatnonzero(np.diff(headings) != 0)
    assert len(turns) >= 2  # at least three lines, flown back and forth
    side = np.linalg.norm(centres[turns + 1] - centres[turns], axis=1)
    assert np.allclose(side, 0.35 * o.width * gsd)


def test_flight_is_deterministic(tmp_path):
    o = FlightOptions(n_images=3, width=160, height=120, seed=5)
    write_flight(tmp_path / "a", o)
    write_flight(tmp_path / "b", o)
    for rel in ("images/IMG_0001.JPG", "images/IMG_0003.JPG", "dsm_gt.tif", "truth.json"):
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()
    write_flight(tmp_path / "c", FlightOptions(n_images=3, width=160, height=120, seed=6))
    first = "images/IMG_0001.JPG"
    assert (tmp_path / "a" / first).read_bytes() != (tmp_path / "c" / first).read_bytes()


def test_altitude_drift_and_oblique(tmp_path):
    o = FlightOptions(n_images=4, width=160, height=120, alt_drift=5.0, gps_sigma_v=0.0,
                      oblique=True, oblique_deg=30.0, seed=1)
    truth = write_flight(tmp_path, o)
    drift = [r["exif_alt"] - r["alt"] for r in truth["images"]]
    assert np.allclose(drift, [0, 5, 10, 15], atol=1e-6)
    for r in truth["images"]:
        T = np.array(r["cam_from_world"])
        assert np.degrees(np.arccos(-T[2, 2])) == pytest.approx(30.0, abs=5.0)


def test_oblique_rig_shoots_nadir_and_four_tilts_per_station():
    """rig: 5 photos a station from one centre, nadir then forward/right/back/left tilted."""
    from sdlmvs_colmap.geometry import camera_centre
    from sdlmvs_colmap.synth.flight import _cameras

    o = FlightOptions(n_images=12, rig=True, oblique_deg=30.0, attitude_jitter_deg=0.0, seed=2)
    _, cams, _ = _cameras(o)
    assert len(cams) == 12
    centres = np.array([camera_centre(T) for T in cams])
    tilts = [np.degrees(np.arccos(-T[2, 2])) for T in cams]
    for s in range(0, 12, 5):
        assert np.allclose(centres[s:s + 5], centres[s], atol=1e-9)
        assert tilts[s] == pytest.approx(0.0, abs=1e-6)
        assert tilts[s + 1:s + 5] == pytest.approx([30.0] * len(tilts[s + 1:s + 5]), abs=1e-6)
    # the four obliques look four different ways (optical axes' horizontal parts 90 deg apart)
    axes = np.array([T[2, :2] / np.linalg.norm(T[2, :2]) for T in cams[1:5]])
    assert np.allclose(np.abs(axes @ axes.T)[[0, 1, 2], [1, 2, 3]], 0.0, atol=1e-6)
    assert len({tuple(np.round(c, 6)) for c in centres}) == 3


@pytest.mark.slow
def test_pycolmap_registers_every_image_from_exif(tmp_path):
    import pycolmap

    truth = write_flight(tmp_path / "flight", FlightOptions(n_images=20, width=1600, height=1200, seed=3))
    db, images = tmp_path / "database.db", tmp_path / "flight" / "images"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = 1200  # SIFT on a 1200 x 900 copy keeps the test short
    extraction.sift.max_num_features = 3000
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction)
    # COLMAP reads the EXIF GPS as WGS84 pose priors and the focal length from
    # FocalLengthIn35mmFilm with the same (diagonal) definition as the generator.
    database = pycolmap.Database.open(db)
    priors = database.read_all_pose_priors()
    (prior_cam,) = database.read_all_cameras()
    database.close()
    exif = {(r["exif_lat"], r["exif_lon"], r["exif_alt"]) for r in truth["images"]}
    assert len(priors) == 20
    for p in priors:
        assert min(np.abs(np.array(p.position) - e).max() for e in exif) < 1e-3
    assert prior_cam.focal_length == pytest.approx(truth["images"][0]["K"][0][0], rel=2e-3)
    pycolmap.match_exhaustive(db)
    (tmp_path / "sparse").mkdir()
    recs = pycolmap.incremental_mapping(db, images, tmp_path / "sparse")
    best = max(recs.values(), key=lambda r: r.num_reg_images())
    assert best.num_reg_images() == 20
    (cam,) = best.cameras.values()
    assert cam.focal_length == pytest.approx(truth["images"][0]["K"][0][0], rel=0.03)
    # The SfM camera centres are the true ones up to a similarity: check relative distances.
    by_name = {r["name"]: np.array(r["centre_local"]) for r in truth["images"]}
    names = sorted(by_name)
    est = {im.name: im.projection_center() for im in best.images.values()}
    d_true = np.array([np.linalg.norm(by_name[a] - by_name[b]) for a in names for b in names if a < b])
    d_est = np.array([np.linalg.norm(est[a] - est[b]) for a in names for b in names if a < b])
    ratio = d_est / d_true
    assert np.std(ratio) / np.mean(ratio) < 0.01


def test_flight_town_rebuilds_the_rendered_town(tiny_flight):
    import rasterio

    from sdlmvs_colmap.synth import flight_town

    truth = json.loads((tiny_flight / "truth.json").read_text())
    town = flight_town(FlightOptions(n_images=12, width=640, height=480, seed=0))
    with rasterio.open(tiny_flight / "dsm_gt.tif") as ds:
        gt = ds.read(1).astype(np.float64)
    x0, y0, x1, y1 = truth["dsm_bounds_local"]
    ours = town.dsm(x0, y0, x1, y1, 0.25).astype(np.float64) + truth["offset"][2]
    assert np.allclose(gt, ours, atol=1e-3)


def test_family_b_flight(tmp_path):
    """The held-out family renders whole flights too (photo textures, clouds, specular roofs)."""
    truth = write_flight(tmp_path, FlightOptions(n_images=3, width=160, height=120, seed=2, family="B",
                                                 oblique=True))
    assert len(truth["images"]) == 3 and (tmp_path / "dsm_gt.tif").exists()
    import rasterio

    with rasterio.open(tmp_path / "dsm_gt.tif") as ds:
        assert np.isfinite(ds.read(1, masked=True).compressed()).all()
