"""DSM: grid, per-cell statistics, uncertainty model, gap filling, COG outputs, images."""
import subprocess
import sys

import numpy as np
import pytest
import rasterio
from PIL import Image

from sdlmvs_colmap.dsm import (FILLED, MEASURED, NODATA, SUPPORTED, DsmOptions, Raster, add_support, fill_gaps,
                               hillshade, make_dsm, rasterize, survey_footprint, survey_ground, write_cog)
from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.fusion import FusionOptions, fuse, read_ply

from sdlmvs_colmap.io.colmap_bin import read_array, write_array

from _dense_fixture import ALTITUDE, BOX, EPSG, OFFSET, gt_height, write_dense_workspace

HOLE = (-20.0, 0.0, 3.0)  # a pond on the ground west of the building that no map has depth on


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return write_dense_workspace(tmp_path_factory.mktemp("ws"), hole=HOLE)


@pytest.fixture(scope="module")
def dsm(ws, tmp_path_factory):
    out = tmp_path_factory.mktemp("dsm") / "dsm.tif"
    return make_dsm(ws, out)


def _gt_on(ds):
    rows, cols = np.mgrid[0:ds.height, 0:ds.width]
    xs, ys = rasterio.transform.xy(ds.transform, rows.ravel(), cols.ravel())
    gt = gt_height(np.asarray(xs) - OFFSET[0], np.asarray(ys) - OFFSET[1]) + OFFSET[2]
    return gt.reshape(ds.height, ds.width)


def test_dsm_georeferencing_and_accuracy(dsm):
    # Auto cell: 2 x GSD; the median view depth 60 m over focal 120 px -> GSD 0.5 m.
    assert dsm.gsd == pytest.approx(1.0)
    with rasterio.open(dsm.dsm) as ds:
        assert ds.crs.to_epsg() == EPSG and ds.nodata == NODATA and ds.dtypes[0] == "float32"
        assert ds.res == (1.0, 1.0)
        assert ds.transform.c % 1.0 == 0 and ds.transform.f % 1.0 == 0  # edges on multiples of the cell
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        h = ds.read(1)
        gt = _gt_on(ds)
    valid = h != NODATA
    err = np.abs(h[valid] - gt[valid])
    assert np.median(err) < 0.01
    assert np.mean(err > 1.0) < 0.03  # only roof-edge cells, half roof half ground
    # measured / (measured + filled): the pond with no depth is filled (accurate: the bounds above)
    assert dsm.completeness > 0.85 and dsm.filled_fraction > 0.0
    with rasterio.open(dsm.mask) as m:
        rows, cols = rasterio.transform.rowcol(m.transform, OFFSET[0] + HOLE[0], OFFSET[1] + HOLE[1])
        assert m.read(1)[rows, cols] == FILLED


def test_uncertainty_propagates_sigma_and_confidence(dsm):
    with rasterio.open(dsm.uncertainty) as u, rasterio.open(dsm.mask) as m, rasterio.open(dsm.dsm) as d:
        assert u.transform == d.transform and u.crs == d.crs and m.transform == d.transform
        unc, mask = u.read(1), m.read(1)
        gt = _gt_on(d)
    assert set(np.unique(mask)) <= {0, MEASURED, FILLED, SUPPORTED}
    assert np.all((unc == NODATA) == (mask == 0))
    # Flat measured cells: sigma_z 0.05 m at confidence 0.9 -> sqrt(0.05^2 / 0.9), no spread.
    flat = (mask == MEASURED) & (gt == OFFSET[2])
    assert np.median(unc[flat]) == pytest.approx(0.05 / np.sqrt(0.9), rel=1e-3)
    # Filled cells are never more certain than the measured cells around them.
    assert unc[mask == FILLED].min() >= unc[flat].min() - 1e-6


def test_cell_statistics():
    xyz = np.array([[0.1, 0.1, z] for z in (4.0, 0.0, 2.0, 1.0, 3.0)] + [[1.2, 0.1, 7.0]])
    sigma = np.array([0.0] * 5 + [0.3])
    conf = np.array([1.0] * 5 + [0.25])
    r = rasterize(xyz, sigma, conf, gsd=1.0, percentile=75)
    assert r.height.shape == (1, 2) and r.x0 == 0.0 and r.y1 == 1.0
    assert r.height[0, 0] == pytest.approx(3.0)  # 75th percentile of 0..4
    # MAD of 0..4 is 1, so the spread is 1.4826; no sigma term.
    assert r.uncertainty[0, 0] == pytest.approx(1.4826)
    # One point: no spread; sigma 0.3 at confidence 0.25 -> 0.3 / sqrt(0.25).
    assert r.uncertainty[0, 1] == pytest.approx(0.6)
    unknown = rasterize(xyz[:1], np.array([np.nan]), np.array([1.0]), gsd=1.0)
    assert unknown.uncertainty[0, 0] == 0.0


