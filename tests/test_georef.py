"""Georegistration maths on a synthetic survey flight whose GPS altitude drifts."""
import numpy as np
import pycolmap
import pytest
from pyproj import Transformer

from sdlmvs_colmap.geometry import camera_centre
from sdlmvs_colmap.georef import (Georef, GeorefOptions, georegister, gps_to_utm, read_georef, utm_epsg,
                                  write_georef)
from sdlmvs_colmap.images import GpsFix
from sdlmvs_colmap.sfm import reconstruction_from_poses

EPSG = 32615
ORIGIN_UTM = np.array([576705.3, 5188171.8, 180.0])  # near Brighton Beach, Duluth (zone 15N)


def _rot(axis, deg):
    return pycolmap.Rotation3d(np.radians(deg) * np.asarray(axis, float) / np.linalg.norm(axis)).matrix()


def survey(seed=0, n_lines=3, per_line=8, alt=100.0, drift_m=50.0, bad=(5,)):
    """A lawnmower nadir flight over a town (local ENU = UTM - ORIGIN_UTM), seen by SfM in an
    arbitrary similarity frame; GPS with 1 m horizontal noise, a linear altitude drift of
    ``drift_m`` from start to end (zero at mid-flight) and grossly wrong fixes at ``bad``."""
    rng = np.random.default_rng(seed)
    K = np.array([[800.0, 0, 399.5], [0, 800.0, 299.5], [0, 0, 1]])
    cams, truth = [], []
    k = 0
    for line in range(n_lines):
        for j in range(per_line):
            x = (j if line % 2 == 0 else per_line - 1 - j) * 25.0 - 87.5
            y = line * 40.0 - 40.0
            C = np.array([x, y, alt + rng.normal(0, 1.0)])
            R = _rot(rng.normal(size=3), rng.uniform(0, 2.0)) @ np.diag([1.0, -1.0, -1.0])  # ~nadir
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, -R @ C
            cams.append({"name": f"IMG_{k:03d}.JPG", "K": K, "cam_from_world": T, "width": 800, "height": 600})
            truth.append(C)
            k += 1
    ground = np.c_[rng.uniform(-150, 150, (3000, 2)), rng.normal(0, 0.05, 3000)]
    roofs = np.c_[rng.uniform(-100, 100, (600, 2)), rng.uniform(5, 20, 600)]
    rec = reconstruction_from_poses(cams, np.concatenate([ground, roofs]))
    # the SfM frame: an arbitrary similarity of the truth
    sim = pycolmap.Sim3d(0.037, pycolmap.Rotation3d(_rot([0.3, -1.0, 0.5], 70.0)), np.array([3.0, -1.0, 2.0]))
    rec.transform(sim)
    truth_utm = np.array(truth) + ORIGIN_UTM
    n = len(truth)
    gps_utm = truth_utm + np.c_[rng.normal(0, 1.0, (n, 2)), np.linspace(-drift_m / 2, drift_m / 2, n)]
    for b in bad:  # wrong by 20-60 m in a random direction
        a = rng.uniform(0, 2 * np.pi)
        gps_utm[b, :2] += rng.uniform(20, 60) * np.array([np.cos(a), np.sin(a)])
    to_ll = Transformer.from_crs(f"EPSG:{EPSG}", "EPSG:4326", always_xy=True)
    lon, lat = to_ll.transform(gps_utm[:, 0], gps_utm[:, 1])
    gps = {c["name"]: GpsFix(float(la), float(lo), float(z)) for c, la, lo, z in zip(cams, lat, lon, gps_utm[:, 2])}
    return rec, gps, dict(zip((c["name"] for c in cams), truth_utm))


