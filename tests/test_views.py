"""View selection on a synthetic nadir flight: sources are the geometric neighbours."""
import numpy as np
import pytest

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.geometry import camera_centre
from sdlmvs_colmap.sfm import reconstruction_from_poses
from sdlmvs_colmap.views import ViewOptions, select_views

ALONG, ACROSS, ALT = 25.0, 50.0, 100.0  # footprint 100 m x 75 m: along-track overlap dominates


def nadir(C):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = -T[:3, :3] @ np.asarray(C, float)
    return T


@pytest.fixture(scope="module")
def flight():
    rng = np.random.default_rng(0)
    K = np.array([[800.0, 0, 399.5], [0, 800.0, 299.5], [0, 0, 1]])
    cams, grid = [], {}
    for line in range(3):
        for j in range(7):
            name = f"L{line}_{j}.jpg"
            grid[name] = (line, j)
            cams.append({"name": name, "K": K, "cam_from_world": nadir((j * ALONG, line * ACROSS, ALT)),
                         "width": 800, "height": 600})
    # a second photo from the same spot as L1_3: shares everything, but has no parallax
    cams.append({"name": "L1_3_dup.jpg", "K": K, "cam_from_world": nadir((3 * ALONG, ACROSS, ALT)),
                 "width": 800, "height": 600})
    pts = np.c_[rng.uniform(-60, 6 * ALONG + 60, 12000), rng.uniform(-45, 2 * ACROSS + 45, 12000),
                rng.normal(0, 2.0, 12000)]
    return reconstruction_from_poses(cams, pts), grid


def test_sources_are_the_along_track_neighbours(flight):
    rec, grid = flight
    sel = select_views(rec, ViewOptions(num_views=5))
    for name, (line, j) in grid.items():
        if not 2 <= j <= 4 or line == 1:  # line 1 holds the duplicate photo (tested below)
            continue
        # overlap areas: +-1 along 5625 m2, +-2 along 3750 m2, across 2500 m2
        expected = {f"L{line}_{j + d}.jpg" for d in (-2, -1, 1, 2)}
        assert set(sel[name].sources) == expected, name
        assert set(sel[name].sources[:2]) == {f"L{line}_{j - 1}.jpg", f"L{line}_{j + 1}.jpg"}
        assert sel[name].scores == sorted(sel[name].scores, reverse=True)
    three = select_views(rec, ViewOptions(num_views=3))
    assert set(three["L0_3.jpg"].sources) == {"L0_2.jpg", "L0_4.jpg"}


def test_pairs_without_parallax_are_dropped(flight):
    rec, _ = flight
    sel = select_views(rec, ViewOptions(num_views=5))
    assert "L1_3_dup.jpg" not in sel["L1_3.jpg"].sources
    assert "L1_3.jpg" not in sel["L1_3_dup.jpg"].sources
    # with the angle test off, the duplicate shares the most points and wins
    sel0 = select_views(rec, ViewOptions(num_views=5, min_triangulation_angle_deg=0.0))
    assert sel0["L1_3.jpg"].sources[0] == "L1_3_dup.jpg"


def test_depth_range_brackets_the_scene(flight):
    rec, _ = flight
    for s in select_views(rec).values():
        assert not s.fallback
        # 1st/99th percentile of depths 100 +- 2 m (about 95.3 / 104.7), widened x0.75 / x1.25
        assert s.depth_min == pytest.approx(0.75 * 95.3, abs=1.0)
        assert s.depth_max == pytest.approx(1.25 * 104.7, abs=1.2)