def test_sigma_weighted_cell_percentile():
    # a cell of four confident ground points and two uncertain ones 5 m above
    z = np.array([0.0, 0.1, 0.2, 0.3, 5.0, 5.1])
    xyz = np.c_[np.full(6, 0.5), np.full(6, 0.5), z]
    sigma = np.array([0.1, 0.1, 0.1, 0.1, 2.0, 2.0])
    conf = np.ones(6)
    plain = rasterize(xyz, sigma, conf, gsd=1.0, percentile=75)
    assert plain.height[0, 0] > 1.0  # the 75th percentile of six reaches the uncertain pair
    weighted = rasterize(xyz, sigma, conf, gsd=1.0, percentile=75, sigma_weight_floor_m=0.05)
    # weights 100 x 4 and 0.25 x 2: 75 % of the total weight is reached at the fourth point
    assert weighted.height[0, 0] == pytest.approx(0.3)
    # equal sigmas: a plain (stepped) percentile; unknown sigmas weigh as the floor
    flat = rasterize(xyz, np.full(6, 0.1), conf, gsd=1.0, percentile=50, sigma_weight_floor_m=0.05)
    assert flat.height[0, 0] == pytest.approx(0.2)
    unknown = rasterize(xyz, np.r_[np.full(4, np.nan), 2.0, 2.0], conf, gsd=1.0, percentile=75,
                        sigma_weight_floor_m=0.05)
    assert unknown.height[0, 0] == pytest.approx(0.3)
    # the floor caps a near-zero sigma's weight: such a point counts as one at the floor
    capped = rasterize(xyz, np.r_[1e-6, np.full(5, 0.1)], conf, gsd=1.0, percentile=75, sigma_weight_floor_m=0.1)
    even = rasterize(xyz, np.full(6, 0.1), conf, gsd=1.0, percentile=75, sigma_weight_floor_m=0.1)
    assert capped.height[0, 0] == even.height[0, 0] == pytest.approx(5.0)


def test_fill_gaps_fills_holes_not_the_outside():
    yy, xx = np.mgrid[0:20, 0:20].astype(np.float32)
    plane = 0.5 * xx + 0.25 * yy
    mask = np.full((20, 20), MEASURED, np.uint8)
    mask[8:12, 8:12] = 0  # a hole
    mask[:, :3] = 0  # outside the footprint: reaches the raster edge
    height = np.where(mask == MEASURED, plane, np.nan).astype(np.float32)
    unc = np.where(mask == MEASURED, 0.1, np.nan).astype(np.float32)
    for r in (fill_gaps(Raster(height, unc, mask, 0.0, 20.0, 1.0)),
              fill_gaps(Raster(height, unc, mask, 0.0, 20.0, 1.0), low_tolerance_m=1.0)):
        assert np.all(r.mask[8:12, 8:12] == FILLED) and np.all(r.mask[:, :3] == 0)
        assert np.all(np.isnan(r.height[:, :3]))
        # The hole's border spans 0.75 * 5 = 3.75 m, but its own 1-m tolerance band around
        # the 10th percentile keeps part of the plane: the low fill is at or below linear.
        assert np.all(r.height[8:12, 8:12] <= plane[8:12, 8:12] + 1e-4)
    linear = fill_gaps(Raster(height, unc, mask, 0.0, 20.0, 1.0))
    np.testing.assert_allclose(linear.height[8:12, 8:12], plane[8:12, 8:12], atol=1e-4)
    # A one-cell crack from the hole to the outside (moire) does not make the hole "outside".
    cracked = mask.copy()
    cracked[10, 3:8] = 0
    r = fill_gaps(Raster(np.where(cracked == MEASURED, plane, np.nan), unc, cracked, 0.0, 20.0, 1.0))
    assert np.all(r.mask[10, 3:12] == FILLED) and np.all(r.mask[:, :3] == 0)
    # Filled uncertainty adds the corner-height spread of the triangle to the interpolated 0.1.
    assert np.all(linear.uncertainty[8:12, 8:12] > 0.1)
    assert np.all(linear.uncertainty[8:12, 8:12] < np.hypot(0.1, 3.75 / 2))


