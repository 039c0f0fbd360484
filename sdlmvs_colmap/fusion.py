"""Depth-map fusion: per-pixel multi-view geometric consistency -> coloured point cloud.

For every reference view, each depth pixel p (confidence >= ``min_confidence``, DHD sigma
<= ``max_rel_sigma`` x depth) is lifted to the world point X, projected into each source
view j and compared with j's own depth there (the forward-backward check of MVSNet-style
fusion):

* j's depth d_j at the nearest pixel to the projection is lifted back to X_j and projected
  into the reference; the reprojection error |p' - p| must be <= ``max_reproj_px`` and the
  relative depth difference |z' - d| / d <= ``max_rel_depth``.

A pixel is kept when ``min_views`` views (the reference included) agree, or with ``seeing``
"unoccluded" when fewer views can see it, all of those (at least 2 views: the far field of
oblique photos and ground beside tall buildings are in few); the fused point is
the mean of X and the agreeing X_j. Source pixels that agreed with a kept pixel not yet
used are marked used: the points of unused pixels are the *primary* points, each surface
spot once (COLMAP's fusion); a later reference's used pixels give further samples of the
same spots (``emit_once`` off), marked not primary. All of it is vectorised numpy in
float32 over the local (offset) frame, so coordinates stay small.

Per-point attributes carried to the DSM (stored as extra PLY/LAZ attributes):

* ``sigma``: vertical standard deviation (m) of the point from the network's DHD sigma of
  the reference pixel: X = C + d r with r the world ray at camera-z 1, so
  sigma_z = sigma_d |r_z|. It is not divided by sqrt(n_views): errors of one network across
  neighbouring views are correlated, so averaging is not treated as independent. NaN when
  the workspace has no sigma maps.
* ``confidence``: the reference pixel's network confidence (1 without confidence maps).
* ``n_views``: number of agreeing views, the reference included.
* ``primary``: the first sample of its surface spot (above); the primary points alone are the
  cloud fusion makes with ``emit_once``.
* ``interpolated``: a sub-pixel sample (``max_spacing``): where a view's kept pixels lie
  farther apart than the workspace's GSD (the far field of oblique photos), the depth
  bilinear inside its 2x2 quads whose corners were all kept, in horizontal cells that no
  measured point holds; never primary, with its quad corner's other attributes.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import logger
from .atomic import atomic_path
from .errors import SdlmvsError
from .workspace import DenseView, DenseWorkspace, Georef, open_workspace


@dataclass
class FusionOptions:
    """Consistency thresholds and output switches; defaults follow COLMAP/MVSNet fusion."""

    min_views: int = 3  # views that agree on a point, the reference included
    max_reproj_px: float = 1.0
    max_rel_depth: float = 0.01
    min_confidence: float = 0.2  # ignored without confidence maps; 0.5 drops a quarter of the
    # default network's good pixels (its CLID planes spread the mass): bench/end_to_end.py
    # Pixels whose DHD sigma exceeds this fraction of their depth are dropped (None: off;
    # ignored without sigma maps). Off: sigma separates the default network's right and wrong
    # pixels well (AUC 0.93), but on the family-A rig every value lost more right points than
    # wrong ones: 0.04 -> filled DSM 90.2 -> 90.8 %, unfilled grid90 60.0 -> 56.5 %; 0.01 ->
    # 84.7 / 46.6 % (bench/fusion_tolerance.py --max-rel-sigma). The DSM weights by sigma instead.
    max_rel_sigma: float | None = None
    # Pixels whose DHD sigma is at most this fraction of their depth need only 2 agreeing views
    # (None: min_views for all). Off: family-A rig at 0.008, filled DSM 90.6 -> 91.0 %, grid90
    # 60.0 -> 61.4 %; held-out family-B rig 83.7 -> 82.7 % (median 0.182 -> 0.193 m), grid90
    # 52.9 -> 54.0 % (bench/fusion_tolerance.py --two-view-sigma)
    two_view_max_rel_sigma: float | None = None
    max_sources: int = 8  # most-overlapping source views checked per reference
    min_overlap: float = 0.05  # fraction of the reference that must land in a source
    outlier_neighbors: int = 16  # Open3D statistical outlier removal; 0 turns it off
    outlier_std: float = 2.0
    write_laz: bool = True  # also write <out>.laz in real CRS coordinates when georeferenced
    depth_type: str = "auto"  # "geometric", "photometric" or "auto"
    # "unoccluded": a source sees a point when it lands inside it with no nearer depth there
    # (an empty pixel counts as seeing); "all": every source counts (plain min_views). On the
    # family-A oblique flight the unfilled grid's completeness 42 -> 52 %, its median 0.067 ->
    # 0.078 m (bench/completeness.py, docs/results/completeness_A_oblique_seeing.json)
    seeing: str = "unoccluded"
    # True: only the primary points (each surface spot once, COLMAP's fusion). False: every
    # view also emits its agreeing pixels that earlier views already covered, marked not
    # primary: up to n samples of a spot n views see, each on its own view's pixel lattice,
    # so a fine grid of the cloud has fewer empty cells. The DSM and the Poisson mesh use the
    # primary points alone, so they do not change. Family-A steep rig twin (tuning): the
    # unfilled grid90 54.1 -> 59.0 %, its median 0.053 -> 0.055 m, 2.4 x the points
    # (bench/fusion_tolerance.py --emit-once on off; fusion_emit_once_*_s32.json)
    emit_once: bool = False
    # Where a view's kept samples of a surface lie farther apart than this many GSDs (the
    # workspace's median spacing of neighbouring depth pixels), fusion adds samples inside
    # its pixel quads whose four corners were all kept and agree within max_rel_depth: the
    # depth bilinear between them, lifted on the sub-pixel ray. One a horizontal cell of that
    # spacing, and only in cells that hold no measured point, so the far field of oblique
    # photos gets the density of the near field and what was measured stays as it was. They
    # are flagged ``interpolated`` and not primary (the DSM and the mesh ignore them); a quad
    # never spans a hole or a depth step beyond max_rel_depth, so no gap is bridged. None: off.
    # 1: the far field's quads split to the median GSD. Unfilled grid90 of the family-A steep
    # rig twin (tuning) 59.0 -> 62.3 %, its median 0.055 -> 0.059 m, 2.4 % more points (1.5:
    # 60.3 %); held-out B rig 56.5 -> 60.5 %, 0.108 -> 0.119 m; the DSM unchanged
    # (bench/fusion_tolerance.py --max-spacing off 1.5 1; fusion_subpixel_*_s33.json)
    max_spacing: float | None = 1.0


@dataclass
class FusedPoints:
    """Fused cloud in the workspace's local frame (crs coordinates = xyz + georef.offset).

    xyz (N, 3) float64; rgb (N, 3) uint8; normal (N, 3) float32 unit, towards the cameras;
    sigma (N,) float32 vertical std in metres (NaN = unknown); confidence (N,) float32;
    n_views (N,) uint8; primary (N,) bool (None: all primary); interpolated (N,) bool (None:
    none), the sub-pixel samples of ``FusionOptions.max_spacing``.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    normal: np.ndarray
    sigma: np.ndarray
    confidence: np.ndarray
    n_views: np.ndarray
    primary: np.ndarray | None = None
    interpolated: np.ndarray | None = None

    def __post_init__(self):
        if self.primary is None:
            self.primary = np.ones(len(self.xyz), bool)
        if self.interpolated is None:
            self.interpolated = np.zeros(len(self.xyz), bool)

    def __len__(self) -> int:
        return len(self.xyz)

    def subset(self, mask: np.ndarray) -> "FusedPoints":
        return FusedPoints(*(getattr(self, f)[mask] for f in _FIELDS))

    def keep_only(self, mask: np.ndarray) -> None:
        """Drop the points outside ``mask`` in place, field by field: each old array is freed as
        its subset is made, so memory grows by one field rather than by a second cloud."""
        for f in _FIELDS:
            setattr(self, f, getattr(self, f)[mask])

    def primaries(self) -> "FusedPoints":
        """The primary points: each surface spot once (what fusion emits with ``emit_once``)."""
        return self if self.primary.all() else self.subset(self.primary)