def test_two_view_false_matches_far_below_the_ground_do_not_stretch_the_range(flight):
    """3 % of an image's points are two-view tracks 300-500 m below the ground (repetitive
    texture): the range stays the scene's, set by the points seen in three or more images."""
    import pycolmap

    rec = pycolmap.Reconstruction(flight[0])  # copy
    ref = rec.find_image_with_name("L0_3.jpg")
    rng = np.random.default_rng(2)
    before = select_views(rec)["L0_3.jpg"]
    # turn 3 % of the reference's points into two-view tracks (reference + one more image)
    # far below the ground, as false matches on the epipolar line triangulate
    pids = [p.point3D_id for p in ref.points2D if p.has_point3D()]
    for pid in rng.choice(pids, int(0.03 * len(pids)), replace=False):
        pt = rec.points3D[int(pid)]
        elems = [(e.image_id, e.point2D_idx) for e in pt.track.elements]
        keep = [e for e in elems if e[0] == ref.image_id][:1] + [e for e in elems if e[0] != ref.image_id][:1]
        for e in elems:
            if e not in keep:
                rec.delete_observation(*e)
        C = ref.projection_center()
        rec.points3D[int(pid)].xyz = C + rng.uniform(4, 6) * (rec.points3D[int(pid)].xyz - C)
    polluted = select_views(rec, ViewOptions(range_min_track=2))["L0_3.jpg"]
    assert polluted.depth_max > 3 * before.depth_max  # what every point would give
    robust = select_views(rec)["L0_3.jpg"]
    assert robust.depth_max == pytest.approx(before.depth_max, rel=0.02)
    assert robust.depth_min == pytest.approx(before.depth_min, rel=0.02)


def test_image_with_few_points_borrows_its_neighbours_range(flight):
    import pycolmap

    rec = pycolmap.Reconstruction(flight[0])  # copy
    im = rec.find_image_with_name("L2_6.jpg")
    observed = [i for i, p in enumerate(im.points2D) if p.has_point3D()]
    for idx in observed[10:]:
        rec.delete_observation(im.image_id, idx)
    sel = select_views(rec, ViewOptions(num_views=3, min_points=20))
    s = sel["L2_6.jpg"]
    assert s.fallback and s.n_points == 10 and s.sources
    lo = min(sel[n].depth_min for n in s.sources)
    hi = max(sel[n].depth_max for n in s.sources)
    assert (s.depth_min, s.depth_max) == (lo, hi)
    assert s.slab[3:] == (min(sel[n].slab[3] for n in s.sources), max(sel[n].slab[4] for n in s.sources))


def test_bad_view_count_is_a_user_error(flight):
    with pytest.raises(SdlmvsError, match="at least 2"):
        select_views(flight[0], ViewOptions(num_views=1))


def _tilted(C, pitch_deg):
    """A camera at C looking down, pitched forward (towards +x) by ``pitch_deg``."""
    a = np.radians(pitch_deg)
    R_down = np.diag([1.0, -1.0, -1.0])
    tilt = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # about camera y
    T = np.eye(4)
    T[:3, :3] = tilt.T @ R_down
    T[:3, 3] = -T[:3, :3] @ np.asarray(C, float)
    return T


def test_oblique_sources_tilted_the_same_way_are_preferred():
    """An oblique reference: a source tilted the other way that shares more points ranks
    below one tilted alike; nadir-only selection (the whole suite above) is unchanged."""
    rng = np.random.default_rng(1)
    K = np.array([[800.0, 0, 399.5], [0, 800.0, 299.5], [0, 0, 1]])
    cams = [{"name": n, "K": K, "cam_from_world": T, "width": 800, "height": 600} for n, T in [
        ("ref.jpg", _tilted((0, 0, ALT), 30)),
        ("same.jpg", _tilted((20, 0, ALT), 30)),        # 20 m further on, tilted alike
        ("facing.jpg", _tilted((115, 0, ALT), -30)),     # looks back at the same ground
    ]]
    pts = np.c_[rng.uniform(0, 120, 20000), rng.uniform(-40, 40, 20000), rng.normal(0, 1.0, 20000)]
    rec = reconstruction_from_poses(cams, pts)
    flat = select_views(rec, ViewOptions(num_views=2, axis_angle_sigma_deg=1e9))  # shared points alone
    sel = select_views(rec, ViewOptions(num_views=2))
    assert flat["ref.jpg"].sources == ["facing.jpg"]  # the count alone picks the opposite tilt
    assert sel["ref.jpg"].sources == ["same.jpg"]