def test_utm_zone_from_gps():
    assert utm_epsg(46.84, -91.99) == 32615  # Brighton Beach, Duluth MN (the real photos)
    assert utm_epsg(50.82, -0.14) == 32630  # Brighton, UK: just west of the meridian
    assert utm_epsg(50.82, 0.10) == 32631
    assert utm_epsg(-33.9, 151.2) == 32756  # Sydney: southern hemisphere
    assert utm_epsg(60.0, 5.0) == 32632  # Norway's widened zone
    fixes = [GpsFix(46.84, -91.99, 200.0), GpsFix(46.84, -91.99, None)]
    utm = gps_to_utm(fixes, 32615)
    assert 500000 < utm[0, 0] < 600000 and 5180000 < utm[0, 1] < 5200000
    assert utm[0, 2] == 200.0 and np.isnan(utm[1, 2])


def test_camera_centres_within_1m_despite_drift_and_a_bad_fix():
    rec, gps, truth = survey()
    georef = georegister(rec, gps)
    assert georef.crs == f"EPSG:{EPSG}"
    assert all(isinstance(v, int) for v in georef.offset)
    assert georef.details["outliers"] == ["IMG_005.JPG"]
    assert georef.residual_m < 1.5
    offset = np.array(georef.offset, float)
    errs = []
    for im in rec.images.values():
        T = np.eye(4)
        T[:3] = im.cam_from_world().matrix()
        errs.append(np.linalg.norm(camera_centre(T) + offset - truth[im.name]))
    assert max(errs) < 1.0
    # nadir stays nadir, the ground stays level
    assert georef.details["median_off_nadir_deg"] < 2.5
    assert georef.details["ground_tilt_deg"] < 0.5
    assert georef.details["gps_altitude_spread_m"] > 40  # the drift is seen and reported


def test_plain_least_squares_sim3_is_tilted_by_the_same_drift():
    """The trap in formats.md, reproduced: this is why georegister does not do this."""
    rec, gps, _ = survey(bad=())
    names = sorted(gps)
    src = np.array([rec.find_image_with_name(n).projection_center() for n in names])
    tgt = gps_to_utm([gps[n] for n in names], EPSG) - ORIGIN_UTM
    sim = pycolmap.estimate_sim3d(src, tgt)
    down = np.array([rec.find_image_with_name(n).viewing_direction() for n in names]) @ sim.rotation.matrix().T
    tilt = np.degrees(np.arccos(-np.median(down[:, 2])))
    assert tilt > 8.0


def test_no_gps_keeps_colmap_frame(tmp_path):
    rec, _, _ = survey()
    before = rec.find_image_with_name("IMG_000.JPG").projection_center()
    georef = georegister(rec, {})
    assert georef.crs is None and georef.method == "none"
    np.testing.assert_array_equal(rec.find_image_with_name("IMG_000.JPG").projection_center(), before)
    write_georef(tmp_path / "georef.json", georef)
    back = read_georef(tmp_path / "georef.json")
    assert back.crs is None and back.offset == [0, 0, 0]


def test_mostly_wrong_gps_is_rejected():
    rec, gps, _ = survey(bad=tuple(range(0, 24, 2)) + (1, 3, 5))
    before = rec.find_image_with_name("IMG_000.JPG").projection_center()
    georef = georegister(rec, gps, GeorefOptions(max_error_m=3.0))
    assert georef.crs is None and "agree" in georef.details["reason"]
    np.testing.assert_array_equal(rec.find_image_with_name("IMG_000.JPG").projection_center(), before)


def test_georef_json_round_trip(tmp_path):
    g = Georef("EPSG:32615", [576705, 5188171, 0], "gps-ransac-2d-levelled", 0.4, {"n_gps": 18})
    write_georef(tmp_path / "georef.json", g)
    back = read_georef(tmp_path / "georef.json")
    assert (back.crs, back.offset, back.method, back.residual_m, back.details) == (
        g.crs, g.offset, g.method, g.residual_m, g.details)
    (tmp_path / "bad.json").write_text("{")
    from sdlmvs_colmap.errors import SdlmvsError
    with pytest.raises(SdlmvsError, match="not a valid georef.json"):
        read_georef(tmp_path / "bad.json")
