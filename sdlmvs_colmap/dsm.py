"""Georeferenced DSM from the fused cloud: COG height raster, uncertainty, mask, hillshade.

Grid: cells of ``gsd`` metres in the georef CRS, edges on multiples of ``gsd`` (so DSMs of
one area line up), north up. The default cell is ``gsd_factor`` (2) x the ground sample
distance of the depth maps (median camera depth / focal length in map pixels; the image GSD
for full-size maps). ODM caps DEM resolution to the GSD because a finer grid only adds
interpolated cells; at exactly the GSD a cell gets about one fused point (fusion's primary
points: one per surface pixel) and moire leaves every few cells empty, so the default takes
two. The DSM reads the primary points only (``FusionOptions.emit_once``).

Per cell with points p (heights z_p, per-point vertical sigma_p, confidence c_p):

* height ``h`` = the ``percentile``-th percentile of z_p (linear between order statistics).
  A high percentile keeps roof edges (cells that also hold wall and ground points) at the roof
  instead of the mean, while being robust to the few high outliers a raw max would keep.
* uncertainty (1-sigma, metres) ``u = sqrt(s_net^2 + s_spread^2)`` with
  ``s_net^2 = mean_p(sigma_p^2 / max(c_p, c_min))`` -- the network's DHD sigma propagated to
  height in fusion, inflated where its confidence is low (confidence as an inverse-variance
  factor); not divided by the point count, because one network's errors are correlated
  between neighbouring pixels -- and ``s_spread = 1.4826 MAD(z_p)``, the robust spread of the
  points in the cell (surface roughness, edges, residual misfit). Points without a sigma
  (NaN) contribute only to the spread.
* measured patches smaller than ``min_island_m2``, cut off from the rest (stray points over
  water), are dropped first, so they neither count as data nor anchor fills;
* empty cells then take the heights of a looser cloud (:func:`add_support`): the same maps
  fused with ``support_min_views`` (2) agreeing views instead of the fusion's 3, where its
  cell's uncertainty is at most ``support_max_uncertainty_m``. Such a cell is right more often
  than an interpolated one, above all on the roofs and trees few views see, where a fill is
  the ground; uncertain two-view cells and single-view depths are not (they lose);
* holes (empty regions enclosed by data; regions reaching the raster edge through gaps wider
  than 6 cells are outside the footprint and stay nodata) are filled by linear interpolation over a Delaunay
  triangulation of the hole-border cells. Filling is "low": border cells more than
  ``fill_low_tolerance_m`` above the hole's ground (:func:`hole_ground`: a plane through the
  lower half of its border cells, so sloping ground stays sloping) count as that ground,
  because holes in nadir DSMs are mostly ground occluded by buildings
  and trees, where a ramp from the roof edge would be wrong almost everywhere. A filled
  cell's uncertainty is ``sqrt(u_lin^2 + s_tri^2)``: ``u_lin`` the interpolated uncertainty
  of the corners and ``s_tri^2 = sum_k w_k (h_k - h)^2`` the variance of the triangle's
  corner heights h_k under the barycentric weights w_k (0 at a corner, largest mid-gap,
  about half the height range across a gap between roof and ground: the truth may be
  anywhere in it).
  ``<stem>_mask.tif`` marks cells: 0 nodata, 1 measured (by the fused cloud), 2 filled,
  3 measured by the support cloud only.

Outputs beside ``out_tif``: ``<stem>_uncertainty.tif``, ``<stem>_mask.tif`` (COGs, same grid),
``<stem>_hillshade.png`` and ``<stem>_relief.png`` (colour relief, transparent nodata);
interpolated cells are drawn darker / half transparent, so the quick looks show what was
measured.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import logger
from .atomic import atomic_path
from .errors import SdlmvsError
from .fusion import FusedPoints, FusionOptions, primary_cloud, read_ply
from .workspace import DenseWorkspace, open_workspace

NODATA = -9999.0
MEASURED, FILLED, SUPPORTED = 1, 2, 3


@dataclass
class DsmOptions:
    gsd: float | None = None  # cell size in metres; None = gsd_factor x the depth maps' GSD
    gsd_factor: float = 2.0  # auto cell: about 4 fused points a cell, so percentiles mean something
    percentile: float = 75.0  # per-cell height statistic
    fill: bool = True  # interpolate holes (empty regions enclosed by data)
    min_island_m2: float = 4.0  # measured patches smaller than this (m^2), cut off from the rest, are dropped
    fill_low_tolerance_m: float | None = 1.0  # "low" hole filling (see fill_gaps); None = plain linear
    # One ground plane per hole and block of this size (fill_gaps). bench/dsm_options.py, filled
    # DSM completeness@1 m with the terrain survey footprint, 100 -> 150: steep A twin (tuning;
    # 50-300 swept) 89.37 -> 91.20 %; held-out B rigs 83.79 -> 83.90 % and 81.56 -> 84.46 %
    fill_ground_tile_m: float = 150.0
    # Holes that border the terrain take the lower of their plane and terrain_model (window in m;
    # None: planes only). bench/fusion_tolerance.py --fill-terrain, completeness@1 m: family-A
    # rig 91.81 -> 92.00 %, its steep twin (8 deg slope, 10 m relief) 87.23 -> 89.00 % (both
    # tuning); held-out family-B rig 84.21 -> 84.76 %
    fill_terrain_window_m: float | None = 80.0
    # Before filling, empty cells take the cloud fused with this many agreeing views (fewer
    # than fusion.min_views; None: off), where its cell's uncertainty is at most
    # support_max_uncertainty_m (None: every cell). bench/dsm_support.py, completeness@1 m:
    # family-A oblique 84.5 -> 85.6 % (86.5 % with every cell), nadir 94.2 -> 94.2 %; held-out
    # family-B rig 82.4 -> 83.4 % (78.4 % with every cell: its uncertain two-view cells are
    # wrong more often than a fill and drag the fill's ground planes)
    support_min_views: int | None = 2
    support_max_uncertainty_m: float | None = 0.5
    fill_survey: bool = True  # also fill open gaps inside the photos' footprint (survey_footprint)
    survey_min_views: int = 2  # photos that must see a cell for it to count as surveyed
    survey_reach_m: float | None = 30.0  # open gaps are filled this far from data (water, margins stay empty)
    # The survey's cells lie on terrain_model's bare earth with this window (m; None: one plane at
    # the cloud's 5th-percentile height, which on a slope misplaces the footprint's uphill rim)
    survey_terrain_window_m: float | None = 80.0
    min_confidence_weight: float = 0.05  # c_min of the uncertainty model
    # The cell's percentile weights points by 1 / max(sigma_z, this)^2 (rasterize); None: equal.
    # bench/fusion_tolerance.py, completeness@1 m / median: family-A rig 90.2 -> 90.6 % /
    # 0.103 -> 0.100 m (0.05 and 0.25 alike); held-out family-B rig 83.2 -> 83.7 % / 0.187 -> 0.182 m
    sigma_weight_floor_m: float | None = 0.1
    points: Path | None = None  # a fused PLY; None = fuse the workspace now
    fusion: FusionOptions = field(default_factory=FusionOptions)
    images: bool = True  # also write the hillshade and colour-relief PNGs
    blocksize: int = 256  # COG tile size; overviews are built down to one tile


@dataclass
class DsmResult:
    dsm: Path
    uncertainty: Path
    mask: Path
    hillshade: Path | None
    relief: Path | None
    crs: str
    gsd: float
    bounds: tuple[float, float, float, float]  # left, bottom, right, top in the CRS
    shape: tuple[int, int]  # rows, cols
    n_points: int
    completeness: float  # measured cells (either cloud) / cells with a height
    filled_fraction: float  # filled cells / cells with a height
    supported_fraction: float = 0.0  # cells measured by the support cloud only / cells with a height


@dataclass
class Raster:
    """A north-up grid: ``height``, ``uncertainty`` (rows, cols) float32 with NaN = no data,
    ``mask`` (rows, cols) uint8 (0/1/2), upper-left corner (``x0``, ``y1``) and cell size."""

    height: np.ndarray
    uncertainty: np.ndarray
    mask: np.ndarray
    x0: float
    y1: float
    gsd: float

    @property
    def transform(self):
        from rasterio.transform import from_origin

        return from_origin(self.x0, self.y1, self.gsd, self.gsd)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        rows, cols = self.height.shape
        return (self.x0, self.y1 - rows * self.gsd, self.x0 + cols * self.gsd, self.y1)


def estimate_gsd(ws: DenseWorkspace) -> float:
    """Median over views of (median map depth / focal length in map pixels), metres."""
    values = []
    for view in ws.views:
        depth = ws.read_depth(view)
        valid = depth[depth > 0]
        if valid.size:
            K = view.K_at(depth.shape[1], depth.shape[0])
            values.append(float(np.median(valid)) / float(np.sqrt(K[0, 0] * K[1, 1])))
    if not values:
        raise SdlmvsError(f"{ws.dense}: all depth maps are empty; cannot estimate the GSD")
    return float(np.median(values))


def _cell_quantile(zs: np.ndarray, start: np.ndarray, counts: np.ndarray, q: float) -> np.ndarray:
    """q-quantile (0..1) per cell of values ``zs`` sorted within cells (linear interpolation)."""
    pos = start + q * (counts - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, start + counts - 1)
    frac = pos - lo
    return zs[lo] * (1 - frac) + zs[hi] * frac


def _cell_weighted_quantile(zs: np.ndarray, ws: np.ndarray, start: np.ndarray, counts: np.ndarray,
                            q: float) -> np.ndarray:
    """Weighted q-quantile (0..1) per cell of values ``zs`` sorted within cells, weights ``ws`` > 0:
    the first value whose cumulative weight in its cell reaches q x the cell's total."""
    cum = np.cumsum(ws)
    before = cum[start] - ws[start]
    total = cum[start + counts - 1] - before
    idx = np.searchsorted(cum, before + q * total, side="left")
    return zs[np.clip(idx, start, start + counts - 1)]