def test_rasterize_onto_a_grid_and_add_support():
    grid = rasterize(np.array([[0.5, 0.5, 1.0], [3.5, 2.5, 1.0]]), np.zeros(2), np.ones(2), gsd=1.0)
    assert grid.height.shape == (3, 4) and (grid.x0, grid.y1) == (0.0, 3.0)
    # the same cells; the point outside the grid is dropped, not clamped onto its edge
    pts = np.array([[1.5, 1.5, 7.0], [0.5, 0.5, 9.0], [9.0, 1.5, 5.0]])
    s = rasterize(pts, np.zeros(3), np.ones(3), gsd=5.0, grid=grid)
    assert s.height.shape == grid.height.shape and (s.x0, s.y1, s.gsd) == (grid.x0, grid.y1, grid.gsd)
    assert s.height[1, 1] == 7.0 and s.height[2, 0] == 9.0 and int((s.mask == MEASURED).sum()) == 2
    empty = rasterize(pts[2:], np.zeros(1), np.ones(1), gsd=1.0, grid=grid)
    assert not empty.mask.any()
    # only the empty cells take the support; a measured cell keeps its own height
    r = add_support(grid, s)
    assert r.height[1, 1] == 7.0 and r.mask[1, 1] == SUPPORTED
    assert r.height[2, 0] == 1.0 and r.mask[2, 0] == MEASURED
    with pytest.raises(SdlmvsError, match="grid"):
        add_support(grid, rasterize(pts, np.zeros(3), np.ones(3), gsd=1.0))
    # with an uncertainty limit, an uncertain support cell (sigma 1 m) stays empty
    unsure = rasterize(pts, np.array([1.0, 0.0, 0.0]), np.ones(3), gsd=1.0, grid=grid)
    assert add_support(grid, unsure, max_uncertainty=0.5).mask[1, 1] == 0
    assert add_support(grid, unsure, max_uncertainty=2.0).mask[1, 1] == SUPPORTED


def test_fill_uses_supported_cells_as_data():
    yy, xx = np.mgrid[0:20, 0:20].astype(np.float32)
    plane = 0.5 * xx + 0.25 * yy
    mask = np.full((20, 20), MEASURED, np.uint8)
    mask[6:14, 6:14] = SUPPORTED  # a supported ring around a hole
    mask[8:12, 8:12] = 0
    height = np.where(mask > 0, plane, np.nan).astype(np.float32)
    unc = np.where(mask > 0, 0.1, np.nan).astype(np.float32)
    r = fill_gaps(Raster(height, unc, mask, 0.0, 20.0, 1.0))
    assert np.all(r.mask[8:12, 8:12] == FILLED) and np.all(r.mask[6:8, 6:14] == SUPPORTED)
    np.testing.assert_allclose(r.height[8:12, 8:12], plane[8:12, 8:12], atol=1e-4)


def test_support_cloud_keeps_a_roof_only_two_views_agree_on(tmp_path):
    """Four of six views have noisy roofs: fusion's three agreeing views never meet there, so
    without support the roof is a hole filled at the ground; the two good views agree on it."""
    root = write_dense_workspace(tmp_path / "ws")
    rng = np.random.default_rng(0)
    roof_depth = ALTITUDE - BOX[4]
    for path in sorted((root / "dense" / "stereo" / "depth_maps").glob("*.bin"))[2:]:
        d = read_array(path).copy()
        roof = np.abs(d - roof_depth) < 1e-3
        d[roof] += rng.uniform(3.0, 9.0, int(roof.sum())).astype(np.float32)
        write_array(path, d)
    x0, y0, x1, y1, top = BOX

    def roof_cells(res):
        with rasterio.open(res.dsm) as ds, rasterio.open(res.mask) as m:
            h, mask = ds.read(1), m.read(1)
            rows, cols = rasterio.transform.rowcol(ds.transform, [x0 + 3 + OFFSET[0], x1 - 3 + OFFSET[0]],
                                                   [y1 - 3 + OFFSET[1], y0 + 3 + OFFSET[1]])
        inner = (slice(rows[0], rows[1] + 1), slice(cols[0], cols[1] + 1))
        return h[inner] - OFFSET[2], mask[inner]

    without = make_dsm(root, tmp_path / "plain.tif", DsmOptions(gsd=1.0, support_min_views=None, images=False))
    h, mask = roof_cells(without)
    assert np.all(mask == FILLED) and np.all(h < 2.0)  # the roof became ground
    assert without.supported_fraction == 0.0
    res = make_dsm(root, tmp_path / "support.tif", DsmOptions(gsd=1.0, images=False))
    h, mask = roof_cells(res)
    assert np.all(mask == SUPPORTED) and np.allclose(h, top, atol=0.05)
    assert 0 < res.supported_fraction < 0.2 and res.completeness > without.completeness
    # the CLI's --no-support is the plain fill
    cli = tmp_path / "cli.tif"
    p = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "dsm", str(root), "-o", str(cli), "--gsd", "1",
                        "--no-support", "--no-images"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    with rasterio.open(tmp_path / "cli_mask.tif") as m, rasterio.open(without.mask) as ref:
        np.testing.assert_array_equal(m.read(1), ref.read(1))


