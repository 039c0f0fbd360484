"""Fusion: geometric consistency on exact depth maps, attributes, PLY and LAZ outputs."""
import shutil
import subprocess
import sys

import laspy
import numpy as np
import open3d as o3d
import pytest

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.fusion import (FusionOptions, _Cam, fuse, fuse_points, quad_samples, read_ply, read_reliable_depth,
                                  remove_outliers)
from sdlmvs_colmap.io.colmap_bin import read_array, write_array
from sdlmvs_colmap.workspace import open_workspace

from _dense_fixture import BOX, EPSG, OFFSET, gt_height, write_dense_workspace


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return write_dense_workspace(tmp_path_factory.mktemp("ws"))


def _on_surface(points, tol=1e-3):
    """Fraction of points on the roof or ground (walls: x or y on a box side and 0 < z < h)."""
    x, y, z = points.xyz.T
    top = np.abs(z - gt_height(x, y)) < tol
    x0, y0, x1, y1, h = BOX
    side = (np.minimum.reduce([abs(x - x0), abs(x - x1), abs(y - y0), abs(y - y1)]) < tol) & (z > -tol) & (z < h + tol)
    return np.mean(top | side)


def test_exact_depth_maps_fuse_onto_the_surface(ws):
    pts = fuse_points(ws, FusionOptions(min_views=3, seeing="all"))
    assert len(pts) > 20000
    assert _on_surface(pts) > 0.999
    assert pts.n_views.min() >= 3
    roof = np.abs(pts.xyz[:, 2] - BOX[4]) < 1e-3
    np.testing.assert_array_equal(pts.rgb[roof][:, 0], 200)  # the roof's red, from the images
    assert np.all(pts.normal[roof] @ [0, 0, 1] > 0.999)  # world normals of the roof point up
    # Nadir cameras: the world ray at camera-z 1 has |r_z| = 1, so sigma_z = sigma_d = 0.05.
    np.testing.assert_allclose(pts.sigma, 0.05, atol=1e-6)
    np.testing.assert_allclose(pts.confidence, 0.9, atol=1e-6)


def test_used_pixels_are_not_fused_twice(ws):
    pts = fuse_points(ws, FusionOptions(emit_once=True))
    assert pts.primary.all()
    n_pixels = 6 * 160 * 120
    # The 6 views overlap heavily: without the used masks every pixel would come back.
    assert len(pts) < 0.5 * n_pixels
    # Nearly no two points within 1 cm of each other.
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.xyz))
    down = pcd.voxel_down_sample(0.01)
    assert len(down.points) > 0.95 * len(pts)


def test_every_view_emits_its_own_samples_without_emit_once(ws):
    once = fuse_points(ws, FusionOptions(seeing="all", emit_once=True))
    every = fuse_points(ws, FusionOptions(seeing="all", emit_once=False))
    assert len(every) > 2 * len(once)
    assert _on_surface(every) > 0.999
    # The primary points are exactly the emit-once cloud; the rest are further samples.
    first = every.primaries()
    np.testing.assert_array_equal(first.xyz, once.xyz)
    np.testing.assert_array_equal(first.n_views, once.n_views)
    assert (~every.primary).sum() == len(every) - len(once)
    # The extra samples fall between the first ones: more 2 cm cells of the roof hold a point.
    def cells(pts):
        roof = np.abs(pts.xyz[:, 2] - BOX[4]) < 1e-3
        return len(np.unique(np.floor(pts.xyz[roof, :2] / 0.02).astype(np.int64), axis=0))
    assert cells(every) > 1.2 * cells(once)


