"""Georegistration maths on synthetic survey flights: drifting GPS altitude, sloping terrain,
terrain following, gimbal tags, GCPs, no GPS."""
import numpy as np
import pycolmap
import pytest
from pyproj import Transformer

from sdlmvs_colmap.gcp import GcpSet, GroundControlPoint
from sdlmvs_colmap.geometry import camera_centre, project
from sdlmvs_colmap.georef import (Georef, GeorefOptions, gimbal_angles, gimbal_axes, gimbal_gravity, georegister,
                                  gps_to_utm, read_georef, similarity_3d, utm_epsg, write_georef)
from sdlmvs_colmap.images import CaptureMeta, GpsFix
from sdlmvs_colmap.sfm import reconstruction_from_poses

EPSG = 32615
ORIGIN_UTM = np.array([576705.3, 5188171.8, 180.0])  # near Brighton Beach, Duluth (zone 15N)


def _rot(axis, deg):
    return pycolmap.Rotation3d(np.radians(deg) * np.asarray(axis, float) / np.linalg.norm(axis)).matrix()


def survey(seed=0, n_lines=3, per_line=8, alt=100.0, drift_m=50.0, bad=(5,), slope_deg=0.0, follow=False,
           sigma_h=1.0, sigma_v=0.0, jitter_deg=2.0, oblique_deg=0.0, gimbal_sigma_deg=None, gcps=0):
    """A lawnmower flight over a town (local ENU = UTM - ORIGIN_UTM), seen by SfM in an
    arbitrary similarity frame; GPS with ``sigma_h`` horizontal noise, ``sigma_v`` vertical
    noise, a linear altitude drift of ``drift_m`` from start to end (zero at mid-flight) and
    grossly wrong fixes at ``bad``. The ground rises by ``slope_deg`` towards the north-east;
    ``follow``: the cameras fly ``alt`` above it (terrain following), else at one altitude.
    ``oblique_deg`` tilts every camera in turn forward/right/back/left; ``gimbal_sigma_deg``
    adds DJI gimbal tags with that noise; ``gcps`` ground points come back with pixel
    observations. Returns (rec, {name: CaptureMeta}, {name: true UTM centre}, gcp list)."""
    rng = np.random.default_rng(seed)
    K = np.array([[800.0, 0, 399.5], [0, 800.0, 299.5], [0, 0, 1]])
    g = np.tan(np.radians(slope_deg)) / np.sqrt(2)

    def ground(x, y):
        return g * (x + y)

    cams, truth, gimbal = [], [], []
    k = 0
    for line in range(n_lines):
        for j in range(per_line):
            x = (j if line % 2 == 0 else per_line - 1 - j) * 25.0 - 87.5
            y = line * 40.0 - 40.0
            C = np.array([x, y, alt + (ground(x, y) if follow else 0.0) + rng.normal(0, 0.3)])
            R = _rot(rng.normal(size=3), rng.uniform(0, jitter_deg)) @ np.diag([1.0, -1.0, -1.0])  # ~nadir
            if oblique_deg:
                R = R @ _rot([1, 0, 0] if k % 2 else [0, 1, 0], oblique_deg * (1 if k % 4 < 2 else -1)).T
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, -R @ C
            cams.append({"name": f"IMG_{k:03d}.JPG", "K": K, "cam_from_world": T, "width": 800, "height": 600})
            truth.append(C)
            if gimbal_sigma_deg is not None:
                gimbal.append(np.array(gimbal_angles(R)) + rng.normal(0, gimbal_sigma_deg, 3))
            k += 1
    xy = rng.uniform(-150, 150, (3000, 2))
    ground_pts = np.c_[xy, ground(xy[:, 0], xy[:, 1]) + rng.normal(0, 0.05, 3000)]
    rxy = rng.uniform(-100, 100, (600, 2))
    roofs = np.c_[rxy, ground(rxy[:, 0], rxy[:, 1]) + rng.uniform(5, 20, 600)]
    gxy = rng.uniform(-70, 70, (gcps, 2))
    gcp_local = np.c_[gxy, ground(gxy[:, 0], gxy[:, 1])]
    rec = reconstruction_from_poses(cams, np.concatenate([ground_pts, roofs]))
    # the SfM frame: an arbitrary similarity of the truth
    sim = pycolmap.Sim3d(0.037, pycolmap.Rotation3d(_rot([0.3, -1.0, 0.5], 70.0)), np.array([3.0, -1.0, 2.0]))
    rec.transform(sim)
    truth_utm = np.array(truth) + ORIGIN_UTM
    n = len(truth)
    gps_utm = truth_utm + np.c_[rng.normal(0, sigma_h, (n, 2)),
                                np.linspace(-drift_m / 2, drift_m / 2, n) + rng.normal(0, sigma_v, n)]
    for b in bad:  # wrong by 20-60 m in a random direction
        a = rng.uniform(0, 2 * np.pi)
        gps_utm[b, :2] += rng.uniform(20, 60) * np.array([np.cos(a), np.sin(a)])
    to_ll = Transformer.from_crs(f"EPSG:{EPSG}", "EPSG:4326", always_xy=True)
    lon, lat = to_ll.transform(gps_utm[:, 0], gps_utm[:, 1])
    meta = {c["name"]: CaptureMeta(gps=GpsFix(float(la), float(lo), float(z)), time=3.0 * i,
                                   gimbal_ypr_deg=tuple(gimbal[i]) if gimbal else None)
            for i, (c, la, lo, z) in enumerate(zip(cams, lat, lon, gps_utm[:, 2]))}
    observed = []
    for j, X in enumerate(gcp_local):
        obs = []
        for c in cams:
            u, v, z = (a[0] for a in project(X[None], K, c["cam_from_world"]))
            if z > 0 and 10 < u < 790 and 10 < v < 590:
                obs.append((c["name"], float(u + 0.5 + rng.normal(0, 0.3)), float(v + 0.5 + rng.normal(0, 0.3))))
        observed.append(GroundControlPoint(f"G{j}", X + ORIGIN_UTM, obs))
    return rec, meta, dict(zip((c["name"] for c in cams), truth_utm)), observed