def test_survey_fill_closes_open_gaps_inside_the_photos_footprint_only():
    yy, xx = np.mgrid[0:20, 0:20].astype(np.float32)
    plane = 0.5 * xx + 0.25 * yy
    mask = np.full((20, 20), MEASURED, np.uint8)
    mask[:, :6] = 0  # an open gap reaching the raster edge
    height = np.where(mask == MEASURED, plane, np.nan).astype(np.float32)
    unc = np.where(mask == MEASURED, 0.1, np.nan).astype(np.float32)
    survey = np.zeros((20, 20), bool)
    survey[:, 3:] = True  # the photos see columns 3.. only
    r = fill_gaps(Raster(height, unc, mask, 0.0, 20.0, 1.0), survey=survey)
    assert np.all(r.mask[:, 3:6] == FILLED) and np.all(r.mask[:, :3] == 0)
    assert np.all(np.isnan(r.height[:, :3])) and np.all(np.isfinite(r.height[:, 3:]))
    # nearest value (column 6) with uncertainty growing 0.1 m per metre of distance
    np.testing.assert_allclose(r.height[:, 3], plane[:, 6], atol=1e-4)
    np.testing.assert_allclose(r.uncertainty[:, 3], np.hypot(0.1, 0.3), atol=1e-4)
    # with a 2-m reach only columns 4 and 5 (1 and 2 m from column 6) are filled
    r = fill_gaps(Raster(height, unc, mask, 0.0, 20.0, 1.0), survey=survey, survey_reach_m=2.0)
    assert np.all(r.mask[:, 4:6] == FILLED) and np.all(r.mask[:, :4] == 0)


def _survey_workspace(cameras, f=100.0, size=100):
    """A workspace of square photos (f, size in px), one per (centre, R) in ``cameras``, over a
    200 x 200 grid of 1 m cells centred on the local origin; returns it, the grid and the offset."""
    from sdlmvs_colmap.workspace import DenseView, DenseWorkspace, Georef

    K = np.array([[f, 0, size / 2 - 0.5], [0, f, size / 2 - 0.5], [0, 0, 1]])
    views = []
    for i, (centre, R) in enumerate(cameras):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ np.asarray(centre, float)
        views.append(DenseView(name=f"{i}.jpg", K=K, cam_from_world=T, width=size, height=size))
    off = np.array([500000.0, 4000000.0, 10.0])
    grid = Raster(np.full((200, 200), np.nan, np.float32), np.full((200, 200), np.nan, np.float32),
                  np.zeros((200, 200), np.uint8), off[0] - 100.0, off[1] + 100.0, 1.0)
    return DenseWorkspace(dense=None, views=views, georef=Georef("EPSG:32633", off), depth_type="geometric"), grid, off


NADIR = np.diag([1.0, -1.0, -1.0])  # looking down, image y towards -north


def test_survey_footprint_of_nadir_photos():
    """Two nadir photos 100 m up, 100 px at f = 100 px: 100 m squares on the ground, 50 m apart."""
    ws, grid, off = _survey_workspace([([x, 0.0, 100.0], NADIR) for x in (0.0, 50.0)])
    both = survey_footprint(ws, grid, ground_z=off[2], min_views=2)
    one = survey_footprint(ws, grid, ground_z=off[2], min_views=1)
    # overlap x in [0, 50], y in [-50, 50] (local) -> columns 100..150, rows 50..150
    assert abs(int(both.sum()) - 50 * 100) <= 2 * (50 + 100)
    assert both[100, 125] and not both[100, 90] and not both[100, 160] and one[100, 160]
    assert abs(int(one.sum()) - 150 * 100) <= 2 * (150 + 100)