def test_quad_samples_split_coarse_quads_and_never_bridge_a_step():
    from types import SimpleNamespace

    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    cam = _Cam(SimpleNamespace(K_at=lambda w, h: K, cam_from_world=np.eye(4)), 48, 64)  # world z = depth
    depth = np.full((48, 64), 50.0, np.float32)  # fronto-parallel: 0.5 m pixels
    depth[:, 40:] = 40.0  # a 20 % step: 0.4 m pixels beyond it
    kept = np.ones(depth.shape, bool)
    kept[10, 10] = False  # the four quads that share this pixel are not whole
    xyz, corner = quad_samples(cam, depth, kept, spacing=0.3, max_rel_depth=0.01)
    x, y, z = xyz.T
    # 0.5 and 0.4 m quads split 2 ways a side: 3 samples each, none across the step or the hole
    assert len(z) == len(corner) == 3 * ((47 * 39 - 4) + 47 * 23)
    assert np.all(np.isin(z, [40.0, 50.0]))
    u, v = x / z * 100 + 32, y / z * 100 + 24
    np.testing.assert_allclose(np.r_[u, v] * 2, np.rint(np.r_[u, v] * 2), atol=1e-3)  # half pixels
    cu, cv = corner % 64, corner // 64
    assert np.all((u - cu >= -1e-3) & (u - cu <= 0.5 + 1e-3) & (v - cv >= -1e-3) & (v - cv <= 0.5 + 1e-3))
    assert not np.any((cu == 39) | ((cu >= 9) & (cu <= 10) & (cv >= 9) & (cv <= 10)))
    # quads no coarser than the spacing stay whole; a fine spacing splits at most max_split ways
    assert len(quad_samples(cam, depth, kept, spacing=0.5, max_rel_depth=0.01)[1]) == 0
    assert len(quad_samples(cam, depth, kept, spacing=0.01, max_rel_depth=0.01, max_split=4)[1]) == 15 * (
        (47 * 39 - 4) + 47 * 23)


def test_subpixel_samples_fill_between_pixels_and_leave_the_measured_cloud(ws):
    plain = fuse_points(ws, FusionOptions(max_spacing=None))
    fine = fuse_points(ws, FusionOptions(max_spacing=0.4))
    extra = fine.subset(fine.interpolated)
    assert len(extra) > 0.1 * len(plain)
    measured = fine.subset(~fine.interpolated)  # exactly the cloud without them
    np.testing.assert_array_equal(measured.xyz, plain.xyz)
    np.testing.assert_array_equal(measured.primary, plain.primary)
    assert not extra.primary.any()  # the DSM and the mesh never see them
    x, y, z = extra.xyz.T
    assert np.mean(np.abs(z - gt_height(x, y)) < 1e-3) > 0.99  # on the roof and the ground
    # one a 0.4-GSD column, never where a measured point is: on the roof (0.2 m pixels at 50 m)
    roof = np.abs(fine.xyz[:, 2] - BOX[4]) < 1e-3
    def cells(sel):
        return {tuple(c) for c in np.floor(fine.xyz[roof & sel, :2] / 0.05).astype(np.int64)}
    assert len(cells(fine.interpolated)) > 0.9 * (fine.interpolated & roof).sum()
    assert len(cells(np.ones(len(fine), bool))) > 1.1 * len(cells(~fine.interpolated))
    # nadir views at one height: the default spacing (1 GSD) adds next to nothing
    assert fuse_points(ws).interpolated.sum() < 0.01 * len(plain)


def test_an_inconsistent_view_is_rejected(ws, tmp_path):
    root = shutil.copytree(ws, tmp_path / "ws")
    path = root / "dense/stereo/depth_maps/img_01.png.geometric.bin"
    d = read_array(path)
    write_array(path, np.where(d > 0, d * 0.97, 0))  # 3 % too close: fails the 1 % test
    pts = fuse_points(root, FusionOptions(min_views=2))
    assert _on_surface(pts) > 0.999
    loose = fuse_points(root, FusionOptions(min_views=2, max_rel_depth=0.05, max_reproj_px=50))
    assert _on_surface(loose) < 0.99  # the thresholds are what kept the bad view out


