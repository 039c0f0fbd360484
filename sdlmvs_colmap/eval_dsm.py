"""Compare a predicted DSM with a ground-truth DSM on the ground truth's grid.

The prediction is resampled (bilinear, nodata-aware, any CRS) onto the GT grid. The evaluated
region is the GT's valid cells, intersected with an optional mask raster (nonzero = evaluate)
and shrunk by ``buffer_m`` from its edges (the "inner footprint"). With dz = pred - gt on the
region's cells that have a prediction:

* ``median_abs_dz``, ``rmse``, ``z68``, ``z90`` (68th / 90th percentile of |dz|), ``mean_dz``;
* ``completeness_1m``: fraction of *all* region cells with a prediction within 1 m
  (``threshold_m``), so missing cells count against it;
* with ``align``: the horizontal shift within +-``max_shift_m`` (grid search, step = GT cell)
  minimising the (capped) mean absolute deviation of dz from its median, and the vertical bias (median dz) there;
  the metrics are repeated after removing both.

:func:`cloud_vs_dsm` judges a point cloud the same way, point by point (the yardstick's
"fused cloud median |dz|, share of points within 0.5 m of the true surface").
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .errors import SdlmvsError


@dataclass
class EvalOptions:
    align: bool = False
    max_shift_m: float = 2.0
    shift_step_m: float | None = None  # None = the GT cell size
    mask: Path | None = None  # raster, nonzero = evaluate; resampled (nearest) onto the GT grid
    buffer_m: float = 0.0  # shrink the evaluated region by this distance from its edges
    threshold_m: float = 1.0  # completeness threshold


def _open(path: Path, what: str):
    import rasterio

    path = Path(path)
    if not path.exists():
        raise SdlmvsError(f"{path}: no such {what} raster")
    try:
        return rasterio.open(path)
    except rasterio.errors.RasterioIOError as e:
        raise SdlmvsError(f"{path}: not a readable raster ({e})") from None


def _onto(src, grid, resampling, shift=(0.0, 0.0)) -> np.ndarray:
    """Band 1 of ``src`` resampled onto ``grid``'s pixels as float64 with NaN = no data."""
    from affine import Affine
    from rasterio.warp import reproject

    out = np.full((grid.height, grid.width), np.nan, np.float64)
    src_nodata = src.nodata if src.nodata is not None else np.nan
    reproject(source=src.read(1).astype(np.float64), destination=out,
              src_transform=Affine.translation(*shift) @ src.transform, src_crs=src.crs or grid.crs,
              src_nodata=src_nodata, dst_transform=grid.transform, dst_crs=grid.crs,
              dst_nodata=np.nan, resampling=resampling)
    return out


def dz_metrics(dz: np.ndarray, n_region: int, threshold_m: float = 1.0) -> dict:
    """Accuracy metrics of height differences ``dz`` (M,) over a region of ``n_region`` cells."""
    if dz.size == 0:
        return {"n_region": n_region, "n_compared": 0, "median_abs_dz": None, "rmse": None, "z68": None,
                "z90": None, "mean_dz": None, "completeness_1m": 0.0}
    a = np.abs(dz)
    return {"n_region": int(n_region), "n_compared": int(dz.size),
            "median_abs_dz": float(np.median(a)), "rmse": float(np.sqrt(np.mean(dz ** 2))),
            "z68": float(np.percentile(a, 68)), "z90": float(np.percentile(a, 90)),
            "mean_dz": float(np.mean(dz)), "completeness_1m": float((a <= threshold_m).sum() / max(n_region, 1))}


def eval_dsm(pred: str | Path, gt: str | Path, opts: EvalOptions | None = None) -> dict:
    """Compare DSM ``pred`` with ``gt`` (GeoTIFFs); returns a JSON-ready dict of metrics."""
    from rasterio.enums import Resampling
    from scipy import ndimage

    opts = opts or EvalOptions()
    with _open(gt, "ground-truth") as g, _open(pred, "predicted") as p:
        if g.crs is None or p.crs is None:
            raise SdlmvsError("both DSMs need a CRS to be compared")
        gt_h = g.read(1).astype(np.float64)
        gt_valid = np.isfinite(gt_h) & (gt_h != g.nodata if g.nodata is not None else True)
        region = gt_valid.copy()
        if opts.mask is not None:
            with _open(opts.mask, "mask") as m:
                mask = _onto(m, g, Resampling.nearest)
            region &= np.nan_to_num(mask) != 0
        cell = float(abs(g.transform.a))
        if opts.buffer_m > 0:
            region &= ndimage.distance_transform_edt(region) * cell > opts.buffer_m
        n_region = int(region.sum())
        if n_region == 0:
            raise SdlmvsError("the evaluated region is empty (no valid GT cells inside the mask/buffer)")

        def diff(shift=(0.0, 0.0)):
            ph = _onto(p, g, Resampling.bilinear, shift)
            ok = region & np.isfinite(ph)
            return ph[ok] - gt_h[ok]

        dz = diff()
        if dz.size == 0:
            raise SdlmvsError(f"{pred} and {gt} do not overlap")
        result = {"pred": str(pred), "gt": str(gt), "gt_cell_m": cell, "options": _jsonable(asdict(opts)),
                  **dz_metrics(dz, n_region, opts.threshold_m)}
        if opts.align:
            step = opts.shift_step_m or cell
            k = int(np.floor(opts.max_shift_m / step + 1e-9))
            # Nearest shifts first, so ties (e.g. flat terrain) keep the smallest shift.
            shifts = sorted(((sx * step, sy * step) for sy in range(-k, k + 1) for sx in range(-k, k + 1)),
                            key=lambda s: (np.hypot(*s), s))
            best = None
            for shift in shifts:
                d = diff(shift)
                if d.size == 0:
                    continue
                score = _alignment_cost(d)
                if best is None or score < best[0] - 1e-9:
                    best = (score, *shift, d)
            _, dx, dy, d = best
            bias = float(np.median(d))
            result["aligned"] = {"shift_m": [dx, dy], "bias_m": bias,
                                 **dz_metrics(d - bias, n_region, opts.threshold_m)}
    return result