def test_survey_footprint_lies_on_the_slope():
    """A nadir photo 100 m over ground rising 0.5 m per m to the east: its frame (half-width
    0.5 x range) reaches 40 m east, where the ground is 20 m up, and 66.7 m west, where it is
    33.3 m down. On one plane at the local zero it would reach 50 m either way."""
    ws, grid, off = _survey_workspace([([0.0, 0.0, 100.0], NADIR)])
    x = np.arange(200) - 100.0 + 0.5  # local east of each column's centre
    slope = np.broadcast_to(off[2] + 0.5 * x, (200, 200))
    on_slope = survey_footprint(ws, grid, ground_z=slope, min_views=1)[100]
    on_plane = survey_footprint(ws, grid, ground_z=off[2], min_views=1)[100]
    np.testing.assert_array_equal(on_slope, (x >= -66.67) & (x <= 40.0))
    np.testing.assert_array_equal(on_plane, np.abs(x) <= 50.0)


def test_survey_footprint_keeps_an_oblique_photos_near_field():
    """A photo tilted 60 deg to the east, 90 deg field of view: its far edge looks 105 deg from
    nadir (above the horizon), its near edge 15 deg. The cells under its near field count; those
    past 75 deg off nadir (x > 100 tan 75 deg, beyond the grid) and behind it do not."""
    c, s = np.cos(np.radians(60.0)), np.sin(np.radians(60.0))
    # rows: the camera's axes in the world; image x up the tilt, y south, forward down and east
    R = np.array([[c, 0.0, s], [0.0, -1.0, 0.0], [s, 0.0, -c]])
    ws, grid, off = _survey_workspace([([0.0, 0.0, 100.0], R)], f=50.0)
    seen = survey_footprint(ws, grid, ground_z=off[2], min_views=1)
    x = np.arange(200) - 100.0 + 0.5
    row = seen[100]
    near = 100 * np.tan(np.radians(15.0))  # the near edge, about 26.8 m east
    assert not row[x < near - 1].any() and row[x > near + 1].all()


def test_survey_ground_is_the_terrain_where_measured():
    height = np.full((60, 60), np.nan)
    mask = np.zeros((60, 60), np.uint8)
    yy, xx = np.mgrid[0:60, 0:60].astype(np.float64)
    ramp = 100.0 + 0.2 * xx  # a slope, measured on its left half
    height[:, :30], mask[:, :30] = ramp[:, :30], MEASURED
    r = Raster(height, np.zeros_like(height), mask, 0.0, 60.0, 1.0)
    ground = survey_ground(r, ramp[:, :30].ravel(), window_m=20.0)
    assert ground.shape == (60, 60) and np.isfinite(ground).all()
    np.testing.assert_allclose(ground[:, 5:25], ramp[:, 5:25], atol=0.5)
    assert survey_ground(r, np.array([1.0, 2.0, 3.0]), window_m=None) == pytest.approx(1.1)
    empty = Raster(np.full((5, 5), np.nan), np.zeros((5, 5)), np.zeros((5, 5), np.uint8), 0.0, 5.0, 1.0)
    assert survey_ground(empty, np.array([7.0]), window_m=20.0) == 7.0


def test_hillshade_lights_slopes_facing_north_west():
    yy, xx = np.mgrid[0:10, 0:10].astype(np.float64)
    faces_nw = xx + yy  # rises to the east and to the south (rows go south): faces north-west
    faces_se = -xx - yy
    assert hillshade(faces_nw, 1.0).mean() > hillshade(faces_se, 1.0).mean() + 0.3
    assert hillshade(np.zeros((5, 5)), 1.0)[2, 2] == pytest.approx(np.sin(np.radians(45)))


def test_cog_has_internal_overviews(tmp_path):
    r = Raster(np.zeros((600, 600), np.float32), np.zeros((600, 600), np.float32),
               np.ones((600, 600), np.uint8), 500000.0, 5000000.0, 0.5)
    path = write_cog(tmp_path / "big.tif", r.height, r, "EPSG:32633", NODATA, blocksize=256)
    with rasterio.open(path) as ds:
        assert ds.overviews(1) and ds.block_shapes[0] == (256, 256)
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"


def test_images_and_points_input(ws, tmp_path):
    fused = fuse(ws, tmp_path / "fused.ply")
    res = make_dsm(ws, tmp_path / "out" / "d.tif", DsmOptions(points=fused.ply, gsd=1.0))
    assert res.gsd == 1.0 and res.n_points == read_ply(fused.ply).primary.sum() < fused.n_points
    shade = np.asarray(Image.open(res.hillshade))
    relief = np.asarray(Image.open(res.relief))
    assert shade.shape == res.shape and relief.shape == (*res.shape, 4)
    with rasterio.open(res.dsm) as ds, rasterio.open(res.mask) as m:
        nodata = ds.read(1) == NODATA
        mask = m.read(1)
    assert np.all(relief[nodata, 3] == 0) and np.all(relief[mask == MEASURED, 3] == 255)
    assert (mask == FILLED).any() and np.all(relief[mask == FILLED, 3] == 150)  # filled: half transparent