def test_points_few_views_can_see_need_only_those(ws, tmp_path):
    plain = fuse_points(ws, FusionOptions(min_views=3, seeing="all"))
    relaxed = fuse_points(ws, FusionOptions(min_views=3, seeing="unoccluded"))
    # the survey's rim and the ground beside the box are in fewer than 3 views
    assert len(relaxed) > 1.05 * len(plain)
    assert _on_surface(relaxed) > 0.999 and relaxed.n_views.min() == 2
    # a view 3 % too near is still kept out: its points are in front of the others' surfaces
    root = shutil.copytree(ws, tmp_path / "ws")
    path = root / "dense/stereo/depth_maps/img_01.png.geometric.bin"
    d = read_array(path)
    write_array(path, np.where(d > 0, d * 0.97, 0))
    assert _on_surface(fuse_points(root, FusionOptions(min_views=3, seeing="unoccluded"))) > 0.999
    with pytest.raises(SdlmvsError, match="seeing"):
        fuse_points(ws, FusionOptions(seeing="frame"))


def test_confidence_threshold(ws, tmp_path):
    root = shutil.copytree(ws, tmp_path / "ws")
    for p in (root / "dense/stereo/confidence_maps").glob("*.bin"):
        write_array(p, np.full((120, 160), 0.4, np.float32))
    with pytest.raises(SdlmvsError, match="no point passed"):
        fuse_points(root, FusionOptions(min_confidence=0.5))
    assert len(fuse_points(root, FusionOptions(min_confidence=0.3))) > 20000


def test_sigma_threshold_drops_uncertain_pixels(ws, tmp_path):
    root = shutil.copytree(ws, tmp_path / "ws")
    # img_01 is 3 % too near and, on its left half, knows it (sigma 10 m)
    depth_path = root / "dense/stereo/depth_maps/img_01.png.geometric.bin"
    d = read_array(depth_path)
    write_array(depth_path, np.where(d > 0, d * 0.97, 0))
    sigma_path = root / "dense/stereo/sigma_maps/img_01.png.bin"
    s = read_array(sigma_path).copy()
    s[:, :80] = 10.0
    write_array(sigma_path, s)
    view = next(v for v in open_workspace(root).views if v.name == "img_01.png")
    kept = read_reliable_depth(open_workspace(root), view, FusionOptions(max_rel_sigma=0.01))
    assert (kept[:, :80] == 0).all() and (kept[:, 80:] > 0).mean() > 0.5
    off = read_reliable_depth(open_workspace(root), view, FusionOptions())
    assert (off[:, :80] > 0).mean() > 0.5  # off by default
    # with tolerances loose enough to take the bad view, only its confident half comes in
    loose = dict(min_views=2, max_rel_depth=0.05, max_reproj_px=50)
    assert _on_surface(fuse_points(root, FusionOptions(**loose, max_rel_sigma=0.01))) > \
        _on_surface(fuse_points(root, FusionOptions(**loose)))


def test_confident_pixels_need_only_two_views(ws, tmp_path):
    plain = fuse_points(ws, FusionOptions(min_views=4, seeing="all"))
    assert plain.n_views.min() >= 4
    # every sigma is 0.05 m, well under 1 % of the depth: all pixels are "sure"
    sure = fuse_points(ws, FusionOptions(min_views=4, seeing="all", two_view_max_rel_sigma=0.01))
    assert len(sure) > 1.05 * len(plain) and sure.n_views.min() == 2 and _on_surface(sure) > 0.999
    # above the threshold nothing changes
    strict = fuse_points(ws, FusionOptions(min_views=4, seeing="all", two_view_max_rel_sigma=1e-4))
    assert len(strict) == len(plain)


def test_too_few_views_is_a_clear_error(ws):
    with pytest.raises(SdlmvsError, match="min_views=7"):
        fuse_points(ws, FusionOptions(min_views=7))