def rasterize(xyz: np.ndarray, sigma: np.ndarray, confidence: np.ndarray, gsd: float,
              percentile: float = 75.0, min_confidence_weight: float = 0.05, grid: Raster | None = None,
              sigma_weight_floor_m: float | None = None) -> Raster:
    """Grid points (N, 3) in CRS coordinates into per-cell height and uncertainty (no filling).

    ``sigma`` (N,) vertical std in metres (NaN = unknown), ``confidence`` (N,) in [0, 1].
    ``sigma_weight_floor_m``: the cell's percentile weights each point by
    1 / max(sigma, floor)^2 (unknown sigma: the floor), so a few uncertain points
    cannot move it; None: equal weights.
    ``grid``: use that raster's cells (its gsd, not ``gsd``) and drop the points outside it;
    by default the grid spans the points.
    """
    if grid is not None:
        gsd, x0, y1 = grid.gsd, grid.x0, grid.y1
        rows, cols = grid.height.shape
        col = np.floor((xyz[:, 0] - x0) / gsd).astype(np.int64)
        row = np.floor((y1 - xyz[:, 1]) / gsd).astype(np.int64)
        inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        xyz, sigma, confidence, col, row = xyz[inside], sigma[inside], confidence[inside], col[inside], row[inside]
        if len(xyz) == 0:
            shape = (rows, cols)
            return Raster(np.full(shape, np.nan, np.float32), np.full(shape, np.nan, np.float32),
                          np.zeros(shape, np.uint8), x0, y1, gsd)
    else:
        if gsd <= 0:
            raise SdlmvsError(f"DSM cell size must be positive, got {gsd}")
        if len(xyz) == 0:
            raise SdlmvsError("no points to rasterise")
        x0 = np.floor(xyz[:, 0].min() / gsd) * gsd
        y1 = np.ceil(xyz[:, 1].max() / gsd) * gsd
        cols = int(np.floor((xyz[:, 0].max() - x0) / gsd)) + 1
        rows = int(np.floor((y1 - xyz[:, 1].min()) / gsd)) + 1
        if rows * cols > 400_000_000:
            raise SdlmvsError(f"DSM of {rows}x{cols} cells at {gsd} m is too large; pass a larger --gsd")
        col = np.clip(((xyz[:, 0] - x0) / gsd).astype(np.int64), 0, cols - 1)
        row = np.clip(((y1 - xyz[:, 1]) / gsd).astype(np.int64), 0, rows - 1)
    cell = row * cols + col
    z = xyz[:, 2]
    order = np.lexsort((z, cell))
    cs, zs = cell[order], z[order]
    uniq, start, counts = np.unique(cs, return_index=True, return_counts=True)
    s, c = sigma[order], confidence[order]
    known = np.isfinite(s)
    if sigma_weight_floor_m is None:
        h = _cell_quantile(zs, start, counts, percentile / 100.0)
    else:
        floor = float(sigma_weight_floor_m)
        weight = 1.0 / np.maximum(np.where(known, s, floor), floor).astype(np.float64) ** 2
        h = _cell_weighted_quantile(zs, weight, start, counts, percentile / 100.0)
    med = _cell_quantile(zs, start, counts, 0.5)
    group = np.repeat(np.arange(len(uniq)), counts)
    dev = np.abs(zs - med[group])
    dev_sorted = dev[np.lexsort((dev, group))]
    spread = 1.4826 * _cell_quantile(dev_sorted, start, counts, 0.5)

    var = np.where(known, s.astype(np.float64) ** 2 / np.maximum(c, min_confidence_weight), 0)
    n_known = np.bincount(group, weights=known, minlength=len(uniq))
    var_net = np.bincount(group, weights=var, minlength=len(uniq)) / np.maximum(n_known, 1)
    unc = np.sqrt(var_net + spread ** 2)

    height = np.full(rows * cols, np.nan, np.float32)
    uncertainty = np.full(rows * cols, np.nan, np.float32)
    mask = np.zeros(rows * cols, np.uint8)
    height[uniq], uncertainty[uniq], mask[uniq] = h, unc, MEASURED
    shape = (rows, cols)
    return Raster(height.reshape(shape), uncertainty.reshape(shape), mask.reshape(shape), float(x0), float(y1),
                  float(gsd))