def test_dsm_uses_the_primary_points_alone(ws, tmp_path):
    """The further samples fusion adds without emit_once (outliers removed) leave the DSM as it was."""
    rasters = []
    for once in (True, False):
        fusion = FusionOptions(emit_once=once)
        fused = fuse(ws, tmp_path / f"fused_{once}.ply", fusion)
        for points in (fused.ply, None):  # the cloud on disk, or fused by make_dsm itself
            res = make_dsm(ws, tmp_path / f"d_{once}_{points is None}.tif",
                           DsmOptions(points=points, fusion=fusion, gsd=1.0, images=False))
            with rasterio.open(res.dsm) as ds:
                rasters.append(ds.read(1))
    for r in rasters[1:]:
        np.testing.assert_array_equal(r, rasters[0])


def test_dsm_without_a_support_cloud_warns_and_fills(ws, tmp_path, monkeypatch, caplog):
    import sdlmvs_colmap.dsm as dsm_module

    fused = fuse(ws, tmp_path / "fused.ply")

    def no_points(*args, **kwargs):
        raise SdlmvsError("no point passed the consistency checks")

    monkeypatch.setattr(dsm_module, "primary_cloud", no_points)
    with caplog.at_level("WARNING", logger="sdlmvs_colmap"):
        res = make_dsm(ws, tmp_path / "d.tif", DsmOptions(points=fused.ply, gsd=1.0, images=False))
    assert res.dsm.exists() and res.supported_fraction == 0.0 and res.filled_fraction > 0
    assert any("support cloud" in r.getMessage() for r in caplog.records)


def test_unreferenced_and_bad_inputs(tmp_path, ws):
    root = write_dense_workspace(tmp_path / "ws", crs=None)
    with pytest.raises(SdlmvsError, match="not georeferenced"):
        make_dsm(root, tmp_path / "d.tif")
    with pytest.raises(SdlmvsError, match="GeoTIFF"):
        make_dsm(ws, tmp_path / "d.png")
    with pytest.raises(SdlmvsError, match="positive"):
        make_dsm(ws, tmp_path / "d.tif", DsmOptions(gsd=-1.0))


def test_cli(ws, tmp_path):
    out = tmp_path / "cli.tif"
    p = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "dsm", str(ws), "-o", str(out), "--gsd", "1"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    for name in ("cli.tif", "cli_uncertainty.tif", "cli_mask.tif", "cli_hillshade.png", "cli_relief.png"):
        assert (tmp_path / name).exists()
    bad = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "dsm", str(ws), "-o", str(out), "--gsd", "x"],
                         capture_output=True, text=True)
    assert bad.returncode == 2
    planes = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "dsm", str(ws), "-o", str(tmp_path / "p.tif"),
                             "--gsd", "1", "--terrain-window", "off", "--survey-terrain", "off", "--no-images"],
                            capture_output=True, text=True)
    assert planes.returncode == 0, planes.stderr
    bad = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "dsm", str(ws), "-o", str(out),
                          "--terrain-window", "-5"], capture_output=True, text=True)
    assert bad.returncode == 2 and "positive" in bad.stderr



def test_low_fill_puts_occluded_ground_at_the_ground():
    # Roof (10 m) on the west, ground (0 m) on the east, an enclosed 4-cell-wide gap between.
    height = np.zeros((10, 20), np.float32)
    height[:, :8] = 10.0
    mask = np.full((10, 20), MEASURED, np.uint8)
    mask[2:8, 8:12] = 0
    height[mask == 0] = np.nan
    unc = np.where(mask == MEASURED, 0.1, np.nan).astype(np.float32)
    ramp = fill_gaps(Raster(height, unc, mask, 0.0, 10.0, 1.0))
    low = fill_gaps(Raster(height, unc, mask, 0.0, 10.0, 1.0), low_tolerance_m=1.0)
    assert 0.5 < np.mean(ramp.height[2:8, 8:12]) < 9.5  # linear: a ramp
    np.testing.assert_allclose(low.height[2:8, 8:12], 0.0)  # low fill: the ground
    np.testing.assert_allclose(low.uncertainty, ramp.uncertainty)  # the same ambiguity either way
    assert low.uncertainty[5, 9] > 2.0
    # A hole inside a roof stays at roof height.
    roof = np.full((10, 10), 10.0, np.float32)
    m = np.full((10, 10), MEASURED, np.uint8)
    m[4:6, 4:6] = 0
    roof[m == 0] = np.nan
    r = fill_gaps(Raster(roof, np.where(m == MEASURED, 0.1, np.nan), m, 0.0, 10.0, 1.0), low_tolerance_m=1.0)
    np.testing.assert_allclose(r.height[4:6, 4:6], 10.0)