def test_ply_carries_colours_normals_and_extra_attributes(ws, tmp_path):
    res = fuse(ws, tmp_path / "fused.ply")
    header = (tmp_path / "fused.ply").read_bytes()[:600].decode("latin1")
    for prop in ("uchar red", "float nx", "float sigma", "float confidence", "uchar n_views", "uchar primary",
                 "uchar interpolated"):
        assert f"property {prop}" in header
    back = read_ply(res.ply)
    assert len(back) == res.n_points
    assert 0 < back.primary.sum() < len(back)  # emit_once off: further samples ride along, flagged
    assert back.interpolated.sum() == res.n_interpolated and not (back.interpolated & back.primary).any()
    np.testing.assert_allclose(back.sigma, 0.05, atol=1e-6)
    assert back.n_views.min() >= 2  # seeing "unoccluded": 2 where only 2 views see a point
    assert res.n_outliers_removed >= 0 and res.n_views_used == 6


def test_laz_is_in_real_utm_with_crs(ws, tmp_path):
    res = fuse(ws, tmp_path / "fused.ply")
    ply = read_ply(res.ply)
    las = laspy.read(res.laz)
    assert las.header.parse_crs().to_epsg() == EPSG
    np.testing.assert_array_equal(las.header.offsets, OFFSET)
    assert np.all(las.header.scales <= 0.001)
    xyz = np.column_stack([las.x, las.y, las.z])
    np.testing.assert_allclose(xyz - np.asarray(OFFSET), ply.xyz, atol=1e-3)
    np.testing.assert_allclose(np.asarray(las.sigma), 0.05, atol=1e-6)
    assert las.red.max() == 200 * 257
    # the points that are not primary carry the LAS overlap flag
    np.testing.assert_array_equal(np.asarray(las.overlap) != 0, ~ply.primary)
    np.testing.assert_array_equal(np.asarray(las.synthetic) != 0, ply.interpolated)  # the sub-pixel samples


def test_laz_written_in_chunks_holds_the_same_points(ws, tmp_path):
    """Chunked writing (bounded memory) gives the points and header of a one-chunk write."""
    from sdlmvs_colmap.fusion import write_laz

    points = fuse_points(ws)
    georef = open_workspace(ws).georef
    whole = laspy.read(write_laz(points, tmp_path / "whole.laz", georef, chunk=len(points)))
    parts = laspy.read(write_laz(points, tmp_path / "parts.laz", georef, chunk=997))
    assert len(points) > 3 * 997 and parts.header.point_count == whole.header.point_count == len(points)
    np.testing.assert_array_equal(parts.header.mins, whole.header.mins)
    np.testing.assert_array_equal(parts.header.maxs, whole.header.maxs)
    for name in whole.point_format.dimension_names:
        np.testing.assert_array_equal(np.asarray(parts[name]), np.asarray(whole[name]), err_msg=name)


def test_keep_only_is_subset_in_place(ws):
    points = fuse_points(ws)
    mask = np.random.default_rng(0).random(len(points)) < 0.5
    expected = points.subset(mask)
    points.keep_only(mask)
    for f in ("xyz", "rgb", "normal", "sigma", "confidence", "n_views", "primary", "interpolated"):
        np.testing.assert_array_equal(getattr(points, f), getattr(expected, f), err_msg=f)


def test_fuse_writes_the_outlier_free_cloud(ws, tmp_path):
    opts = FusionOptions()
    expected = remove_outliers(fuse_points(ws, opts), opts.outlier_neighbors, opts.outlier_std)
    res = fuse(ws, tmp_path / "fused.ply", opts)
    back = read_ply(res.ply)
    assert res.n_points == len(expected) and res.n_outliers_removed == len(fuse_points(ws, opts)) - len(expected)
    np.testing.assert_allclose(back.xyz, expected.xyz, atol=1e-6)
    np.testing.assert_array_equal(back.primary, expected.primary)


def test_unreferenced_workspace_writes_no_laz(tmp_path):
    root = write_dense_workspace(tmp_path / "ws", crs=None)
    res = fuse(root, tmp_path / "out.ply")
    assert res.laz is None and not (tmp_path / "out.laz").exists()


def test_deterministic(ws):
    a, b = fuse_points(ws), fuse_points(ws)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.rgb, b.rgb)