def test_scene_slab_of_a_sloping_survey():
    """Tie points on ground sloping 10 degrees with 2 % false matches far below it: the slab's
    normal is the terrain's (towards the cameras), and it spans the reference's heights."""
    from sdlmvs_colmap.views import scene_normal

    rng = np.random.default_rng(3)
    slope = np.tan(np.radians(10.0))
    K = np.array([[800.0, 0, 399.5], [0, 800.0, 299.5], [0, 0, 1]])
    cams = [{"name": f"c{i}.jpg", "K": K, "cam_from_world": _tilted((x, 0, ALT + slope * x), 30),
             "width": 800, "height": 600} for i, x in enumerate((0.0, 20.0, 40.0))]
    xy = np.c_[rng.uniform(-20, 160, 20000), rng.uniform(-60, 60, 20000)]
    z = slope * xy[:, 0] + rng.uniform(0, 12, len(xy))  # buildings up to 12 m
    z[:400] -= rng.uniform(200, 400, 400)
    pts = np.c_[xy, z]
    true_n = np.array([-slope, 0, 1]) / np.hypot(slope, 1)
    n = scene_normal(pts, np.array([camera_centre(c["cam_from_world"]) for c in cams]), 0.1)
    assert np.degrees(np.arccos(n @ true_n)) < 1.0
    rec = reconstruction_from_poses(cams, pts)
    s = select_views(rec, ViewOptions(num_views=2))["c0.jpg"]
    assert np.degrees(np.arccos(np.dot(s.slab[:3], true_n))) < 3.0  # fitted to the points they see
    lo, hi = s.slab[3:]
    # the scene is 0-12 m above the ground; the false matches (200-400 m below) are left out
    assert -30 < lo < -1 and 20 < hi < 50
    assert select_views(rec, ViewOptions(num_views=2, slab=False))["c0.jpg"].slab is None
    # a blob is no slab
    blob = rng.normal(0, 30, (5000, 3))
    assert scene_normal(blob, np.array([[0.0, 0, 100]]), 0.1) is None


def test_slab_depth_range_is_exact_and_only_narrows():
    """Oblique camera over the slab 0 <= z <= 10: every pixel's range is where its ray is inside
    the slab (clipped to the image's range); rays above the horizon keep the image's range."""
    from sdlmvs_colmap.geometry import slab_depth_range

    K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
    T = _tilted((0, 0, 50.0), 70)  # the top rows look above the horizon
    near, far = slab_depth_range(K, T, (0, 0, 1, 0.0, 10.0), (100, 80), (20.0, 400.0))
    assert near.shape == far.shape == (80, 100) and near.dtype == np.float32
    assert (near >= 20.0).all() and (far <= 400.0).all() and (far > near).all()
    u, v = np.meshgrid(np.arange(100.0), np.arange(80.0))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ T[:3, :3]  # world, per unit z
    C = camera_centre(T)
    down = rays[..., 2] < 0
    exact_near = (10.0 - C[2]) / rays[..., 2]
    exact_far = (0.0 - C[2]) / rays[..., 2]
    inside = down & (exact_near >= 20) & (exact_far <= 400)
    assert inside.mean() > 0.3
    np.testing.assert_allclose(near[inside], exact_near[inside], rtol=1e-5)
    np.testing.assert_allclose(far[inside], exact_far[inside], rtol=1e-5)
    assert (~down).any() and (near[~down] == 20.0).all() and (far[~down] == 400.0).all()
    assert (far - near)[inside].mean() < 0.5 * (400 - 20)
    lo, hi = slab_depth_range(K, T, None, (100, 80), (20.0, 400.0))  # no slab: the image's range
    assert (lo == 20.0).all() and (hi == 400.0).all() and lo.shape == (80, 100)


def test_sources_fill_in_what_the_first_picks_miss():
    """The second source covers the reference's other half rather than repeating the first;
    coverage_decay=1 is COLMAP's plain shared-point ranking."""
    from sdlmvs_colmap.views import _pick_sources

    own = np.arange(100)
    shared = {(0, 1): np.arange(60), (0, 2): np.arange(55), (0, 3): np.arange(60, 100)}
    scores = {1: 60.0, 2: 55.0, 3: 40.0}
    picked = _pick_sources(0, scores, shared, own, ViewOptions(num_views=3))
    assert [j for j, _ in picked] == [1, 3] and [s for _, s in picked] == [60.0, 40.0]
    plain = _pick_sources(0, scores, shared, own, ViewOptions(num_views=3, coverage_decay=1.0))
    assert [j for j, _ in plain] == [1, 2]
    # the axis weight still counts: a complementary source tilted away scores less
    picked = _pick_sources(0, {1: 60.0, 2: 55.0, 3: 40.0 * 0.1}, shared, own, ViewOptions(num_views=3))
    assert [j for j, _ in picked] == [1, 2]