_FIELDS = ("xyz", "rgb", "normal", "sigma", "confidence", "n_views", "primary", "interpolated")


def concatenate(chunks: list[FusedPoints]) -> FusedPoints:
    """The points of ``chunks`` in their order, as one cloud."""
    return FusedPoints(*(np.concatenate([getattr(c, f) for c in chunks]) for f in _FIELDS))


@dataclass
class FusionResult:
    ply: Path
    laz: Path | None
    n_points: int
    n_views_used: int
    n_outliers_removed: int
    georef: Georef
    n_primary: int  # the points of the emit-once cloud, the DSM's
    n_interpolated: int = 0  # the sub-pixel samples (FusionOptions.max_spacing)


class _Cam:
    """float32 camera of one map, applied to coordinate arrays (N,) one component at a time
    (much faster than (N, 3) @ (3, 3) products in numpy).

    ``P`` = K [R | t] (3, 4) projects world points; ``M`` = R^T K^-1 (3, 3) maps a pixel to its
    world ray scaled to camera-z 1; ``C`` (3,) is the centre; ``h``, ``w`` the map size.
    """

    def __init__(self, view: DenseView, h: int, w: int):
        K = view.K_at(w, h)
        R, t = view.cam_from_world[:3, :3], view.cam_from_world[:3, 3]
        self.P = (K @ np.column_stack([R, t])).astype(np.float32)
        self.M = (R.T @ np.linalg.inv(K)).astype(np.float32)
        self.C = (-R.T @ t).astype(np.float32)
        self.view_dir = R[2].astype(np.float32)  # optical axis in the world
        self.h, self.w = h, w

    def to_world(self, u: np.ndarray, v: np.ndarray, d: np.ndarray):
        """Pixel-centre (u, v) with depth d (all (N,)) -> world (x, y, z) arrays."""
        M, C = self.M, self.C
        return tuple((M[k, 0] * u + M[k, 1] * v + M[k, 2]) * d + C[k] for k in range(3))

    def project(self, x: np.ndarray, y: np.ndarray, z: np.ndarray):
        """World (x, y, z) arrays -> (u, v, depth); depth <= 0 means behind the camera."""
        P = self.P
        u, v, w = (P[k, 0] * x + P[k, 1] * y + P[k, 2] * z + P[k, 3] for k in range(3))
        with np.errstate(divide="ignore", invalid="ignore"):
            return u / w, v / w, w

    def lookup(self, depth: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray):
        """Nearest-pixel depth (N,) of ``depth`` at (u, v) (0 outside), the flat pixel index and
        whether (u, v, z) is inside this view (in front, nearest pixel in the frame)."""
        ui = np.rint(u)
        vi = np.rint(v)
        inside = (z > 0) & (ui >= 0) & (ui < self.w) & (vi >= 0) & (vi < self.h)
        flat = np.where(inside, vi * self.w + ui, 0).astype(np.int64)
        return np.where(inside, depth.ravel()[flat], 0), flat, inside