def test_cli(ws, tmp_path):
    run = [sys.executable, "-m", "sdlmvs_colmap"]
    ok = subprocess.run(run + ["fuse", str(ws / "dense"), "-o", str(tmp_path / "f.ply"), "--min-views", "2"],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "f.ply").exists() and (tmp_path / "f.laz").exists()
    once = subprocess.run(run + ["fuse", str(ws / "dense"), "-o", str(tmp_path / "o.ply"), "--min-views", "2",
                                 "--emit-once", "--no-laz"], capture_output=True, text=True)
    assert once.returncode == 0, once.stderr
    dense, lean = read_ply(tmp_path / "f.ply"), read_ply(tmp_path / "o.ply")
    assert lean.primary.all() and len(lean) == dense.primary.sum() < len(dense)
    fine = subprocess.run(run + ["fuse", str(ws / "dense"), "-o", str(tmp_path / "s.ply"), "--max-spacing", "0.5",
                                 "--no-laz"], capture_output=True, text=True)
    assert fine.returncode == 0, fine.stderr
    assert read_ply(tmp_path / "s.ply").interpolated.sum() > dense.interpolated.sum()
    off = subprocess.run(run + ["fuse", str(ws / "dense"), "-o", str(tmp_path / "n.ply"), "--max-spacing", "off",
                                "--no-laz"], capture_output=True, text=True)
    assert off.returncode == 0 and not read_ply(tmp_path / "n.ply").interpolated.any()
    junk = subprocess.run(run + ["fuse", str(ws / "dense"), "-o", str(tmp_path / "j.ply"), "--max-spacing", "abc"],
                          capture_output=True, text=True)
    assert junk.returncode == 2 and "number of GSDs" in junk.stderr
    bad = subprocess.run(run + ["fuse", str(tmp_path), "-o", str(tmp_path / "g.ply")], capture_output=True, text=True)
    assert bad.returncode == 2 and "not a dense workspace" in bad.stderr


def test_normals_from_depth_when_normal_maps_are_missing(ws, tmp_path):
    root = shutil.copytree(ws, tmp_path / "ws")
    shutil.rmtree(root / "dense/stereo/normal_maps")
    pts = fuse_points(root)
    x, y, z = pts.xyz.T
    flat = (np.abs(z - gt_height(x, y)) < 1e-3) & (np.abs(x) > 9.5) & (np.abs(y) > 7.5)  # ground off the box
    assert flat.sum() > 5000
    up = pts.normal[flat] @ [0, 0, 1]
    assert np.mean(up > 0.999) > 0.995  # facing the cameras (up), image borders included


def test_outlier_removal_in_strips_matches_one_pass():
    from sdlmvs_colmap.fusion import FusedPoints

    rng = np.random.default_rng(0)
    n = 20000
    xyz = np.column_stack([rng.uniform(0, 100, n), rng.uniform(0, 50, n), rng.normal(0, 0.05, n)])
    xyz[:50, 2] += rng.uniform(5, 10, 50)  # floating outliers
    pts = FusedPoints(xyz, np.zeros((n, 3), np.uint8), np.zeros((n, 3), np.float32), np.zeros(n, np.float32),
                      np.ones(n, np.float32), np.ones(n, np.uint8))
    one = remove_outliers(pts, 16, 2.0)
    strips = remove_outliers(pts, 16, 2.0, strip_points=5000)
    assert one.xyz[:, 2].max() < 1 and strips.xyz[:, 2].max() < 1  # the floating points go
    assert abs(len(one) - len(strips)) < 0.01 * n  # decisions agree but for strip-local statistics


def test_outlier_removal_judges_the_primary_points_among_themselves(ws):
    once = remove_outliers(fuse_points(ws, FusionOptions(emit_once=True)), 16, 2.0)
    every = remove_outliers(fuse_points(ws, FusionOptions(emit_once=False)), 16, 2.0)
    np.testing.assert_array_equal(every.primaries().xyz, once.xyz)
    assert len(every) > 2 * len(once)
