"""eval-dsm: metrics on the GT grid, completeness, masks, alignment search, CLI."""
import json
import subprocess
import sys

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.eval_dsm import EvalOptions, cloud_grid_vs_dsm, cloud_vs_dsm, eval_dsm

X0, Y1 = 500000.0, 5000100.0


def _write(path, h, cell=1.0, x0=X0, y1=Y1, crs="EPSG:32633", nodata=-9999.0):
    with rasterio.open(path, "w", driver="GTiff", width=h.shape[1], height=h.shape[0], count=1,
                       dtype="float32", crs=crs, transform=from_origin(x0, y1, cell, cell), nodata=nodata) as ds:
        ds.write(np.where(np.isfinite(h), h, nodata).astype(np.float32), 1)
    return path


def _scene(cell=1.0, n=60, shift_x=0.0):
    """Ground at 100 m with a 12 m box; sampled at cell centres; shift_x moves the scene east."""
    x = X0 + (np.arange(int(n / cell)) + 0.5) * cell - shift_x
    y = Y1 - (np.arange(int(n / cell)) + 0.5) * cell
    xx, yy = np.meshgrid(x, y)
    inside = (np.abs(xx - X0 - 30) < 10) & (np.abs(yy - Y1 + 30) < 8)
    return np.where(inside, 112.0, 100.0)


def test_identical_and_offset(tmp_path):
    gt = _write(tmp_path / "gt.tif", _scene())
    r = eval_dsm(gt, gt)
    assert r["median_abs_dz"] == 0 and r["rmse"] == 0 and r["completeness_1m"] == 1.0
    pred = _write(tmp_path / "p.tif", _scene() + 0.3)
    r = eval_dsm(pred, gt, EvalOptions(align=True))
    assert r["median_abs_dz"] == pytest.approx(0.3, abs=1e-4) and r["rmse"] == pytest.approx(0.3, abs=1e-4)
    assert r["z68"] == pytest.approx(0.3, abs=1e-4) and r["mean_dz"] == pytest.approx(0.3, abs=1e-4)
    a = r["aligned"]
    assert a["bias_m"] == pytest.approx(0.3, abs=1e-4) and a["shift_m"] == [0.0, 0.0]
    assert a["median_abs_dz"] == pytest.approx(0.0, abs=1e-4)


def test_completeness_counts_missing_and_wrong_cells(tmp_path):
    gt = _write(tmp_path / "gt.tif", _scene())
    h = _scene()
    h[:, :30] = np.nan  # west half missing
    h[:5, 30:] += 3.0  # a strip more than 1 m off
    r = eval_dsm(_write(tmp_path / "p.tif", h), gt)
    assert r["n_region"] == 3600 and r["n_compared"] == 1800
    assert r["completeness_1m"] == pytest.approx((1800 - 150) / 3600)
    assert r["z90"] == pytest.approx(0.0) and r["rmse"] == pytest.approx(np.sqrt(150 * 9 / 1800))


def test_horizontal_shift_search(tmp_path):
    gt = _write(tmp_path / "gt.tif", _scene())
    pred = _write(tmp_path / "p.tif", _scene(shift_x=1.0) - 0.2)  # 1 m east, 0.2 m low
    r = eval_dsm(pred, gt, EvalOptions(align=True))
    assert r["rmse"] > 1.0  # misregistered walls
    a = r["aligned"]
    assert a["shift_m"] == [-1.0, 0.0]
    assert a["bias_m"] == pytest.approx(-0.2, abs=1e-4) and a["rmse"] < 0.3


def test_pred_on_another_grid_is_resampled(tmp_path):
    gt = _write(tmp_path / "gt.tif", _scene(cell=1.0))
    pred = _write(tmp_path / "p.tif", _scene(cell=0.5), cell=0.5)
    r = eval_dsm(pred, gt)
    assert r["median_abs_dz"] == pytest.approx(0.0, abs=1e-4) and r["completeness_1m"] > 0.95


def test_mask_and_buffer(tmp_path):
    gt = _write(tmp_path / "gt.tif", _scene())
    m = np.zeros((60, 60))
    m[10:50, 10:50] = 1
    mask = _write(tmp_path / "m.tif", m, nodata=None)
    r = eval_dsm(gt, gt, EvalOptions(mask=mask))
    assert r["n_region"] == 1600
    r = eval_dsm(gt, gt, EvalOptions(mask=mask, buffer_m=5.0))
    assert r["n_region"] == 30 * 30


