"""Synthetic towns, the renderer and the WHU writer."""
from __future__ import annotations

import numpy as np
import pytest

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.geometry import backproject, project
from sdlmvs_colmap.io import whu
from sdlmvs_colmap.synth import (RenderOptions, TownOptions, WhuOptions, aerial_camera, make_town,
                                 pinhole_K, render_view, write_whu_dataset)
from sdlmvs_colmap.synth.town import add_marker
from sdlmvs_colmap.synth.whu_writer import reprojection_disagreement

EMPTY = TownOptions(size=80.0, building_fill=0.0, tree_density=0.0)


def test_ground_truth_depths_agree_across_views(tiny_whu):
    samples = [s for s in whu.list_samples(tiny_whu, n_views=5) if s.views[0] == 0]
    assert len(samples) == 4
    all_rel = []
    for s in samples:
        rel = reprojection_disagreement(s)
        assert rel.size > 5000  # the views overlap
        assert np.median(rel) < 1e-3
        all_rel.append(rel)
    rel = np.concatenate(all_rel)
    # Occlusion: some reference pixels are hidden in a source (facades, ground behind roofs),
    # so there the source sees something nearer.
    assert 0.001 < np.mean(rel > 0.01) < 0.3


def test_cam_depth_ranges_cover_ground_truth(tiny_whu):
    for s in whu.list_samples(tiny_whu, n_views=5):
        cam, d = whu.read_camera(s.cams[0]), whu.read_depth(s.depth)
        valid = d[d > 0]
        assert valid.size == d.size  # nadir views of a town: every ray hits something
        assert cam.depth_min <= valid.min() and valid.max() <= cam.depth_max
        assert cam.depth_interval == 0.1
        assert (cam.width, cam.height) == (256, 128)
        assert cam.K[0, 0] == pytest.approx(1500.0)  # altitude 150 m / GSD 0.1 m


def test_pixel_centre_convention_with_a_marker():
    """Integer pixel (col, row) is the centre of the pixel: the ray through it hits a tiny
    marker placed on it; a marker on the pixel corner (col + 0.5, row + 0.5) is missed."""
    K = pinhole_K(800.0, 64, 48)
    T = aerial_camera([0.0, 0.0, 60.0], heading_deg=0.0)
    town = make_town(1, EMPTY)
    ground = float(town.ground_height(0.0, 0.0))
    z_top = ground + 5.0
    size = 0.2 * (60.0 - z_top) / 800.0  # a fifth of a pixel

    def marker_at(col, row):
        ray = np.linalg.solve(K, [col, row, 1.0])
        depth = 60.0 - z_top + size / 2  # camera z of the marker centre
        world = np.linalg.inv(T) @ np.append(ray * depth, 1.0)
        return world[:3]

    add_marker(town, marker_at(37, 21), size)
    add_marker(town, marker_at(12.5, 30.5), size)
    rgb, depth = render_view(town, K, T, 64, 48, RenderOptions(read_noise=0, shot_noise=0), seed=0)
    white = np.argwhere((rgb == 255).all(-1))
    assert white.tolist() == [[21, 37]]
    assert depth[21, 37] == pytest.approx(60.0 - z_top, abs=1e-4)  # depth = camera z of the hit
    u, v, _ = project(marker_at(37, 21), K, T)
    assert (u, v) == (pytest.approx(37.0), pytest.approx(21.0))


def test_render_depth_is_camera_z_not_ray_length():
    town = make_town(2, EMPTY)
    K = pinhole_K(300.0, 120, 90)
    T = aerial_camera([0.0, 0.0, 50.0], 0.0, tilt_deg=35.0)
    _, depth = render_view(town, K, T, 120, 90, seed=0)
    pts = backproject(depth.astype(np.float64), K, T)
    # Back-projected points lie on the terrain surface.
    assert np.nanmax(np.abs(pts[..., 2] - town.ground_height(pts[..., 0], pts[..., 1]))) < 0.05