def _select_sources(i: int, cams: list[_Cam], depths: list[np.ndarray], opts: FusionOptions) -> list[int]:
    """Source views of reference i ranked by the fraction of its (subsampled) pixels they see."""
    d = depths[i][::8, ::8]
    vv, uu = np.nonzero(d > 0)
    if len(vv) == 0:
        return []
    X = cams[i].to_world(uu.astype(np.float32) * 8, vv.astype(np.float32) * 8, d[vv, uu])
    scores = []
    for j, cam in enumerate(cams):
        if j == i:
            continue
        u, v, z = cam.project(*X)
        inside = (z > 0) & (u > -0.5) & (u < cam.w - 0.5) & (v > -0.5) & (v < cam.h - 0.5)
        scores.append((-inside.mean(), j))
    scores.sort()
    return [j for s, j in scores[: opts.max_sources] if -s >= opts.min_overlap]


def _diff(X: np.ndarray, axis: int) -> np.ndarray:
    """Central difference of a point map along ``axis``, one-sided where a neighbour is NaN."""
    fwd = np.full_like(X, np.nan)
    n = X.shape[axis]
    a = [slice(None)] * 3
    b = [slice(None)] * 3
    a[axis], b[axis] = slice(0, n - 1), slice(1, n)
    fwd[tuple(a)] = X[tuple(b)] - X[tuple(a)]  # X[i+1] - X[i] stored at i
    bwd = np.full_like(X, np.nan)
    bwd[tuple(b)] = fwd[tuple(a)]  # X[i] - X[i-1] stored at i
    central = (fwd + bwd) / 2
    out = np.where(np.isfinite(central), central, fwd)
    return np.where(np.isfinite(out), out, bwd)


def _normals_from_depth(cam: _Cam, depth: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """World normals (len(idx), 3) at flat pixels ``idx`` from depth differences (central,
    one-sided at borders and depth holes), facing the camera; 0 for isolated pixels."""
    h, w = depth.shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    X = np.stack(cam.to_world(uu, vv, depth), -1)
    X[depth <= 0] = np.nan
    n = np.cross(_diff(X, 1).reshape(-1, 3)[idx], _diff(X, 0).reshape(-1, 3)[idx])
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.nan_to_num(n / norm)
    n[(n @ cam.view_dir) > 0] *= -1  # the optical axis points away from the visible side
    return n.astype(np.float32)


def median_spacing(cams: list[_Cam], depths: list[np.ndarray], stride: int = 4) -> float:
    """The workspace's GSD: the median world distance (m) between horizontally neighbouring
    depth pixels (every ``stride``-th row) over all maps; NaN without any such pair."""
    gaps = []
    for cam, depth in zip(cams, depths):
        d = depth[::stride]
        v, u = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]].astype(np.float32)
        X = np.stack(cam.to_world(u, v, d), -1)
        both = (d[:, 1:] > 0) & (d[:, :-1] > 0)
        gaps.append(np.linalg.norm(X[:, 1:] - X[:, :-1], axis=-1)[both])
    gaps = np.concatenate(gaps) if gaps else np.empty(0)
    return float(np.median(gaps)) if gaps.size else float("nan")