def test_low_fill_follows_sloping_ground():
    # Ground rising 0.5 m a row (15 m over the raster), a 10 m building on the west, and the
    # ground it occludes: a hole 4 cells wide and 26 rows long between the two.
    rows, cols = 30, 20
    ground = np.repeat(0.5 * np.arange(rows, dtype=np.float32)[:, None], cols, 1)
    height = ground.copy()
    height[:, :8] += 10.0
    mask = np.full((rows, cols), MEASURED, np.uint8)
    mask[2:28, 8:12] = 0
    height[mask == 0] = np.nan
    unc = np.where(mask == MEASURED, 0.1, np.nan).astype(np.float32)
    low = fill_gaps(Raster(height, unc, mask, 0.0, 30.0, 1.0), low_tolerance_m=1.0)
    # Not flattened at the hole's lowest border (1 m), nor ramped up to the roof.
    np.testing.assert_allclose(low.height[2:28, 8:12], ground[2:28, 8:12], atol=0.05)


def test_low_fill_follows_curved_ground_block_by_block():
    # A valley 300 m long (9 m deep at the ends) and a 4-cell-wide hole along it: no single
    # plane fits its border, a plane per 100 m block does.
    rows, cols = 300, 20
    ground = np.repeat((0.0004 * (np.arange(rows) - 150.0) ** 2).astype(np.float32)[:, None], cols, 1)
    mask = np.full((rows, cols), MEASURED, np.uint8)
    mask[5:295, 8:12] = 0
    height = np.where(mask == MEASURED, ground, np.nan).astype(np.float32)
    unc = np.where(mask == MEASURED, 0.1, np.nan).astype(np.float32)
    err = {}
    for tile in (1000.0, 100.0):
        r = fill_gaps(Raster(height, unc, mask, 0.0, 300.0, 1.0), low_tolerance_m=1.0, ground_tile_m=tile)
        err[tile] = np.abs(r.height[5:295, 8:12] - ground[5:295, 8:12])
    assert err[1000.0].max() > 3.0  # one plane: the valley's sides pulled down metres
    assert err[100.0].max() < 0.05  # per block: the border is never "raised", so plain linear


def _courtyard(n=160, c0=60, c1=90, passage=(66, 82)):
    """Sloping, rolling ground; a 30 x 30-cell courtyard (an empty hole: hidden ground) ringed
    by buildings 8 cells deep of four heights, a passage of measured ground into it on one side,
    and a 4 x 4 hole in the middle of the tallest roof. (height, mask, ground, ring)."""
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    ground = 0.1 * xx + 1.5 * np.sin(yy / 20.0)
    height = ground.copy()
    ring = np.zeros((n, n), bool)
    ring[c0 - 8:c1 + 8, c0 - 8:c1 + 8] = True
    ring[c0:c1, c0:c1] = False
    for (r0, r1, q0, q1), rise in (((c0 - 8, c0, c0 - 8, c1 + 8), 12.0), ((c1, c1 + 8, c0 - 8, c1 + 8), 6.0),
                                   ((c0, c1, c0 - 8, c0), 20.0), ((c0, c1, c1, c1 + 8), 9.0)):
        height[r0:r1, q0:q1] += rise
    height[c1:c1 + 8, passage[0]:passage[1]] = ground[c1:c1 + 8, passage[0]:passage[1]]
    ring[c1:c1 + 8, passage[0]:passage[1]] = False
    mask = np.full((n, n), MEASURED, np.uint8)
    mask[c0:c1, c0:c1] = 0
    mask[73:77, c0 - 6:c0 - 2] = 0  # inside the 20 m roof
    return np.where(mask == MEASURED, height, np.nan).astype(np.float32), mask, ground, ring