def test_photometric_changes_between_views_but_not_geometry():
    town = make_town(3, TownOptions(size=120.0))
    K = pinhole_K(250.0, 160, 120)  # a 64 m x 48 m footprint: several buildings
    T = aerial_camera([0.0, 0.0, 100.0], 20.0)
    a, da = render_view(town, K, T, 160, 120, seed=1)
    b, db = render_view(town, K, T, 160, 120, seed=2)
    assert np.array_equal(da, db)
    ratio = a.reshape(-1, 3).mean(0) / b.reshape(-1, 3).mean(0)
    assert np.abs(ratio - 1).max() > 0.03  # exposure / gain differ per view
    flat = RenderOptions(shadows=False, vignetting=0, read_noise=0, shot_noise=0, exposure_sigma=0,
                         gain_sigma=0)
    c, _ = render_view(town, K, T, 160, 120, flat, seed=1)
    d, _ = render_view(town, K, T, 160, 120, flat, seed=2)
    assert np.array_equal(c, d)  # all per-view effects switched off: identical
    with_shadows = RenderOptions(**{**flat.__dict__, "shadows": True})
    shadowed, _ = render_view(town, K, T, 160, 120, with_shadows, seed=1)
    assert (shadowed.astype(int).sum(-1) < c.astype(int).sum(-1) - 30).mean() > 0.03  # cast shadows


def test_texture_has_fine_detail_and_weak_areas():
    town = make_town(5, TownOptions(size=160.0))
    K = pinhole_K(1000.0, 400, 300)  # GSD 0.1 m
    T = aerial_camera([0.0, 0.0, 100.0], 0.0)
    flat = RenderOptions(read_noise=0, shot_noise=0, vignetting=0)
    rgb, _ = render_view(town, K, T, 400, 300, flat, seed=0)
    g = rgb.astype(np.float64).mean(-1)
    lap = np.abs(4 * g[1:-1, 1:-1] - g[:-2, 1:-1] - g[2:, 1:-1] - g[1:-1, :-2] - g[1:-1, 2:])
    assert np.median(lap) > 3.0  # pixel-scale texture without sensor noise
    assert np.percentile(lap, 10) < 1.5  # and weakly textured areas (roads, flat roofs)


def test_dsm_is_highest_surface():
    town = make_town(1, EMPTY)
    dsm = town.dsm(-20, -10, 20, 10, 0.5)
    assert dsm.shape == (40, 80)
    # Cell (row, col) centre is (x0 + (col + 0.5) cell, y1 - (row + 0.5) cell).
    x, y = -20 + 0.25 + 0.5 * 7, 10 - 0.25 - 0.5 * 3
    assert dsm[3, 7] == pytest.approx(float(town.ground_height(x, y)), abs=0.02)
    town = make_town(1, TownOptions(size=160.0))
    full = town.dsm(-80, -80, 80, 80, 1.0)
    xs = -80 + np.arange(160) + 0.5
    gx, gy = np.meshgrid(xs, xs[::-1])
    above = full - town.ground_height(gx, gy)
    assert np.all(above > -0.05)
    assert (above > 4).mean() > 0.1  # buildings and trees
    assert np.isnan(town.dsm(100, 100, 110, 110, 1.0)).all()  # outside the town


def test_town_is_deterministic_and_seed_dependent():
    a, b, c = make_town(7, EMPTY), make_town(7, EMPTY), make_town(8, EMPTY)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.ground_rgb, b.ground_rgb)
    assert not np.array_equal(a.vertices, c.vertices)