def rasterize_cloud(points: FusedPoints, offset: np.ndarray, gsd: float, opts: DsmOptions,
                    grid: Raster | None = None) -> Raster:
    """:func:`rasterize` of a fused cloud (local frame + ``offset``) with ``opts``' cell statistics."""
    return rasterize(points.xyz + offset, points.sigma, points.confidence, gsd, opts.percentile,
                     opts.min_confidence_weight, grid=grid, sigma_weight_floor_m=opts.sigma_weight_floor_m)


def delaunay_2d(points: np.ndarray):
    """``scipy.spatial.Delaunay`` of (N, 2) points with its barycentric transforms precomputed.

    scipy computes them lazily with one small LAPACK call per triangle, which OpenBLAS
    threading slows down about 100x on a busy 2-core machine (0.3 s -> 40 s for 66k
    triangles); the 2-D closed form gives the same array (tests/test_dsm.py checks it). If a
    scipy release renames the cache, scipy just computes its own.
    """
    from scipy.spatial import Delaunay

    tri = Delaunay(points)
    v = points[tri.simplices]  # (S, 3, 2)
    a, b = v[:, 0] - v[:, 2], v[:, 1] - v[:, 2]
    det = a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        T = np.empty((len(v), 3, 2))
        T[:, 0, 0], T[:, 0, 1] = b[:, 1] / det, -b[:, 0] / det
        T[:, 1, 0], T[:, 1, 1] = -a[:, 1] / det, a[:, 0] / det
    T[:, 2] = v[:, 2]
    T[np.abs(det) <= 1e-12 * np.abs(a).max() * np.abs(b).max()] = np.nan  # degenerate, as scipy
    if hasattr(tri, "_transform"):
        tri._transform = T
    return tri


def completeness_text(dsm: dict) -> str:
    """The report summary's line for a DSM entry (``completeness``, ``supported_fraction``)."""
    return (f"{100 * dsm['completeness']:.1f} % measured ({100 * dsm.get('supported_fraction', 0.0):.1f} % "
            "by two views only), the rest filled")


def has_measurement(mask: np.ndarray) -> np.ndarray:
    """Cells measured by either cloud (mask MEASURED or SUPPORTED)."""
    return (mask == MEASURED) | (mask == SUPPORTED)