def _alignment_cost(dz: np.ndarray, cap_m: float = 5.0) -> float:
    """Mean absolute deviation from the median, each term capped at ``cap_m``: robust to
    outliers, yet sensitive to misregistered building edges (unlike the median)."""
    return float(np.mean(np.minimum(np.abs(dz - np.median(dz)), cap_m)))


def _jsonable(d: dict) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}


def cloud_vs_dsm(xyz: np.ndarray, gt: str | Path, mask: str | Path | None = None,
                 within_m: float = 0.5) -> dict:
    """Vertical error of points ``xyz`` (M, 3), in the GT raster's CRS, against the GT DSM
    cell under each point; with ``mask`` (a raster on the GT grid, nonzero = evaluate) only
    points over masked cells count. Returns counts, median / 90th percentile |dz|, the
    share within ``within_m``, the median dz (a georegistration bias shows there) and the
    median |dz| and share within ``within_m`` after removing it; only the counts when no
    point lies over the ground truth."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    with _open(gt, "ground-truth") as g:
        col, row = ~g.transform * (xyz[:, 0], xyz[:, 1])
        r, c = np.floor(row).astype(np.int64), np.floor(col).astype(np.int64)
        inside = (r >= 0) & (c >= 0) & (r < g.height) & (c < g.width)
        z = np.full(len(xyz), np.nan)
        gt_h = g.read(1).astype(np.float64)
        if g.nodata is not None:
            gt_h[gt_h == g.nodata] = np.nan
        z[inside] = gt_h[r[inside], c[inside]]
        if mask is not None:
            with _open(mask, "mask") as m:
                if m.shape != g.shape:
                    raise SdlmvsError(f"{mask}: mask must be on the ground truth's grid")
                keep = np.zeros(len(xyz), bool)
                keep[inside] = m.read(1)[r[inside], c[inside]] != 0
            z[~keep] = np.nan
    dz = xyz[:, 2] - z
    dz = dz[np.isfinite(dz)]
    out = {"n_points": int(len(xyz)), "n_on_dsm": int(dz.size)}
    if dz.size == 0:
        return out
    bias = float(np.median(dz))
    a, a_unbiased = np.abs(dz), np.abs(dz - bias)
    return {**out, "median_abs_dz": float(np.median(a)), "p90_abs_dz": float(np.percentile(a, 90)),
            f"within_{within_m:g}m": float((a < within_m).mean()), "median_dz": bias,
            "median_abs_dz_after_bias": float(np.median(a_unbiased)),
            f"within_{within_m:g}m_after_bias": float((a_unbiased < within_m).mean())}


def cloud_grid(xyz: np.ndarray, gt: str | Path, percentile: float = 90.0) -> np.ndarray:
    """Points ``xyz`` (M, 3, GT CRS) gridded on the GT raster's cells: (H, W), each cell the
    ``percentile`` of its heights, NaN where no point falls."""
    from .dsm import _cell_quantile

    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    with _open(gt, "ground-truth") as g:
        col, row = ~g.transform * (xyz[:, 0], xyz[:, 1])
        shape = g.shape
    r, c = np.floor(row).astype(np.int64), np.floor(col).astype(np.int64)
    inside = (r >= 0) & (c >= 0) & (r < shape[0]) & (c < shape[1])
    cell, z = r[inside] * shape[1] + c[inside], xyz[inside, 2]
    grid = np.full(shape[0] * shape[1], np.nan)
    if cell.size:
        order = np.lexsort((z, cell))
        uniq, start, counts = np.unique(cell[order], return_index=True, return_counts=True)
        grid[uniq] = _cell_quantile(z[order], start, counts, percentile / 100.0)
    return grid.reshape(shape)


def cloud_grid_vs_dsm(xyz: np.ndarray, gt: str | Path, mask: str | Path | None = None,
                      percentile: float = 90.0, threshold_m: float = 1.0) -> dict:
    """The yardstick's unfilled DSM: :func:`cloud_grid` of the points ``xyz`` (M, 3, GT CRS), no
    gap filling; scored like :func:`eval_dsm` (:func:`dz_metrics`) over the GT cells (those
    under ``mask`` if given). A cell without a point counts against completeness."""
    with _open(gt, "ground-truth") as g:
        gt_h = g.read(1).astype(np.float64)
        if g.nodata is not None:
            gt_h[gt_h == g.nodata] = np.nan
        region = np.isfinite(gt_h)
        if mask is not None:
            with _open(mask, "mask") as m:
                if m.shape != g.shape:
                    raise SdlmvsError(f"{mask}: mask must be on the ground truth's grid")
                region &= m.read(1) != 0
    dz = (cloud_grid(xyz, gt, percentile) - gt_h)[region]
    return {"percentile": percentile, **dz_metrics(dz[np.isfinite(dz)], int(region.sum()), threshold_m)}