def tilt_error_deg(rec, georef, truth) -> float:
    """Angle between the registered model's vertical and the true one (camera centres)."""
    names = sorted(truth)
    est = np.array([rec.find_image_with_name(n).projection_center() for n in names]) + georef.offset
    _, R, _ = similarity_3d(est, np.array([truth[n] for n in names]))
    return float(np.degrees(np.arccos(np.clip((R @ [0, 0, 1.0])[2], -1, 1))))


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
    rec, gps, truth, _ = survey()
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
    # nadir stays nadir, the drifting altitude stays level
    assert georef.details["median_off_nadir_deg"] < 2.5
    assert tilt_error_deg(rec, georef, truth) < 0.2
    assert georef.details["ground_slope_deg"] < 0.5
    assert georef.details["gps_altitude_spread_m"] > 40  # the drift is seen and reported
    assert "nadir" in georef.details["sources_used"] and georef.details["tilt_sigma_deg"] < 0.3


def test_a_forced_crs_registers_in_the_neighbouring_zone():
    """Split-merge forces the flight's zone on every block: a block in the next zone must
    still come out right, in the forced CRS (centres then agree with pyproj's projection)."""
    import pyproj

    rec, gps, truth, _ = survey()
    zone = int(EPSG) % 100
    other = int(EPSG) + (1 if zone < 60 else -1)
    georef = georegister(rec, gps, GeorefOptions(crs=f"EPSG:{other}"))
    assert georef.crs == f"EPSG:{other}"
    to_other = pyproj.Transformer.from_crs(f"EPSG:{EPSG}", f"EPSG:{other}", always_xy=True)
    offset = np.array(georef.offset, float)
    errs = []
    for im in rec.images.values():
        if im.name == "IMG_005.JPG":  # the survey's wild fix
            continue
        T = np.eye(4)
        T[:3] = im.cam_from_world().matrix()
        x, y = to_other.transform(*truth[im.name][:2])
        errs.append(np.linalg.norm((camera_centre(T) + offset)[:2] - (x, y)))
    assert max(errs) < 1.5


def test_relative_altitude_checks_the_depth_scale(caplog):
    """XMP RelativeAltitude (above take-off at ground level) vs the model's height above its
    median ground: agree on a right model; a 15 % disagreement (what a focal length off by
    15 % does to a nadir model) is reported and warned about."""
    import dataclasses
    import logging

    rec, gps, truth, _ = survey(drift_m=0.0)
    agl = 100.0  # survey(): cameras at 100 m over flat ground at 0 (plus roofs)
    right = {n: dataclasses.replace(m, relative_alt=agl) for n, m in gps.items()}
    check = georegister(rec, right).details["agl_check"]
    assert check["relative_altitude_m"] == agl and abs(check["ratio"] - 1) < 0.02
    rec, gps, truth, _ = survey(drift_m=0.0)
    wrong = {n: dataclasses.replace(m, relative_alt=agl / 1.15) for n, m in gps.items()}
    with caplog.at_level(logging.WARNING, logger="sdlmvs_colmap"):
        check = georegister(rec, wrong).details["agl_check"]
    assert check["ratio"] == pytest.approx(1.15, abs=0.03)
    assert any("RelativeAltitude" in r.message and "+15 %" in r.message for r in caplog.records)