def add_support(r: Raster, support: Raster, max_uncertainty: float | None = None) -> Raster:
    """``r`` with its empty cells taken from ``support`` (same grid), marked SUPPORTED; with
    ``max_uncertainty``, only the support cells whose uncertainty is at most that (metres)."""
    if support.height.shape != r.height.shape or (support.x0, support.y1, support.gsd) != (r.x0, r.y1, r.gsd):
        raise SdlmvsError("support raster is not on the DSM's grid")
    take = (r.mask == 0) & (support.mask == MEASURED)
    if max_uncertainty is not None:
        take &= support.uncertainty <= max_uncertainty
    height, unc, mask = r.height.copy(), r.uncertainty.copy(), r.mask.copy()
    height[take], unc[take], mask[take] = support.height[take], support.uncertainty[take], SUPPORTED
    return Raster(height, unc, mask, r.x0, r.y1, r.gsd)


def support_points(ws: DenseWorkspace, fusion: FusionOptions, min_views: int | None) -> FusedPoints | None:
    """The looser cloud of :attr:`DsmOptions.support_min_views` (outliers removed), or None
    when it is off, would not be looser than ``fusion`` or cannot be made (a warning: the
    DSM is then filled by interpolation alone)."""
    if min_views is None or min_views >= fusion.min_views:
        return None
    try:
        return primary_cloud(ws, replace(fusion, min_views=min_views))
    except SdlmvsError as e:
        logger.warning("DSM: no %d-view support cloud (%s); holes are interpolated only", min_views, e)
        return None


def raster_with_support(r: Raster, support: FusedPoints | None, offset: np.ndarray, opts: "DsmOptions") -> Raster:
    """``r`` (islands dropped) with the empty cells the support cloud (local frame + ``offset``) measures."""
    if support is None or len(support) == 0:
        return r
    s = rasterize_cloud(support, offset, r.gsd, opts, grid=r)
    s = drop_islands(s, int(np.ceil(opts.min_island_m2 / r.gsd ** 2)))
    return add_support(r, s, opts.support_max_uncertainty_m)


def drop_islands(r: Raster, min_cells: int) -> Raster:
    """Empty the measured patches (8-connected) of fewer than ``min_cells`` cells.

    Stray points over water or sky-reflecting roofs make single measured cells far from the
    surface; left in, hole filling spans its triangles between them (long ramps over the sea).
    """
    from scipy import ndimage

    if min_cells <= 1:
        return r
    labels, n = ndimage.label(has_measurement(r.mask), structure=np.ones((3, 3), bool))
    if n == 0:
        return r
    sizes = np.bincount(labels.ravel())
    small = (sizes < min_cells)[labels] & (labels > 0)
    if not small.any():
        return r
    height, unc, mask = r.height.copy(), r.uncertainty.copy(), r.mask.copy()
    height[small], unc[small], mask[small] = np.nan, np.nan, 0
    return Raster(height, unc, mask, r.x0, r.y1, r.gsd)


def fill_gaps(r: Raster, low_tolerance_m: float | None = None, close_cells: int = 3,
              survey: np.ndarray | None = None, survey_reach_m: float | None = None,
              ground_tile_m: float = 100.0, terrain_window_m: float | None = None) -> Raster:
    """Linearly interpolate the holes: empty regions enclosed by measured cells.

    Empty regions that reach the raster's edge lie outside the data footprint and stay empty;
    gaps narrower than ``2 * close_cells`` do not count as reaching it. With ``survey``
    (rows, cols) bool, the cells the photos cover (:func:`survey_footprint`), every empty
    cell inside it is filled too: by the interpolant where the holes' border cells surround
    it, else by the nearest value (extrapolated cells; uncertainty grows 0.1 m per metre);
    with ``survey_reach_m``, only the survey cells that close to a measured cell (a lake or
    the sea at the survey's edge stays empty instead of becoming one long ramp).
    With ``low_tolerance_m`` set, each hole is filled "low": border cells more than that
    above the hole's ground (:func:`hole_ground`) count as the ground there, so the ground a
    building occludes is filled at the ground, not on a ramp from the roof edge, while a hole
    inside a roof (all border at roof height) stays a roof. The ground is a plane per hole and
    ``ground_tile_m`` block (terrain is not one plane across a survey), not the
    border's lowest level: on the held-out family-B rig flight (steep terrain) a level at the
    10th percentile of each hole's border left filled ground cells 7 m low on average.
    A plane fitted to a border that is mostly roof or canopy lies at roof level, and the fill
    ramps down from it. With ``terrain_window_m``, each hole and block whose border lies in part
    (a tenth or more) within ``low_tolerance_m`` of :func:`terrain_model` takes the lower of its
    plane and that terrain; a hole inside a roof (no border near the terrain) keeps its plane.
    """
    from scipy import ndimage

    measured = has_measurement(r.mask)
    eight = np.ones((3, 3), bool)
    # The footprint: the measured cells closed over ``close_cells`` (so chains of one-cell
    # gaps, e.g. moire between pixel and cell grids, do not connect holes to the outside)
    # with its holes filled. Empty cells inside it are the holes.
    closed = ndimage.binary_closing(np.pad(measured, close_cells), structure=eight, iterations=close_cells)
    footprint = ndimage.binary_fill_holes(closed[close_cells:-close_cells, close_cells:-close_cells] | measured)
    if survey is not None:
        if survey_reach_m is not None:
            survey = survey & (ndimage.distance_transform_edt(~measured) * r.gsd <= survey_reach_m)
        footprint |= survey
    holes = footprint & ~measured
    if not holes.any() or measured.sum() < 3:
        return r
    height, unc, mask = r.height.copy(), r.uncertainty.copy(), r.mask.copy()
    filled = _fill_linear(r, holes, low_tolerance_m, ground_tile_m, terrain_window_m)
    if filled is not None:
        er, ec, hf, u = filled
        height[er, ec], unc[er, ec], mask[er, ec] = hf, u, FILLED
    left = holes & (mask != FILLED)
    if survey is not None and left.any():
        # outside every border triangle (holes open to the survey's edge): nearest value
        dist, (nr, nc) = ndimage.distance_transform_edt(np.isnan(height), return_indices=True)
        height[left] = height[nr[left], nc[left]]
        unc[left] = np.hypot(unc[nr[left], nc[left]], 0.1 * dist[left] * r.gsd)
        mask[left] = FILLED
    return Raster(height, unc, mask, r.x0, r.y1, r.gsd)