def quad_samples(cam: _Cam, depth: np.ndarray, kept: np.ndarray, spacing: float, max_rel_depth: float,
                 max_split: int = 4):
    """Sub-pixel samples of one view's depth where its kept pixels lie more than ``spacing`` m apart.

    A quad is 2x2 pixels (v, u)..(v+1, u+1), all ``kept`` (h, w) bool and within
    ``max_rel_depth`` of each other in depth (so no depth step). One whose longest world edge
    L > ``spacing`` is split n = min(ceil(L / spacing), ``max_split``) ways a side (L within 1 %
    of ``spacing`` is not split); its samples are the depth bilinear between the corners at
    (u + i/n, v + j/n), 0 <= i, j < n except the corner (0, 0) itself, lifted on that
    sub-pixel's ray. Returns the world points (M, 3) float32 and the flat pixel (M,) of each
    sample's quad corner (v, u).
    """
    w = depth.shape[1]
    c = [depth[:-1, :-1], depth[:-1, 1:], depth[1:, :-1], depth[1:, 1:]]  # d00, d01, d10, d11
    ok = kept[:-1, :-1] & kept[:-1, 1:] & kept[1:, :-1] & kept[1:, 1:]
    ok &= np.maximum.reduce(c) <= (1 + max_rel_depth) * np.minimum.reduce(c)
    vv, uu = np.nonzero(ok)
    none = np.empty((0, 3), np.float32), np.empty(0, np.int64)
    if len(vv) == 0:
        return none
    d = [q[vv, uu] for q in c]
    u0, v0 = uu.astype(np.float32), vv.astype(np.float32)
    X = [np.stack(cam.to_world(u0 + du, v0 + dv, dq), -1) for dq, (du, dv) in zip(d, ((0, 0), (1, 0), (0, 1), (1, 1)))]
    edge = np.maximum.reduce([np.linalg.norm(X[a] - X[b], axis=-1) for a, b in ((0, 1), (0, 2), (1, 3), (2, 3))])
    n = np.minimum(np.ceil(edge / spacing - 0.01), max_split).astype(np.int32)  # 0.01: equal ones stay whole
    xs, parents = [], []
    for k in range(2, max_split + 1):
        sel = np.flatnonzero(n == k)
        if len(sel) == 0:
            continue
        for i in range(k):
            for j in range(k):
                if i == 0 and j == 0:
                    continue
                s, t = np.float32(i / k), np.float32(j / k)
                dq = ((1 - s) * (1 - t) * d[0][sel] + s * (1 - t) * d[1][sel]
                      + (1 - s) * t * d[2][sel] + s * t * d[3][sel])
                xs.append(np.stack(cam.to_world(u0[sel] + s, v0[sel] + t, dq), -1))
                parents.append(vv[sel].astype(np.int64) * w + uu[sel])
    if not xs:
        return none
    return np.concatenate(xs), np.concatenate(parents)