def _tree_bytes(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_whu_dataset_is_deterministic(tmp_path):
    opts = WhuOptions(width=96, height=48, samples_per_scene=1, town=TownOptions(size=120.0))
    write_whu_dataset(tmp_path / "a", scenes=1, views=3, seed=11, options=opts)
    write_whu_dataset(tmp_path / "b", scenes=1, views=3, seed=11, options=opts)
    a, b = _tree_bytes(tmp_path / "a"), _tree_bytes(tmp_path / "b")
    assert len(a) == 2 + 3 * 3 and a == b
    write_whu_dataset(tmp_path / "a", scenes=1, views=3, seed=12, options=opts)
    c = _tree_bytes(tmp_path / "a")
    new = {k: v for k, v in c.items() if k not in a}
    assert len(new) == 9 and all("s12_000" in k for k in new)  # a disjoint scene, same root
    assert (tmp_path / "a" / "index.txt").read_text().split() == ["s11_000", "s12_000"]
    img11 = c["Images/s11_000/0/000.png"]
    assert img11 == a["Images/s11_000/0/000.png"] != c["Images/s12_000/0/000.png"]


def test_whu_resume_skips_complete_scenes(tmp_path):
    opts = WhuOptions(width=64, height=32, samples_per_scene=1, town=TownOptions(size=120.0))
    write_whu_dataset(tmp_path, scenes=2, views=3, seed=0, options=opts)
    img = tmp_path / "Images" / "s0_001" / "0" / "000.png"
    img.write_bytes(b"kept")  # a complete scene is not re-rendered...
    (tmp_path / "Depths" / "s0_000" / "2" / "000.png").unlink()  # ...an incomplete one is
    write_whu_dataset(tmp_path, scenes=2, views=3, seed=0, options=opts)
    assert img.read_bytes() == b"kept"
    assert (tmp_path / "Depths" / "s0_000" / "2" / "000.png").is_file()


def test_whu_writer_rejects_bad_requests(tmp_path):
    with pytest.raises(SdlmvsError, match="views must be 3 or 5"):
        write_whu_dataset(tmp_path, scenes=1, views=4)
    opts = WhuOptions(width=64, height=32, samples_per_scene=1, town=TownOptions(size=120.0))
    write_whu_dataset(tmp_path, scenes=1, views=3, seed=0, options=opts)
    with pytest.raises(SdlmvsError, match="different view layout"):
        write_whu_dataset(tmp_path, scenes=1, views=5, seed=1, options=opts)
    with pytest.raises(SdlmvsError, match="too small"):
        write_whu_dataset(tmp_path / "x", scenes=1, views=5, options=WhuOptions(town=TownOptions(size=60.0)))


def test_oblique_sources_look_at_the_reference(tmp_path):
    opts = WhuOptions(width=128, height=64, samples_per_scene=1, oblique_deg=30.0,
                      town=TownOptions(size=240.0))
    write_whu_dataset(tmp_path, scenes=1, views=5, seed=2, options=opts)
    (s,) = [s for s in whu.list_samples(tmp_path, 5) if s.views[0] == 0]
    ref = whu.read_camera(s.cams[0])
    for cam_p in s.cams[1:]:
        cam = whu.read_camera(cam_p)
        axis = cam.cam_from_world[2, :3]  # optical axis in the world
        assert np.degrees(np.arccos(-axis[2])) == pytest.approx(30.0, abs=4.0)
    assert np.median(reprojection_disagreement(s)) < 1e-3
    assert ref.depth_min > 0


def test_rig_views_share_one_tilt(tmp_path):
    from sdlmvs_colmap.synth.whu_writer import sample_cameras

    o = WhuOptions(width=128, height=64, samples_per_scene=1, rig_tilt_deg=30.0, town=TownOptions(size=300.0))
    rng = np.random.default_rng(3)
    directions = set()
    for _ in range(12):
        Ts = [T for _, T in sample_cameras(rng, o, 5, 150.0)]
        axes = np.array([T[2, :3] for T in Ts])  # optical axes in the world
        np.testing.assert_allclose(np.degrees(np.arccos(-axes[:, 2])), 30.0, atol=4.0)
        assert np.abs(axes - axes[0]).max() < 0.1  # all five look the same way
        down = Ts[0][:3, :3] @ [0.0, 0.0, -1.0]  # the vertical in the reference's frame
        directions.add(int(np.round(np.degrees(np.arctan2(down[1], down[0])) / 90)) % 4)
    assert directions == {0, 1, 2, 3}  # forward, right, back and left rig cameras
    write_whu_dataset(tmp_path, scenes=1, views=5, seed=2, options=o)
    (s,) = [s for s in whu.list_samples(tmp_path, 5) if s.views[0] == 0]
    assert np.median(reprojection_disagreement(s)) < 1e-3  # the sources see the reference's ground


def test_whu_workers_give_the_same_bytes(tmp_path):
    opts = WhuOptions(width=64, height=32, samples_per_scene=1, town=TownOptions(size=120.0))
    write_whu_dataset(tmp_path / "serial", scenes=2, views=3, seed=9, options=opts)
    write_whu_dataset(tmp_path / "parallel", scenes=2, views=3, seed=9, options=opts, workers=2)
    assert _tree_bytes(tmp_path / "serial") == _tree_bytes(tmp_path / "parallel")


def test_tilted_samples_share_one_tilt_up_to_the_maximum(tmp_path):
    from sdlmvs_colmap.synth.whu_writer import sample_cameras

    o = WhuOptions(width=128, height=64, samples_per_scene=1, tilt_max_deg=15.0, town=TownOptions(size=300.0))
    rng = np.random.default_rng(5)
    tilts, azimuths = [], []
    for _ in range(40):
        axes = np.array([T[2, :3] for _, T in sample_cameras(rng, o, 5, 150.0)])
        tilt = np.degrees(np.arccos(-axes[:, 2]))
        assert np.all(tilt < 15.0 + 4.0) and np.ptp(tilt) < 6.0  # alike, up to the jitter
        tilts.append(tilt[0])
        azimuths.append(np.degrees(np.arctan2(axes[0, 1], axes[0, 0])))
    assert min(tilts) < 4.0 and max(tilts) > 11.0  # spread over 0-15, not one fixed angle
    assert np.histogram(azimuths, bins=4, range=(-180, 180))[0].min() > 0  # every direction
    write_whu_dataset(tmp_path, scenes=1, views=5, seed=2, options=o)
    (s,) = [s for s in whu.list_samples(tmp_path, 5) if s.views[0] == 0]
    assert np.median(reprojection_disagreement(s)) < 1e-3
    with pytest.raises(SdlmvsError, match="cannot be combined"):
        write_whu_dataset(tmp_path / "x", options=WhuOptions(tilt_max_deg=10.0, rig_tilt_deg=30.0))


def test_towers_are_tall_slender_and_off_by_default():
    plain = TownOptions(size=200.0, tree_density=0.0)
    towers = TownOptions(size=200.0, tree_density=0.0, tower_fraction=0.5)
    # With the fraction at 0 the tower options draw nothing: the same town, whatever they say.
    unused = TownOptions(size=200.0, tree_density=0.0, tower_size=(1.0, 2.0), tower_height=(90.0, 99.0))
    np.testing.assert_array_equal(make_town(6, plain).vertices, make_town(6, unused).vertices)

    def heights(town):
        xs = -100 + np.arange(200) + 0.5
        gx, gy = np.meshgrid(xs, xs[::-1])
        return town.dsm(-100, -100, 100, 100, 1.0) - town.ground_height(gx, gy)

    h0, h1 = heights(make_town(6, plain)), heights(make_town(6, towers))
    assert h0.max() < 24.0 + 6.0  # building_height, plus a gable ridge and the slope of a plot
    assert h1.max() > 25.0 and (h1 > 25.0).sum() > 4 * 36  # several towers of >= 6 x 6 m


@pytest.mark.parametrize("oblique,rig,tilt", [(0.0, 0.0, 0.0), (30.0, 0.0, 0.0), (0.0, 30.0, 0.0),
                                              (0.0, 0.0, 15.0)])
def test_default_town_holds_every_footprint(oblique, rig, tilt):
    from sdlmvs_colmap.synth.cameras import ground_footprint
    from sdlmvs_colmap.synth.whu_writer import sample_cameras, town_options

    o = WhuOptions(oblique_deg=oblique, rig_tilt_deg=rig, tilt_max_deg=tilt)
    half = town_options(o, 5).size / 2
    rng = np.random.default_rng(0)
    for _ in range(50):
        for K, T in sample_cameras(rng, o, 5, half):
            assert np.abs(ground_footprint(K, T, o.width, o.height)).max() < half


def test_dsm_matches_rendered_surface():
    town = make_town(4, TownOptions(size=160.0))
    K = pinhole_K(400.0, 200, 150)
    T = aerial_camera([3.0, -7.0, 120.0], 15.0)
    _, depth = render_view(town, K, T, 200, 150, seed=0)
    pts = backproject(depth.astype(np.float64), K, T).reshape(-1, 3)
    cell = 0.25
    dsm = town.dsm(-80, -80, 80, 80, cell)
    col = np.floor((pts[:, 0] + 80) / cell).astype(int)
    row = np.floor((80 - pts[:, 1]) / cell).astype(int)
    diff = np.abs(dsm[row, col] - pts[:, 2])
    # Equal wherever the camera sees the top surface (facades and cell edges excepted).
    assert np.median(diff) < 0.02 and np.mean(diff < 0.1) > 0.9