def test_errors(tmp_path):
    gt = _write(tmp_path / "gt.tif", _scene())
    far = _write(tmp_path / "far.tif", _scene(), x0=X0 + 10000)
    with pytest.raises(SdlmvsError, match="do not overlap"):
        eval_dsm(far, gt)
    with pytest.raises(SdlmvsError, match="no such predicted"):
        eval_dsm(tmp_path / "none.tif", gt)
    (tmp_path / "junk.tif").write_text("junk")
    with pytest.raises(SdlmvsError, match="not a readable raster"):
        eval_dsm(tmp_path / "junk.tif", gt)


def test_cli_writes_json(tmp_path):
    gt = _write(tmp_path / "gt.tif", _scene())
    pred = _write(tmp_path / "p.tif", _scene() + 0.5)
    out = tmp_path / "r.json"
    p = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "eval-dsm", str(pred), str(gt), "--json", str(out),
                        "--align", "--max-shift", "1"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["median_abs_dz"] == pytest.approx(0.5, abs=1e-4) and r["aligned"]["bias_m"] == pytest.approx(0.5, abs=1e-4)


def test_cloud_vs_dsm_point_by_point(tmp_path):
    gt = _write(tmp_path / "gt.tif", _scene())
    rng = np.random.default_rng(0)
    e, n = X0 + rng.uniform(0, 60, 1000), Y1 - rng.uniform(0, 60, 1000)
    on_box = (np.abs(e - X0 - 30) < 10) & (np.abs(n - Y1 + 30) < 8)
    z = np.where(on_box, 112.0, 100.0) + 0.2      # 0.2 m high everywhere ...
    z[:100] += 3.0                                 # ... and 10 % gross errors
    pts = np.column_stack([e, n, z])
    off_raster = np.array([[X0 - 50, Y1 + 50, 0.0]])    # not over the GT: not counted
    r = cloud_vs_dsm(np.vstack([pts, off_raster]), gt)
    assert r["n_points"] == 1001 and r["n_on_dsm"] == 1000
    assert r["median_abs_dz"] == pytest.approx(0.2, abs=1e-6) and r["median_dz"] == pytest.approx(0.2, abs=1e-6)
    assert r["within_0.5m"] == pytest.approx(0.9) and r["within_0.5m_after_bias"] == pytest.approx(0.9)
    assert r["median_abs_dz_after_bias"] == pytest.approx(0.0, abs=1e-6)
    mask = np.zeros((60, 60))
    mask[:, :30] = 1                               # the western half only
    r = cloud_vs_dsm(pts, gt, mask=_write(tmp_path / "m.tif", mask))
    assert r["n_on_dsm"] == int((e < X0 + 30).sum())
    assert cloud_vs_dsm(off_raster, gt) == {"n_points": 1, "n_on_dsm": 0}


def test_cloud_grid_is_unfilled_and_takes_the_90th_percentile(tmp_path):
    h = _scene(n=20)  # 20 x 20 cells of 1 m, ground at 100 m (no box in this corner)
    gt = _write(tmp_path / "gt.tif", h)
    cols, rows = np.meshgrid(np.arange(20), np.arange(10))  # points over the north half only
    xy = np.column_stack([X0 + cols.ravel() + 0.5, Y1 - rows.ravel() - 0.5])
    # per cell 10 points: nine on the truth, one 0.4 m above; the 90th percentile interpolates
    # between the highest true point and it: 100 + 0.1 * 0.4 = 100.04
    pts = [np.column_stack([xy, np.full(len(xy), 100.0 + dz)]) for dz in [0.0] * 9 + [0.4]]
    r = cloud_grid_vs_dsm(np.vstack(pts), gt)
    assert r["n_region"] == 400 and r["n_compared"] == 200
    assert r["completeness_1m"] == pytest.approx(0.5)  # empty cells are not filled
    assert r["median_abs_dz"] == pytest.approx(0.04, abs=1e-6)
    # ten more points at 103 m in 5 cells: their medians are 1.7 m off, no longer complete
    far = np.column_stack([xy[:5], np.full(5, 103.0)])
    assert cloud_grid_vs_dsm(np.vstack([*pts, *[far] * 10]), gt, percentile=50.0)["completeness_1m"] == \
        pytest.approx(195 / 400)
    mask = np.zeros((20, 20), np.uint8)
    mask[:10] = 1
    assert cloud_grid_vs_dsm(np.vstack(pts), gt, mask=_write(tmp_path / "m.tif", mask))["completeness_1m"] == 1.0
    assert cloud_grid_vs_dsm(np.zeros((0, 3)), gt)["completeness_1m"] == 0.0