def test_terrain_model_keeps_the_slope_under_buildings():
    from sdlmvs_colmap.dsm import terrain_model

    height, mask, ground, ring = _courtyard()
    unc = np.where(mask == MEASURED, 0.1, np.nan).astype(np.float32)
    t = terrain_model(Raster(height, unc, mask, 0.0, 160.0, 1.0), window_m=80.0)
    assert np.abs(t - ground)[ring].max() < 0.3  # the roofs come off, the slope and the rolls stay
    assert np.abs(t - ground)[60:90, 60:90].max() < 0.5  # and the hidden courtyard is bridged
    empty = Raster(np.full((20, 20), np.nan, np.float32), np.full((20, 20), np.nan, np.float32),
                   np.zeros((20, 20), np.uint8), 0.0, 20.0, 1.0)
    assert np.isnan(terrain_model(empty)).all()
    # One row of blocks (collinear: no triangulation) falls back to the nearest ground block.
    strip = np.repeat(0.1 * np.arange(40, dtype=np.float32)[None], 2, 0)
    line = terrain_model(Raster(strip, np.full_like(strip, 0.1), np.full(strip.shape, MEASURED, np.uint8),
                                0.0, 2.0, 1.0), window_m=8.0)
    assert np.isfinite(line).all() and np.abs(line - strip).max() < 0.3


def test_low_fill_takes_the_terrain_where_the_border_is_mostly_roof():
    height, mask, ground, _ = _courtyard()
    unc = np.where(mask == MEASURED, 0.1, np.nan).astype(np.float32)
    err, roof = {}, {}
    for window in (None, 80.0):
        r = fill_gaps(Raster(height, unc, mask, 0.0, 160.0, 1.0), low_tolerance_m=1.0, terrain_window_m=window)
        err[window] = np.abs(r.height[60:90, 60:90] - ground[60:90, 60:90])
        roof[window] = r.height[73:77, 54:58] - ground[73:77, 54:58]
    # The courtyard's border is 87 % roof: its plane lies among the roofs, the fill ramps down
    # from them; the terrain puts it on the ground.
    assert np.mean(err[None] < 1.0) < 0.2
    assert err[80.0].max() < 0.5
    # The hole inside the roof borders no terrain: it stays a roof either way.
    np.testing.assert_allclose(roof[80.0], 20.0, atol=0.2)
    np.testing.assert_allclose(roof[80.0], roof[None])


def test_hole_ground_fits_a_plane_under_each_group():
    from sdlmvs_colmap.dsm import hole_ground

    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 50, 400), rng.uniform(0, 50, 400)
    group = (x > 25).astype(np.int64)
    z = np.where(group == 1, 100 + 0.3 * x - 0.2 * y, 5.0 + 0.0 * x)
    roof = rng.random(400) < 0.3
    z_obs = z + np.where(roof, 12.0, 0.0)  # a third of the cells on roof edges
    g = hole_ground(x, y, z_obs, group, 2)
    np.testing.assert_allclose(g, z, atol=1e-6)  # the ground cells' plane, not pulled up by roofs
    # Collinear points (a straight border) get a level plane: the heights' 10 % quantile.
    flat = hole_ground(np.arange(10.0), np.zeros(10), np.arange(10.0), np.zeros(10, np.int64), 1)
    np.testing.assert_allclose(flat, np.quantile(np.arange(10.0), 0.1))


def test_precomputed_barycentric_transforms_match_scipy():
    from scipy.spatial import Delaunay

    from sdlmvs_colmap.dsm import delaunay_2d

    pts = np.random.default_rng(0).uniform(0, 50, (25, 2))  # few: scipy's own path is the slow one
    ours = delaunay_2d(pts)
    theirs = Delaunay(pts)
    np.testing.assert_array_equal(ours.simplices, theirs.simplices)
    np.testing.assert_allclose(ours.transform, theirs.transform, rtol=1e-9, atol=1e-9)
    assert ours.transform is ours._transform  # scipy uses the precomputed array


def test_drop_islands_removes_stray_cells_only():
    from sdlmvs_colmap.dsm import drop_islands

    mask = np.zeros((30, 30), np.uint8)
    mask[5:25, 5:15] = MEASURED      # the surface: 200 cells
    mask[2, 25] = MEASURED           # a stray point over the water
    mask[20:22, 26:28] = MEASURED    # a 4-cell patch
    height = np.where(mask == MEASURED, 10.0, np.nan).astype(np.float32)
    r = drop_islands(Raster(height, height.copy(), mask, 0.0, 30.0, 1.0), min_cells=5)
    assert r.mask[2, 25] == 0 and np.isnan(r.height[2, 25]) and np.all(r.mask[20:22, 26:28] == 0)
    assert np.all(r.mask[5:25, 5:15] == MEASURED) and int((r.mask == MEASURED).sum()) == 200
    kept = drop_islands(Raster(height, height.copy(), mask, 0.0, 30.0, 1.0), min_cells=4)
    assert np.all(kept.mask[20:22, 26:28] == MEASURED) and kept.mask[2, 25] == 0