def test_focal_from_relative_altitude_undoes_a_wrong_self_calibration():
    """A nadir model bundle-adjusted with its focal length 15 % too long (what nadir
    self-calibration can drift to) flies too high above its ground; the opt-in correction
    brings the height above ground back to RelativeAltitude's, and the focal length most of
    the way back (the jittered attitudes and roofs make focal and depth scale not quite one
    unknown, so BA had absorbed part of the error in the poses)."""
    import dataclasses

    import pycolmap

    from sdlmvs_colmap.sfm import focal_from_relative_altitude

    rec, gps, truth, _ = survey(drift_m=0.0)
    meta = {n: dataclasses.replace(m, relative_alt=100.0) for n, m in gps.items()}  # take-off at ground level
    cam = rec.cameras[1]
    f_true = cam.params[0]
    for c in rec.cameras.values():
        c.params = [c.params[0] * 1.15, *c.params[1:]]
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = False
    pycolmap.bundle_adjustment(rec, ba)  # the structure follows the wrong focal length
    wrong = georegister(rec, meta)
    assert wrong.details["agl_check"]["ratio"] > 1.05
    fixed = focal_from_relative_altitude(rec, meta, GeorefOptions(), None, wrong)
    assert abs(fixed.details["agl_check"]["ratio"] - 1) < 0.01
    f_after = np.array([c.params[0] for c in rec.cameras.values()])
    assert np.all(np.abs(f_after / f_true - 1) < 0.06)  # from +15 %
    # no RelativeAltitude: nothing changes
    assert focal_from_relative_altitude(rec, gps, GeorefOptions(), None, georegister(rec, gps)).details.get(
        "focal_from_relative_altitude") is None


def test_drifting_altitude_random_walk_stays_level():
    """Drift that is not linear in time (a random walk of 3 m per photo): the altitudes' own
    drift term cannot absorb it; their weight drops and the images keep the model level."""
    rec, meta, truth, _ = survey(seed=3, drift_m=0.0, bad=())
    rng = np.random.default_rng(1)
    walk = np.cumsum(rng.normal(0, 3.0, len(meta)))
    meta = {n: CaptureMeta(gps=GpsFix(m.gps.lat, m.gps.lon, m.gps.alt + w), time=m.time)
            for (n, m), w in zip(meta.items(), walk)}
    georef = georegister(rec, meta)
    assert tilt_error_deg(rec, georef, truth) < 0.25
    assert georef.details["sources"]["gps_v"]["sigma"] > 1.5  # estimated from the walk, not assumed


def test_sloping_terrain_following_flight_is_not_levelled_on_its_ground():
    """8 deg slope, cameras following it, consumer GPS (2 m / 4 m): neither the ground plane nor
    the camera plane is horizontal here; the nadir views and the GPS are."""
    rec, meta, truth, _ = survey(seed=1, slope_deg=8.0, follow=True, drift_m=0.0, bad=(), sigma_h=2.0,
                                 sigma_v=4.0, jitter_deg=1.0)
    georef = georegister(rec, meta)
    assert georef.crs == f"EPSG:{EPSG}"
    assert georef.details["camera_plane_used"] is False
    assert 7.0 < georef.details["ground_slope_deg"] < 9.0
    assert tilt_error_deg(rec, georef, truth) < 0.3


def test_constant_altitude_flight_over_a_slope_uses_its_camera_plane():
    rec, meta, truth, _ = survey(seed=2, slope_deg=6.0, drift_m=0.0, bad=(), sigma_h=2.0, sigma_v=4.0,
                                 jitter_deg=3.0)
    georef = georegister(rec, meta)
    assert georef.details["camera_plane_used"] is True
    assert tilt_error_deg(rec, georef, truth) < 0.15


def test_gimbal_tags_level_an_oblique_flight():
    """30 deg oblique cameras (no nadir prior possible) with DJI gimbal tags (0.3 deg noise)."""
    rec, meta, truth, _ = survey(seed=4, slope_deg=5.0, follow=True, drift_m=30.0, bad=(), sigma_h=2.0,
                                 sigma_v=4.0, oblique_deg=30.0, gimbal_sigma_deg=0.3)
    georef = georegister(rec, meta)
    assert "gimbal" in georef.details["sources_used"] and "nadir" not in georef.details["sources_used"]
    assert georef.details["median_off_nadir_deg"] > 25
    assert tilt_error_deg(rec, georef, truth) < 0.15