def subpixel_samples(chunks: list[FusedPoints], kept: list[tuple[int, np.ndarray, int]], cams: list[_Cam],
                     depths: list[np.ndarray], spacing: float, max_rel_depth: float,
                     max_cells: int = 100_000_000) -> FusedPoints | None:
    """The sub-pixel samples of ``FusionOptions.max_spacing`` for the fused points ``chunks``.

    ``kept``: per view that kept pixels, its index, the flat pixels kept (sorted) and the chunk
    of their fused points. Each view's :func:`quad_samples` are thinned to one per horizontal
    ``spacing`` m cell that holds no fused point nor an earlier sample (an occupancy raster over
    the fused points' extent, coarser where ``max_cells`` cells would not cover it; samples
    outside it are dropped); each inherits its quad corner's attributes. None when there is none.
    """
    lo = np.min([c.xyz[:, :2].min(0) for c in chunks], 0)
    hi = np.max([c.xyz[:, :2].max(0) for c in chunks], 0)
    cell = max(spacing, float(np.sqrt(np.prod(hi - lo) / max_cells)))
    shape = (int((hi[1] - lo[1]) / cell) + 1, int((hi[0] - lo[0]) / cell) + 1)

    def cells(xyz: np.ndarray) -> np.ndarray:  # flat raster cell (N,), -1 outside
        i = np.floor((xyz[:, 1] - lo[1]) / cell).astype(np.int64)
        j = np.floor((xyz[:, 0] - lo[0]) / cell).astype(np.int64)
        inside = (i >= 0) & (j >= 0) & (i < shape[0]) & (j < shape[1])
        return np.where(inside, i * shape[1] + j, -1)

    taken = np.zeros(shape[0] * shape[1], bool)
    for c in chunks:
        k = cells(c.xyz)
        taken[k[k >= 0]] = True
    out: list[FusedPoints] = []
    for i, k_idx, c in kept:
        mask = np.zeros(depths[i].size, bool)
        mask[k_idx] = True
        xyz, corner = quad_samples(cams[i], depths[i], mask.reshape(depths[i].shape), spacing, max_rel_depth)
        if len(corner) == 0:
            continue
        xyz = xyz.astype(np.float64)
        k = cells(xyz)
        fresh = np.flatnonzero(k >= 0)
        fresh = fresh[~taken[k[fresh]]]
        if len(fresh) == 0:
            continue
        order = np.argsort(k[fresh], kind="stable")  # the first sample of each new cell
        ks = k[fresh][order]
        sel = np.sort(fresh[order[np.r_[True, ks[1:] != ks[:-1]]]])
        taken[k[sel]] = True
        more = chunks[c].subset(np.searchsorted(k_idx, corner[sel]))
        more.xyz = xyz[sel]
        more.primary[:] = False
        more.interpolated[:] = True
        out.append(more)
    return concatenate(out) if out else None


def read_reliable_depth(ws: DenseWorkspace, view: DenseView, opts: FusionOptions) -> np.ndarray:
    """``view``'s depth map (h, w), 0 where the network's confidence is below
    ``min_confidence`` or its DHD sigma above ``max_rel_sigma`` x depth (maps it lacks: no test)."""
    d = ws.read_depth(view)
    conf = ws.read_confidence(view, d.shape)
    if conf is not None:
        d[conf < opts.min_confidence] = 0
    if opts.max_rel_sigma is not None:
        sigma = ws.read_sigma(view, d.shape)
        if sigma is not None:
            d[sigma > opts.max_rel_sigma * d] = 0
    return d