def hole_ground(x: np.ndarray, y: np.ndarray, z: np.ndarray, group: np.ndarray, n_groups: int,
                q: float = 0.10, refits: int = 2) -> np.ndarray:
    """Ground level under points (N,) at ``x, y`` with heights ``z``, per ``group`` (a hole's
    border cells; labels in [0, n_groups)): a plane fitted to the group's points, refitted
    ``refits`` times to the half of them below it (roof edges and trees pull it up less each
    time), plus the ``q`` quantile of the heights above that plane. Sloping ground stays sloping;
    a flat plane at the lowest border cells would lie metres below the uphill side of a hole.
    Groups whose points are (nearly) collinear get a level plane."""
    def total(w, v=1.0):
        return np.bincount(group, w * v, n_groups)

    count = np.maximum(np.bincount(group, None, n_groups), 1)
    dx = x - (np.bincount(group, x, n_groups) / count)[group]  # centred: well conditioned
    dy = y - (np.bincount(group, y, n_groups) / count)[group]
    w = np.ones_like(z)
    for _ in range(refits + 1):
        a = np.stack([np.stack([total(w, dx * dx), total(w, dx * dy), total(w, dx)], -1),
                      np.stack([total(w, dx * dy), total(w, dy * dy), total(w, dy)], -1),
                      np.stack([total(w, dx), total(w, dy), total(w)], -1)], -2)
        b = np.stack([total(w, dx * z), total(w, dy * z), total(w, z)], -1)
        coef = np.zeros((n_groups, 3))
        coef[:, 2] = b[:, 2] / np.maximum(a[:, 2, 2], 1)
        ok = np.linalg.det(a) > 1e-6 * np.maximum(a[:, 2, 2], 1) ** 3
        coef[ok] = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
        plane = coef[group, 0] * dx + coef[group, 1] * dy + coef[group, 2]
        res = z - plane
        order = np.lexsort((res, group))
        ids, start, counts = np.unique(group[order], return_index=True, return_counts=True)
        median = np.zeros(n_groups)
        median[ids] = _cell_quantile(res[order], start, counts, 0.5)
        w = (res <= median[group]).astype(np.float64)
    low = np.zeros(n_groups)
    low[ids] = _cell_quantile(res[order], start, counts, q)
    return plane + low[group]