def test_gimbal_convention_round_trip():
    assert np.allclose(gimbal_gravity(123.0, -90.0, 0.0), [0, 0, 1], atol=1e-12)  # nadir: down = +z
    axes = gimbal_axes(30.0, -90.0, 0.0)
    assert np.allclose(-axes[1], [np.sin(np.radians(30)), np.cos(np.radians(30)), 0], atol=1e-12)  # top = yaw
    for ypr in [(10.0, -60.0, 2.0), (200.0, -89.0, -1.5), (359.0, -30.0, 0.5)]:
        assert np.allclose(gimbal_angles(gimbal_axes(*ypr)), ypr, atol=1e-9)
        assert np.allclose(gimbal_axes(*ypr) @ gimbal_axes(*ypr).T, np.eye(3), atol=1e-12)


def test_gcps_alone_register_the_model_and_checkpoints_are_reported():
    rec, meta, truth, gcps = survey(seed=5, slope_deg=4.0, gcps=8, bad=())
    gcp_set = GcpSet(f"EPSG:{EPSG}", gcps)
    checkpoints = ("G1", "G4")
    georef = georegister(rec, {}, GeorefOptions(checkpoints=checkpoints), gcp_set)
    assert georef.crs == f"EPSG:{EPSG}" and georef.details["n_gcp"] == 6
    assert sorted(r["name"] for r in georef.details["checkpoints"]) == list(checkpoints)
    cp = georef.details["checkpoint_rms_m"]
    # 0.3 px marking noise at 12.5 cm / px: centimetres
    assert cp["horizontal"] < 0.1 and cp["vertical"] < 0.2
    assert tilt_error_deg(rec, georef, truth) < 0.2
    errs = [np.linalg.norm(rec.find_image_with_name(n).projection_center() + georef.offset - truth[n]) for n in truth]
    assert max(errs) < 0.3


def test_plain_least_squares_sim3_is_tilted_by_the_same_drift():
    """The trap in formats.md, reproduced: this is why georegister does not do this."""
    rec, meta, _, _ = survey(bad=())
    names = sorted(meta)
    src = np.array([rec.find_image_with_name(n).projection_center() for n in names])
    tgt = gps_to_utm([meta[n].gps for n in names], EPSG) - ORIGIN_UTM
    sim = pycolmap.estimate_sim3d(src, tgt)
    down = np.array([rec.find_image_with_name(n).viewing_direction() for n in names]) @ sim.rotation.matrix().T
    tilt = np.degrees(np.arccos(-np.median(down[:, 2])))
    assert tilt > 8.0


def _levelled(rec) -> float:
    views = np.array([im.viewing_direction() for im in rec.images.values()])
    return float(np.degrees(np.arccos(np.clip(-np.mean(views, 0)[2] / np.linalg.norm(np.mean(views, 0)), -1, 1))))


def test_no_gps_gives_a_local_levelled_frame(tmp_path):
    rec, _, _, _ = survey()
    a, b = (rec.find_image_with_name(n).projection_center() for n in ("IMG_000.JPG", "IMG_001.JPG"))
    georef = georegister(rec, {})
    assert georef.crs is None and georef.details["frame"] == "local-levelled"
    assert _levelled(rec) < 1.0  # nadir views point down again
    a2, b2 = (rec.find_image_with_name(n).projection_center() for n in ("IMG_000.JPG", "IMG_001.JPG"))
    assert np.isclose(np.linalg.norm(a2 - b2), np.linalg.norm(a - b))  # COLMAP's scale is kept
    write_georef(tmp_path / "georef.json", georef)
    back = read_georef(tmp_path / "georef.json")
    assert back.crs is None and back.offset == [0, 0, 0] and back.details["frame"] == "local-levelled"


def test_mostly_wrong_gps_is_not_used():
    rec, meta, _, _ = survey(bad=tuple(range(0, 24, 2)) + (1, 3, 5, 7, 9, 11, 13))
    georef = georegister(rec, meta)
    assert georef.crs is None and georef.details["frame"] == "local-levelled"
    assert "agree" in georef.details["reason"] or "fit" in georef.details["reason"]
    assert _levelled(rec) < 1.0


def test_georef_json_round_trip(tmp_path):
    g = Georef("EPSG:32615", [576705, 5188171, 0], "joint-gps_h+gps_v+nadir", 0.4, {"n_gps": 18})
    write_georef(tmp_path / "georef.json", g)
    back = read_georef(tmp_path / "georef.json")
    assert (back.crs, back.offset, back.method, back.residual_m, back.details) == (
        g.crs, g.offset, g.method, g.residual_m, g.details)
    (tmp_path / "bad.json").write_text("{")
    from sdlmvs_colmap.errors import SdlmvsError
    with pytest.raises(SdlmvsError, match="not a valid georef.json"):
        read_georef(tmp_path / "bad.json")