def fuse_points(ws: DenseWorkspace | str | Path, opts: FusionOptions | None = None) -> FusedPoints:
    """Fuse the depth maps of a workspace into a point cloud (in memory, local frame)."""
    opts = opts or FusionOptions()
    if opts.min_views < 1:
        raise SdlmvsError("min_views must be at least 1")
    if opts.seeing not in ("all", "unoccluded"):
        raise SdlmvsError(f"fusion seeing must be 'all' or 'unoccluded', got {opts.seeing!r}")
    if not isinstance(ws, DenseWorkspace):
        ws = open_workspace(ws, opts.depth_type)
    views = ws.views
    # All depth maps stay in memory (4 bytes a pixel: 154 MB for 20 maps of 1600x1200);
    # everything else is read per reference view.
    depths, cams = [], []
    for view in views:
        d = read_reliable_depth(ws, view, opts)
        depths.append(d)
        cams.append(_Cam(view, *d.shape))
    used = [np.zeros(d.shape, bool) for d in depths]
    chunks: list[FusedPoints] = []
    spacing = None
    if opts.max_spacing is not None:
        spacing = opts.max_spacing * median_spacing(cams, depths)
        spacing = spacing if np.isfinite(spacing) and spacing > 0 else None
    kept: list[tuple[int, np.ndarray, int]] = []  # for the sub-pixel samples
    for i, view in enumerate(views):
        cam, depth = cams[i], depths[i]
        sources = _select_sources(i, cams, depths, opts)
        idx = np.flatnonzero((depth > 0) & ~used[i]) if opts.emit_once else np.flatnonzero(depth > 0)
        if len(idx) == 0 or len(sources) + 1 < opts.min_views:
            logger.debug("%s: %d candidate pixels, %d sources; nothing fused", view.name, len(idx), len(sources))
            continue
        v0 = (idx // cam.w).astype(np.float32)
        u0 = (idx % cam.w).astype(np.float32)
        d0 = depth.ravel()[idx]
        X = cam.to_world(u0, v0, d0)
        count = np.ones(len(idx), np.int32)
        can_see = np.ones(len(idx), np.int32)
        acc = [c.copy() for c in X]
        agreed: list[tuple[int, np.ndarray, np.ndarray]] = []
        for j in sources:
            src = cams[j]
            u, v, z = src.project(*X)
            dj, flat, inside = src.lookup(depths[j], u, v, z)
            Xj = src.to_world(u, v, dj)
            u2, v2, z2 = cam.project(*Xj)
            with np.errstate(invalid="ignore"):
                ok = (dj > 0) & (np.abs(z2 - d0) <= opts.max_rel_depth * d0)
                ok &= (u2 - u0) ** 2 + (v2 - v0) ** 2 <= opts.max_reproj_px ** 2
            count += ok
            if opts.seeing == "unoccluded":
                can_see += inside & ((dj == 0) | (dj >= z * (1 - opts.max_rel_depth)))
            for a, c in zip(acc, Xj):
                a[ok] += c[ok]
            sel = np.flatnonzero(ok)
            agreed.append((j, sel, flat[sel]))
        if opts.seeing == "unoccluded":
            need = np.clip(can_see, 2, opts.min_views)
        else:
            need = np.full_like(count, opts.min_views)
        sigma_map = ws.read_sigma(view, depth.shape)
        if opts.two_view_max_rel_sigma is not None and sigma_map is not None:
            sure = sigma_map.ravel()[idx] <= opts.two_view_max_rel_sigma * d0
            need = np.where(sure, np.minimum(need, 2), need)
        keep = count >= need
        first = ~used[i].ravel()[idx]
        for j, sel, flat in agreed:  # only new spots consume: the primary points stay emit_once's
            used[j].ravel()[flat[(keep & first)[sel]]] = True
        n_keep = int(keep.sum())
        logger.debug("%s: %d of %d pixels kept with %d sources", view.name, n_keep, len(idx), len(sources))
        if n_keep == 0:
            continue
        k_idx = idx[keep]
        xyz = np.stack([a[keep] for a in acc], -1) / count[keep, None]
        rgb = ws.read_image(view, depth.shape).reshape(-1, 3)[k_idx]
        normal_map = ws.read_normal(view, depth.shape)
        if normal_map is not None:
            R = view.cam_from_world[:3, :3].astype(np.float32)
            normal = normal_map.reshape(-1, 3)[k_idx].astype(np.float32) @ R  # camera -> world
        else:
            normal = _normals_from_depth(cam, depth, k_idx)
        if sigma_map is not None:
            M = cam.M[2]  # z of the world ray at camera-z 1
            rays_z = M[0] * u0[keep] + M[1] * v0[keep] + M[2]
            sigma = (sigma_map.ravel()[k_idx] * np.abs(rays_z)).astype(np.float32)
        else:
            sigma = np.full(n_keep, np.nan, np.float32)
        conf = ws.read_confidence(view, depth.shape)
        confidence = conf.ravel()[k_idx].astype(np.float32) if conf is not None else np.ones(n_keep, np.float32)
        chunks.append(FusedPoints(xyz.astype(np.float64), rgb, normal, sigma, confidence,
                                  np.minimum(count[keep], 255).astype(np.uint8), first[keep]))
        if spacing is not None:
            kept.append((i, k_idx, len(chunks) - 1))
    if not chunks:
        raise SdlmvsError(f"{ws.dense}: no point passed the consistency checks "
                          f"(min_views={opts.min_views}); check the depth maps or relax the thresholds")
    more = subpixel_samples(chunks, kept, cams, depths, spacing, opts.max_rel_depth) if spacing else None
    if more is not None:
        logger.debug("%d sub-pixel samples where the views' pixels lie over %.3f m apart", len(more), spacing)
        chunks.append(more)
    return concatenate(chunks)


def remove_outliers(points: FusedPoints, neighbors: int, std_ratio: float,
                    strip_points: int = 2_000_000) -> FusedPoints:
    """Open3D statistical outlier removal on the positions; returns the inliers.

    The primary points are judged among themselves, so they are the inliers of the emit-once
    cloud and the DSM and Poisson mesh made of them do not change; the further samples are
    judged among all points. Open3D's k-NN search holds about 300 bytes a point, so large
    clouds are processed in equal-count strips along their longer horizontal axis
    (``strip_points`` each, with a margin of 5 % of the strip width whose points only serve
    as neighbours): 3 GB less peak memory on 10 M points, the same decisions away from strip edges.
    """
    return points.subset(outlier_free(points, neighbors, std_ratio, strip_points))


def outlier_free(points: FusedPoints, neighbors: int, std_ratio: float,
                 strip_points: int = 2_000_000) -> np.ndarray:
    """(N,) bool: the inliers of :func:`remove_outliers`."""
    if neighbors <= 0 or len(points) <= neighbors:
        return np.ones(len(points), bool)
    keep = _inliers(points.xyz, neighbors, std_ratio, strip_points)
    if not points.primary.all():
        first = np.flatnonzero(points.primary)
        keep[first] = _inliers(points.xyz[first], neighbors, std_ratio, strip_points)
    return keep


def _inliers(xyz: np.ndarray, neighbors: int, std_ratio: float, strip_points: int) -> np.ndarray:
    """(N,) bool: the statistical outlier test of :func:`remove_outliers` on positions (N, 3)."""
    import open3d as o3d

    n = len(xyz)
    if n <= neighbors:
        return np.ones(n, bool)
    xyz = xyz.astype(np.float32)
    axis = int(np.ptp(xyz[:, 1]) > np.ptp(xyz[:, 0]))
    coord = xyz[:, axis]
    n_strips = max(1, int(np.ceil(n / strip_points)))
    edges = np.quantile(coord, np.linspace(0, 1, n_strips + 1))
    keep = np.zeros(n, bool)
    for k in range(n_strips):
        lo, hi = edges[k], edges[k + 1]
        margin = 0.05 * (hi - lo)
        core = (coord >= lo) & ((coord < hi) if k < n_strips - 1 else (coord <= hi))
        sel = np.flatnonzero((coord >= lo - margin) & (coord <= hi + margin))
        if len(sel) <= neighbors:
            keep[sel] = core[sel]
            continue
        pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz[sel]))
        _, mask = pcd.remove_statistical_outliers(nb_neighbors=neighbors, std_ratio=std_ratio)
        inlier = mask.numpy().astype(bool)
        core_sel = core[sel]
        keep[sel[core_sel]] = inlier[core_sel]
    return keep