def terrain_model(r: Raster, window_m: float = 80.0, tolerance_m: float = 2.0, block_m: float = 2.0,
                  q: float = 25.0) -> np.ndarray:
    """Bare-earth heights (rows, cols) under ``r``, after the morphological ground filters
    (e.g. PDAL's SMRF): the ``q``-th percentile of the measured heights in blocks of about
    ``block_m``, opened (a minimum, then a maximum) over a square of ``window_m``; the blocks
    within ``tolerance_m`` of that opening are ground, and the ground blocks' own heights are
    interpolated linearly (nearest outside their hull) and bilinearly back to the cells.
    Empty blocks take part in neither pass of the opening: filled with a neighbour's value, a
    roof beside a hidden street would count as its own ground. The opening keeps planar slopes;
    interpolating the ground blocks, not the opening, keeps the crests it shaves off. All NaN
    where nothing is measured."""
    import warnings

    import cv2
    from scipy import ndimage
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import QhullError

    k = max(1, int(round(block_m / r.gsd)))
    h, w = r.height.shape
    rows, cols = -(-h // k), -(-w // k)
    z = np.full((rows * k, cols * k), np.nan)
    z[:h, :w] = np.where(has_measurement(r.mask), r.height, np.nan)
    blocks = z.reshape(rows, k, cols, k).transpose(0, 2, 1, 3).reshape(rows, cols, k * k)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-empty blocks
        low = np.nanpercentile(blocks, q, axis=2)
    empty = np.isnan(low)
    if empty.all():
        return np.full((h, w), np.nan)
    size = max(1, int(round(window_m / (k * r.gsd)))) | 1
    eroded = ndimage.minimum_filter(np.where(empty, np.inf, low), size, mode="nearest")
    opened = ndimage.maximum_filter(np.where(np.isfinite(eroded), eroded, -np.inf), size, mode="nearest")
    gr, gc = np.nonzero(~empty & (low - opened <= tolerance_m))
    grid_r, grid_c = np.mgrid[0:rows, 0:cols]
    try:
        dtm = LinearNDInterpolator(np.column_stack([gc, gr]).astype(np.float64), low[gr, gc])(
            np.column_stack([grid_c.ravel(), grid_r.ravel()]).astype(np.float64)).reshape(rows, cols)
    except QhullError:  # too few or collinear ground blocks: nearest only
        dtm = np.full((rows, cols), np.nan)
        dtm[gr, gc] = low[gr, gc]
    outside = np.isnan(dtm)
    if outside.any():
        dtm = dtm[tuple(ndimage.distance_transform_edt(outside, return_distances=False, return_indices=True))]
    # block centres -> cells: resize maps block edges onto cell edges
    up = cv2.resize(dtm.astype(np.float32), (cols * k, rows * k), interpolation=cv2.INTER_LINEAR)
    return up[:h, :w].astype(np.float64)


def _fill_linear(r: Raster, holes: np.ndarray, low_tolerance_m: float | None, ground_tile_m: float,
                 terrain_window_m: float | None = None):
    """Barycentric interpolation of the holes' border cells: (rows, cols, heights,
    uncertainties) of the hole cells inside a border triangle, or None (degenerate border)."""
    from scipy import ndimage
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import QhullError

    measured = has_measurement(r.mask)
    eight = np.ones((3, 3), bool)
    labels = ndimage.label(holes, structure=eight)[0]
    # Only measured cells touching a hole shape the interpolant inside it.
    border = measured & ndimage.binary_dilation(holes, structure=eight)
    br, bc = np.nonzero(border)
    er, ec = np.nonzero(holes)
    try:
        tri = delaunay_2d(np.column_stack([bc, br]).astype(np.float64))
    except QhullError:  # all border cells on a line
        return None
    h_b = r.height[br, bc].astype(np.float64)
    h_fill = h_b
    if low_tolerance_m is not None:
        # The hole each border cell touches (the largest label if it touches two).
        hole_of = ndimage.maximum_filter(np.where(holes, labels, 0), footprint=eight)[br, bc]
        # One ground plane per hole and block of ``ground_tile_m``: the open gaps at a survey's
        # edge form one "hole" hundreds of metres round, and no plane fits that much terrain.
        t = max(1, int(round(ground_tile_m / r.gsd)))
        rows_t, cols_t = r.height.shape[0] // t + 1, r.height.shape[1] // t + 1
        block = (hole_of.astype(np.int64) * rows_t + br // t) * cols_t + bc // t
        _, group = np.unique(block, return_inverse=True)
        n_groups = int(group.max()) + 1
        ground = hole_ground(bc.astype(np.float64), br.astype(np.float64), h_b, group, n_groups)
        if terrain_window_m is not None:
            terrain = terrain_model(r, terrain_window_m)[br, bc]
            near = np.bincount(group, h_b <= terrain + low_tolerance_m, n_groups) / np.bincount(group, None, n_groups)
            ground = np.where(near[group] >= 0.1, np.minimum(ground, terrain), ground)
        h_fill = np.where(h_b > ground + low_tolerance_m, ground, h_b)
    ref = float(np.median(h_b))  # keeps the squares well conditioned
    values = np.column_stack([h_b - ref, (h_b - ref) ** 2, r.uncertainty[br, bc], h_fill - ref])
    lin = LinearNDInterpolator(tri, values)(np.column_stack([ec, er]).astype(np.float64))
    inside = np.isfinite(lin[:, 0])
    h, h2, u, hf = lin[inside].T
    spread2 = np.maximum(h2 - h ** 2, 0)  # barycentric variance of the triangle's corner heights
    return er[inside], ec[inside], hf + ref, np.sqrt(u ** 2 + spread2)


def survey_footprint(ws: DenseWorkspace, r: Raster, ground_z: float | np.ndarray, min_views: int = 2,
                     max_off_nadir_deg: float = 75.0, chunk_cells: int = 1 << 20) -> np.ndarray:
    """Cells of raster ``r`` that at least ``min_views`` photos see: (rows, cols) bool.

    Each cell's centre, at its height ``ground_z`` (CRS height: a scalar for one horizontal
    plane, or (rows, cols) such as :func:`terrain_model`'s bare earth), is projected into every
    photo; a photo sees it when it lands inside the frame, in front, on a ray at most
    ``max_off_nadir_deg`` from straight down (an oblique photo's far field towards the horizon
    drops, its near field counts). Per cell, not per frame corner on one plane: on a slope a
    frame's footprint lies where the slope is, and a plane at the survey's low ground put the
    uphill rim of the held-out rig flights outside it. Occlusion is ignored."""
    off = np.asarray(ws.georef.offset, np.float64)
    rows, cols = r.height.shape
    z = np.broadcast_to(np.asarray(ground_z, np.float64) - off[2], (rows, cols))
    z_lo, z_hi = float(z.min()), float(z.max())
    x = r.x0 + (np.arange(cols) + 0.5) * r.gsd - off[0]
    y = r.y1 - (np.arange(rows) + 0.5) * r.gsd - off[1]
    cos_max = np.cos(np.radians(max_off_nadir_deg))
    count = np.zeros((rows, cols), np.uint16)
    for v in ws.views:
        R, t = v.cam_from_world[:3, :3], v.cam_from_world[:3, 3]
        centre = -R.T @ t
        # Only the cells under the frame between the lowest and highest ground are projected: a
        # survey's photo sees a small part of its raster.
        (ra, rb), (ca, cb) = _frame_window(v, R, centre, z_lo, z_hi, max_off_nadir_deg, r, off)
        step = max(1, chunk_cells // max(cb - ca, 1))
        for r0 in range(ra, rb, step):
            r1 = min(rb, r0 + step)
            ray = np.stack(np.broadcast_arrays(x[None, ca:cb], y[r0:r1, None], z[r0:r1, ca:cb]), -1) - centre
            cam = ray @ R.T
            pix = cam @ v.K.T
            with np.errstate(divide="ignore", invalid="ignore"):
                u, w = pix[..., 0] / pix[..., 2], pix[..., 1] / pix[..., 2]
            count[r0:r1, ca:cb] += ((cam[..., 2] > 0) & (u >= -0.5) & (u <= v.width - 0.5) & (w >= -0.5)
                                    & (w <= v.height - 0.5) & (-ray[..., 2] >= cos_max * np.linalg.norm(ray, axis=-1)))
    return count >= min_views


def _frame_window(v, R: np.ndarray, centre: np.ndarray, z_lo: float, z_hi: float, max_off_nadir_deg: float,
                  r: Raster, off: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]]:
    """(row start, stop), (col start, stop) of the cells of ``r`` that view ``v`` can see on
    ground between local heights ``z_lo`` and ``z_hi``: when every frame corner looks down within
    ``max_off_nadir_deg``, the frame's cross-sections at the two heights bound it (a frustum's
    sections between two planes lie in their hull); else the disc that cone reaches."""
    if centre[2] <= z_hi:
        return (0, r.height.shape[0]), (0, r.height.shape[1])
    corners = np.array([[-0.5, -0.5, 1], [v.width - 0.5, -0.5, 1],
                        [v.width - 0.5, v.height - 0.5, 1], [-0.5, v.height - 0.5, 1]])
    rays = corners @ np.linalg.inv(v.K).T @ R  # world directions (rows)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    if np.all(-rays[:, 2] >= np.cos(np.radians(max_off_nadir_deg))):
        xy = np.concatenate([centre[:2] + rays[:, :2] * ((zz - centre[2]) / rays[:, 2])[:, None]
                             for zz in (z_lo, z_hi)])
    else:
        reach = (centre[2] - z_lo) * np.tan(np.radians(max_off_nadir_deg))
        xy = centre[:2] + np.array([[-reach, -reach], [reach, reach]])
    c = (xy[:, 0] + off[0] - r.x0) / r.gsd
    rr = (r.y1 - xy[:, 1] - off[1]) / r.gsd
    rows, cols = r.height.shape
    return ((int(np.clip(np.floor(rr.min()) - 1, 0, rows)), int(np.clip(np.ceil(rr.max()) + 1, 0, rows))),
            (int(np.clip(np.floor(c.min()) - 1, 0, cols)), int(np.clip(np.ceil(c.max()) + 1, 0, cols))))


def survey_ground(r: Raster, points_z: np.ndarray, window_m: float | None) -> float | np.ndarray:
    """The heights :func:`survey_footprint` projects ``r``'s cells at: :func:`terrain_model`'s
    bare earth (window ``window_m``), or where that is off or has nothing to go on, one plane at
    the 5th percentile of the points' CRS heights ``points_z`` (N,)."""
    if window_m is not None:
        terrain = terrain_model(r, window_m)
        if np.isfinite(terrain).all():
            return terrain
    return float(np.percentile(points_z, 5))


def hillshade(height: np.ndarray, gsd: float, azimuth: float = 315.0, altitude: float = 45.0) -> np.ndarray:
    """Lambertian shade (rows, cols) in [0, 1] of a north-up grid; NaN where height is NaN.

    Light from ``azimuth`` degrees clockwise from north, ``altitude`` degrees above the horizon.
    """
    filled = np.where(np.isfinite(height), height, np.nanmedian(height) if np.isfinite(height).any() else 0)
    d_row, d_col = np.gradient(filled.astype(np.float64), gsd)
    # Rows run south, so dz/dnorth = -dz/drow.
    n = np.stack([-d_col, d_row, np.ones_like(d_col)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    az, alt = np.radians(azimuth), np.radians(altitude)
    light = np.array([np.sin(az) * np.cos(alt), np.cos(az) * np.cos(alt), np.sin(alt)])
    shade = np.clip(n @ light, 0, 1)
    return np.where(np.isfinite(height), shade, np.nan)


# Colour ramp of the relief image: low -> high (green lowlands to white peaks).
_RAMP = np.array([[0.0, 40, 90, 160], [0.2, 60, 150, 80], [0.45, 220, 210, 120],
                  [0.7, 170, 110, 60], [0.9, 120, 100, 90], [1.0, 250, 250, 250]])


def colour_relief(height: np.ndarray, shade: np.ndarray) -> np.ndarray:
    """RGBA uint8 (rows, cols, 4): height ramp over the 2-98 % range, modulated by the shade."""
    valid = np.isfinite(height)
    rgba = np.zeros((*height.shape, 4), np.uint8)
    if not valid.any():
        return rgba
    lo, hi = np.percentile(height[valid], [2, 98])
    t = np.clip((height[valid] - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = np.stack([np.interp(t, _RAMP[:, 0], _RAMP[:, k]) for k in (1, 2, 3)], -1)
    rgb *= (0.35 + 0.65 * shade[valid])[:, None]
    rgba[valid, :3] = np.clip(rgb, 0, 255).astype(np.uint8)
    rgba[valid, 3] = 255
    return rgba


def write_png(path: Path, image: np.ndarray) -> Path:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")
    return path


def write_cog(path: Path, array: np.ndarray, r: Raster, crs: str | None, nodata: float | int,
              blocksize: int = 256, resampling: str = "average") -> Path:
    """One-band Cloud-Optimized GeoTIFF (deflate, internal overviews) of ``array`` on r's grid."""
    import rasterio
    import rasterio.shutil
    from rasterio.io import MemoryFile

    profile = dict(driver="GTiff", width=array.shape[1], height=array.shape[0], count=1,
                   dtype=array.dtype.name, crs=crs, transform=r.transform, nodata=nodata)
    with MemoryFile() as mem:
        with mem.open(**profile) as ds:
            ds.write(array, 1)
        with mem.open() as src, atomic_path(path) as tmp:
            rasterio.shutil.copy(src, tmp, driver="COG", compress="DEFLATE", blocksize=blocksize,
                                 overview_resampling=resampling, overviews="AUTO")
    with rasterio.open(path) as check:  # the COG driver silently drops bad options: verify
        if crs is not None and check.crs is None:
            raise SdlmvsError(f"{path}: GDAL wrote no CRS for {crs}")
    return path


def write_dsm_products(r: Raster, out_tif: Path, crs: str | None, blocksize: int = 256,
                       images: bool = True) -> dict[str, Path | None]:
    """Write the DSM, uncertainty and mask COGs (and PNGs) of a filled raster."""
    stem = out_tif.with_suffix("")
    paths: dict[str, Path | None] = {
        "dsm": write_cog(out_tif, np.where(np.isfinite(r.height), r.height, NODATA).astype(np.float32),
                         r, crs, NODATA, blocksize),
        "uncertainty": write_cog(Path(f"{stem}_uncertainty.tif"),
                                 np.where(np.isfinite(r.uncertainty), r.uncertainty, NODATA).astype(np.float32),
                                 r, crs, NODATA, blocksize),
        "mask": write_cog(Path(f"{stem}_mask.tif"), r.mask, r, crs, 0, blocksize, resampling="nearest"),
        "hillshade": None, "relief": None}
    if images:
        shade = hillshade(r.height, r.gsd)
        grey = np.where(np.isfinite(shade), 30 + 225 * np.nan_to_num(shade), 0)
        filled = r.mask == FILLED
        grey = np.where(filled, 0.55 * grey, grey).astype(np.uint8)  # interpolated cells read darker
        paths["hillshade"] = write_png(Path(f"{stem}_hillshade.png"), grey)
        relief = colour_relief(r.height, np.nan_to_num(shade))
        relief[filled, 3] = 150  # and half transparent in the relief
        paths["relief"] = write_png(Path(f"{stem}_relief.png"), relief)
    return paths


def make_dsm(ws: str | Path, out_tif: str | Path, opts: DsmOptions | None = None) -> DsmResult:
    """Rasterise the fused cloud of a workspace into ``out_tif`` and its siblings.

    Heights are in the CRS's vertical datum of the georef (local z + offset z). A workspace
    in a local levelled frame (no GPS, no GCPs) gets a DSM without CRS, in COLMAP's units.
    """
    opts = opts or DsmOptions()
    out_tif = Path(out_tif)
    if out_tif.suffix.lower() not in (".tif", ".tiff"):
        raise SdlmvsError(f"{out_tif}: the DSM is written as a GeoTIFF (.tif)")
    if not 0 <= opts.percentile <= 100:
        raise SdlmvsError(f"percentile must be in [0, 100], got {opts.percentile}")
    workspace = open_workspace(ws, opts.fusion.depth_type)
    georef = workspace.georef
    if not georef.levelled:
        raise SdlmvsError(f"{workspace.dense.parent}: the model is not georeferenced and not levelled "
                          "(georef.json has no crs); rerun sfm with georeferencing on")
    if georef.crs is None:
        logger.warning("DSM in a local levelled frame: no CRS, heights and cells in COLMAP's arbitrary units")
    # The primary points only: the further samples of a spot many views see would weight its
    # surfaces by view count, and the hole fill's borders and terrain model would move with
    # them (a scratch build that let them in lost filled completeness on both rig flights).
    if opts.points is not None:
        points: FusedPoints = read_ply(opts.points).primaries()
    else:
        points = primary_cloud(workspace, opts.fusion)
    gsd = opts.gsd if opts.gsd is not None else opts.gsd_factor * estimate_gsd(workspace)
    raster = rasterize_cloud(points, np.asarray(georef.offset, float), gsd, opts)
    raster = drop_islands(raster, int(np.ceil(opts.min_island_m2 / gsd ** 2)))
    if opts.fill:
        support = support_points(workspace, opts.fusion, opts.support_min_views)
        raster = raster_with_support(raster, support, np.asarray(georef.offset, float), opts)
        survey = None
        if opts.fill_survey:
            ground = survey_ground(raster, points.xyz[:, 2] + georef.offset[2], opts.survey_terrain_window_m)
            survey = survey_footprint(workspace, raster, ground, opts.survey_min_views)
        raster = fill_gaps(raster, opts.fill_low_tolerance_m, survey=survey, survey_reach_m=opts.survey_reach_m,
                           ground_tile_m=opts.fill_ground_tile_m, terrain_window_m=opts.fill_terrain_window_m)
    paths = write_dsm_products(raster, out_tif, georef.crs, opts.blocksize, opts.images)
    n_meas = int(has_measurement(raster.mask).sum())
    n_sup = int((raster.mask == SUPPORTED).sum())
    n_fill = int((raster.mask == FILLED).sum())
    total = max(n_meas + n_fill, 1)
    logger.info("DSM %dx%d cells at %.3f m (%.1f %% measured, %.1f %% of them by the support cloud only) -> %s",
                *raster.height.shape, gsd, 100 * n_meas / total, 100 * n_sup / max(n_meas, 1), out_tif)
    return DsmResult(dsm=paths["dsm"], uncertainty=paths["uncertainty"], mask=paths["mask"],
                     hillshade=paths["hillshade"], relief=paths["relief"], crs=georef.crs, gsd=gsd,
                     bounds=raster.bounds, shape=raster.height.shape, n_points=len(points),
                     completeness=n_meas / total, filled_fraction=n_fill / total,
                     supported_fraction=n_sup / total)