def primary_cloud(ws: DenseWorkspace | str | Path, opts: FusionOptions) -> FusedPoints:
    """The emit-once cloud of ``ws`` (``opts`` otherwise), outliers removed: what the DSM and the
    Poisson mesh are made of, without the further samples they would drop anyway."""
    opts = replace(opts, emit_once=True, max_spacing=None)
    points = fuse_points(ws, opts)
    points.keep_only(outlier_free(points, opts.outlier_neighbors, opts.outlier_std))
    return points


def to_open3d(points: FusedPoints):
    """``o3d.t.geometry.PointCloud`` with colors (uint8), normals and the extra attributes."""
    import open3d as o3d

    T = o3d.core.Tensor
    pcd = o3d.t.geometry.PointCloud(T(points.xyz.astype(np.float32)))
    pcd.point.colors = T(np.ascontiguousarray(points.rgb))
    pcd.point.normals = T(np.ascontiguousarray(points.normal, np.float32))
    pcd.point.sigma = T(points.sigma.reshape(-1, 1).astype(np.float32))
    pcd.point.confidence = T(points.confidence.reshape(-1, 1).astype(np.float32))
    pcd.point.n_views = T(points.n_views.reshape(-1, 1).astype(np.uint8))
    pcd.point.primary = T(points.primary.reshape(-1, 1).astype(np.uint8))
    pcd.point.interpolated = T(points.interpolated.reshape(-1, 1).astype(np.uint8))
    return pcd


def write_ply(points: FusedPoints, path: str | Path) -> Path:
    """Binary PLY via Open3D with x y z, nx ny nz, red green blue (uchar), sigma, confidence, n_views,
    primary and interpolated (uchar 0/1)."""
    import open3d as o3d

    path = Path(path)
    with atomic_path(path) as tmp:
        if not o3d.t.io.write_point_cloud(str(tmp), to_open3d(points)):
            raise SdlmvsError(f"{path}: Open3D could not write the point cloud")
    return path


def read_ply(path: str | Path) -> FusedPoints:
    """Read a fused PLY written by :func:`write_ply` (or any PLY with positions)."""
    import open3d as o3d

    path = Path(path)
    if not path.exists():
        raise SdlmvsError(f"{path}: no such point cloud")
    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point or len(pcd.point.positions) == 0:
        raise SdlmvsError(f"{path}: empty or unreadable point cloud")
    n = len(pcd.point.positions)

    def attr(name, default):
        return pcd.point[name].numpy() if name in pcd.point else default

    rgb = attr("colors", np.full((n, 3), 128, np.uint8))
    if rgb.dtype != np.uint8:  # float colours in [0, 1]
        rgb = np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8)
    return FusedPoints(
        xyz=pcd.point.positions.numpy().astype(np.float64), rgb=rgb,
        normal=attr("normals", np.zeros((n, 3), np.float32)).astype(np.float32),
        sigma=attr("sigma", np.full((n, 1), np.nan, np.float32)).reshape(-1).astype(np.float32),
        confidence=attr("confidence", np.ones((n, 1), np.float32)).reshape(-1).astype(np.float32),
        n_views=attr("n_views", np.ones((n, 1), np.uint8)).reshape(-1).astype(np.uint8),
        primary=attr("primary", np.ones((n, 1), np.uint8)).reshape(-1) != 0,
        interpolated=attr("interpolated", np.zeros((n, 1), np.uint8)).reshape(-1) != 0)


def write_laz(points: FusedPoints, path: str | Path, georef: Georef, chunk: int = 1_000_000) -> Path:
    """LAS 1.4 point format 7 (compressed when ``path`` ends in .laz) in real CRS coordinates.

    Header offsets = georef offset and scales = 1 mm, so the stored integers are the local
    coordinates in millimetres and X = local + offset exactly; the CRS goes in a WKT VLR.
    sigma, confidence, n_views and the normals are extra-byte dimensions; the points that are
    not primary carry the LAS overlap flag (redundant samples, as in overlapping swaths), and
    the sub-pixel samples of ``FusionOptions.max_spacing`` the synthetic flag as well.
    Written ``chunk`` points at a time: a record of the whole cloud at once was the fuse stage's
    peak memory.
    """
    import laspy
    import pyproj

    if georef.crs is None:
        raise SdlmvsError("LAZ output needs a georeferenced workspace (georef.json with a crs)")
    path = Path(path)
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.offsets = np.asarray(georef.offset, np.float64)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.add_crs(pyproj.CRS.from_user_input(georef.crs))
    header.add_extra_dims([
        laspy.ExtraBytesParams("sigma", np.float32, "vertical std from DHD sigma (m)"),
        laspy.ExtraBytesParams("confidence", np.float32, "network confidence"),
        laspy.ExtraBytesParams("n_views", np.uint8, "views agreeing on the point"),
        laspy.ExtraBytesParams("normal_x", np.float32), laspy.ExtraBytesParams("normal_y", np.float32),
        laspy.ExtraBytesParams("normal_z", np.float32)])
    with atomic_path(path) as tmp:
        with laspy.open(tmp, mode="w", header=header, do_compress=path.suffix.lower() == ".laz") as writer:
            for start in range(0, len(points), chunk):
                part = points.subset(slice(start, start + chunk))
                rec = laspy.ScaleAwarePointRecord.zeros(len(part), header=header)
                world = part.xyz + georef.offset
                rec.x, rec.y, rec.z = world[:, 0], world[:, 1], world[:, 2]
                rgb16 = part.rgb.astype(np.uint16) * 257  # LAS colour is 16 bit
                rec.red, rec.green, rec.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
                rec.sigma, rec.confidence, rec.n_views = part.sigma, part.confidence, part.n_views
                rec.normal_x, rec.normal_y, rec.normal_z = part.normal.T
                rec.overlap = (~part.primary).astype(np.uint8)
                rec.synthetic = part.interpolated.astype(np.uint8)
                writer.write_points(rec)
    return path


def fuse(ws: str | Path, out_ply: str | Path, opts: FusionOptions | None = None) -> FusionResult:
    """Fuse a dense workspace (``WS`` or ``WS/dense``) into ``out_ply`` (and ``.laz`` beside it).

    The PLY is in the workspace's local frame (the COLMAP model's frame); the LAZ, written
    when the workspace has a crs and ``opts.write_laz``, is in real CRS coordinates.
    """
    opts = opts or FusionOptions()
    out_ply = Path(out_ply)
    if out_ply.suffix.lower() != ".ply":
        raise SdlmvsError(f"{out_ply}: the fused cloud is written as .ply")
    workspace = open_workspace(ws, opts.depth_type)
    points = fuse_points(workspace, opts)
    n_raw = len(points)
    # in place: a subset beside the whole cloud was the stage's peak memory
    points.keep_only(outlier_free(points, opts.outlier_neighbors, opts.outlier_std))
    write_ply(points, out_ply)
    laz = None
    if opts.write_laz and workspace.georef.crs is not None:
        laz = write_laz(points, out_ply.with_suffix(".laz"), workspace.georef)
    logger.info("fused %d points (%d primary, %d sub-pixel) from %d views (%d outliers removed) -> %s",
                len(points), int(points.primary.sum()), int(points.interpolated.sum()), len(workspace.views),
                n_raw - len(points), out_ply)
    return FusionResult(ply=out_ply, laz=laz, n_points=len(points), n_views_used=len(workspace.views),
                        n_outliers_removed=n_raw - len(points), georef=workspace.georef,
                        n_primary=int(points.primary.sum()), n_interpolated=int(points.interpolated.sum()))
