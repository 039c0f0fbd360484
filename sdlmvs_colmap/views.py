"""Source-view selection and depth ranges per reference image, from the sparse model.

Sources follow COLMAP's PatchMatch heuristic (``mvs/model.cc``): rank the other images by
the number of 3D points they share with the reference, after dropping pairs whose 75th
percentile triangulation angle is below 1 degree (too little parallax to measure depth).
One change: the shared-point count is down-weighted by the angle between the two optical
axes beyond ``axis_angle_free_deg`` (a half-Gaussian of ``axis_angle_sigma_deg``). The
network was trained on near-parallel views (plane-sweep stereo compares patches that look
alike); PatchMatch picks its sources per pixel and copes, but a whole-image network fed an
oblique photo and one tilted the other way sees two different pictures of the same facade.
On nadir flights all axes are within a few degrees and nothing changes; on an oblique
survey (photos tilted forward, right, back, left in turn) sources tilted the same way are
preferred, and the others only fill in. A second change: sources are picked one at a time,
each scoring its shared tie points by ``coverage_decay`` to the power of the picked sources
that already see them, so later picks cover the parts of the reference that the earlier ones
miss (the far field of an oblique photo is often in one source or none, and a pixel's depth
is only as good as the sources that see it: on three family-A oblique photos 11 % of the
pixels in no source and 30 % of those in one are within 0.5 m, against 54 % of those in
three; ``bench/slab_depth.py``).
The depth range is the 1st-99th percentile of the reference's sparse point depths, widened
by 0.75 / 1.25. Points seen in three or more images set it when the image has
``min_points`` of them: a two-view point has no redundancy, and on repetitive texture
(tiled roofs, fields, a mirror-tiled generator's ground) false matches that lie on their
epipolar lines triangulate hundreds of metres below the ground and stretch the range five
times (the network then spreads its planes over empty space). An image that sees too few
points takes its range from its sources (union of their ranges) and is flagged ``fallback``.

Each image also gets a **scene slab**: the scene's dominant plane (normal from a PCA of the
same tie points, oriented towards the cameras: the local vertical on an aerial survey) and the
range of heights above it that the image's points span, widened. Densify turns it into a
per-pixel depth range (:func:`~sdlmvs_colmap.geometry.slab_depth_range`), so stage 1's planes
sweep heights rather than camera depths: planes parallel to the ground, as in Gallup et al.,
"Real-time plane-sweeping stereo with multiple sweeping directions" (CVPR 2007). On an oblique
photo the ground then lies on one plane of the cost volume (as on the nadir photos the
network learned from) and each pixel's planes cover only the heights where the scene can be,
instead of the whole image's depth span. The paper samples one [d_min, d_max] per image;
this per-pixel range is our interpretation for oblique views (nadir views get fronto-parallel
planes either way). No slab when the points are not plane-like (``slab_planarity``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix

from . import logger
from .errors import SdlmvsError


@dataclass
class ViewOptions:
    """``num_views`` counts the reference: 5 means the reference plus 4 sources."""

    num_views: int = 5
    min_triangulation_angle_deg: float = 1.0
    angle_percentile: float = 75.0
    depth_percentiles: tuple[float, float] = (1.0, 99.0)
    depth_widen: tuple[float, float] = (0.75, 1.25)
    min_points: int = 20
    range_min_track: int = 3  # points in this many images set the depth range (when min_points have it)
    axis_angle_free_deg: float = 15.0  # optical axes this close count fully
    axis_angle_sigma_deg: float = 10.0  # beyond that, weight exp(-excess^2 / 2 sigma^2)
    slab: bool = True  # per-pixel depth ranges from the scene slab (module docstring)
    # below / above the points' 1st-99th percentile heights: this fraction of the camera's height
    # over them, plus a quarter of their own spread. Generous above: towers and trees often have
    # no tie points on top (on the held-out family-B flight, 3+-view points reach 22 m, roofs 46 m).
    slab_margin: tuple[float, float] = (0.05, 0.25)
    slab_planarity: float = 0.1  # smallest / middle PCA variance above which there is no slab
    # Sources are picked one at a time; a tie point already seen by c picked sources counts
    # coverage_decay ** c towards the next pick (1: COLMAP's plain shared-point ranking).
    coverage_decay: float = 0.5


@dataclass
class ViewSelection:
    sources: list[str]  # best first
    depth_min: float  # metres, camera z of the reference
    depth_max: float
    fallback: bool  # depth range borrowed from neighbours (too few own points)
    n_points: int  # sparse points seen by the reference
    scores: list[float]  # shared 3D points per source, weighted by the optical-axis angle
    # (n_x, n_y, n_z, h_min, h_max): the reference's scene lies where h_min <= n . X <= h_max
    slab: tuple[float, float, float, float, float] | None = None


def _pose_data(rec):
    """Per registered image: name, centre (3,), cam_from_world (3, 4), observed point ids."""
    out = {}
    for img_id in rec.reg_image_ids():
        im = rec.image(img_id)
        pids = np.array([p.point3D_id for p in im.points2D if p.has_point3D()], dtype=np.int64)
        out[img_id] = (im.name, np.asarray(im.projection_center()), im.cam_from_world().matrix(), np.unique(pids))
    return out


def _axis_weight(Ti: np.ndarray, Tj: np.ndarray, opts: ViewOptions) -> float:
    """Weight in (0, 1] of a pair from the angle between the optical axes (rows 2 of R)."""
    cos = float(np.clip(np.dot(Ti[2, :3], Tj[2, :3]), -1.0, 1.0))
    excess = max(0.0, np.degrees(np.arccos(cos)) - opts.axis_angle_free_deg)
    return float(np.exp(-0.5 * (excess / opts.axis_angle_sigma_deg) ** 2))


def _pick_sources(i: int, scores: dict[int, float], shared_ids: dict, own_ids: np.ndarray,
                  opts: ViewOptions) -> list[tuple[int, float]]:
    """``num_views - 1`` (source, score) pairs of reference ``i``, best first, picked greedily.

    A whole-image network compares each pixel with the sources that see it, and a pixel no
    source sees gets no depth (on an oblique survey the far field of a photo is often in one
    source or none): each pick scores its shared tie points by ``coverage_decay ** c`` (c: picked
    sources that already see the point) times the pair's axis weight, so later picks fill in
    the parts of the reference the earlier ones miss. The first pick is COLMAP's best pair.
    """
    seen = np.zeros(len(own_ids), np.int32)
    where = {j: np.searchsorted(own_ids, shared_ids[min(i, j), max(i, j)]) for j in scores}
    weight = {j: scores[j] / max(len(where[j]), 1) for j in scores}  # the axis weight
    picked: list[tuple[int, float]] = []
    left = dict(scores)
    while left and len(picked) < opts.num_views - 1:
        gains = {j: weight[j] * float(np.sum(opts.coverage_decay ** seen[where[j]])) for j in left}
        j = min(gains, key=lambda k: (-gains[k], k))
        picked.append((j, scores[j]))
        seen[where[j]] += 1
        del left[j]
    return picked


def scene_normal(xyz: np.ndarray, centres: np.ndarray, planarity: float) -> np.ndarray | None:
    """Unit normal (3,) of the points' best-fit plane, on the cameras' side; None when the
    points are not plane-like (smallest / middle PCA variance above ``planarity``)."""
    for _ in range(3):
        if len(xyz) < 3:
            return None
        evals, evecs = np.linalg.eigh(np.cov((xyz - xyz.mean(0)).T))
        # the thinnest axis by interquartile range: a few false matches hundreds of metres below
        # the ground can make the variance along it the largest
        h = xyz @ evecs
        q1, q3 = np.percentile(h, (25, 75), axis=0)
        n = evecs[:, int(np.argmin(q3 - q1))]
        lo, hi = np.percentile(xyz @ n, (2, 98))
        xyz = xyz[(xyz @ n >= lo) & (xyz @ n <= hi)]  # refit without the points far off the plane
    evals, evecs = np.linalg.eigh(np.cov((xyz - xyz.mean(0)).T))
    n = evecs[:, 0]
    if evals[1] <= 0 or evals[0] > planarity * evals[1]:
        return None
    return n if n @ (centres.mean(0) - xyz.mean(0)) > 0 else -n


def slab_heights(heights: np.ndarray, camera_height: float, margin: tuple[float, float] = (0.05, 0.25),
                 percentiles: tuple[float, float] = (1.0, 99.0)) -> tuple[float, float]:
    """Height range (lo, hi) of one image's slab from its points' heights along the normal.

    margin: below / above the points' percentile heights, this fraction of the camera's
    height over them (plus a quarter of their own spread). Training draws slabs with it too
    (``model/data.py``), so the network sees the ranges densify hands it.
    """
    a, q1, q3, b = np.percentile(heights, (percentiles[0], 25, 75, percentiles[1]))
    # false matches lie below the ground (behind it, seen from above); tall objects are real
    a = max(a, q1 - 1.5 * (q3 - q1))  # Tukey's lower fence
    above = abs(camera_height - b)
    spread = 0.25 * (b - a)
    return float(a - spread - margin[0] * above), float(b + spread + margin[1] * above)


def select_views(rec, opts: ViewOptions = ViewOptions()) -> dict[str, ViewSelection]:
    """Sources and depth range for every registered image of a ``pycolmap.Reconstruction``.

    Images with no valid partner get an empty source list (densify skips them); images with
    fewer than ``opts.min_points`` own points use their sources' depth ranges.
    """
    if opts.num_views < 2:
        raise SdlmvsError(f"--views must be at least 2 (reference + 1 source), got {opts.num_views}")
    data = _pose_data(rec)
    if len(data) < 2:
        raise SdlmvsError(f"the model has {len(data)} registered image(s); multi-view stereo needs 2")
    ids = sorted(data)
    all_pids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
    xyz = np.array([rec.point3D(int(p)).xyz for p in all_pids]) if len(all_pids) else np.zeros((0, 3))
    track = np.array([rec.point3D(int(p)).track.length() for p in all_pids], dtype=np.int64)
    min_angle = np.radians(opts.min_triangulation_angle_deg)

    # Co-visibility counts from the sparse image x point incidence matrix, so only pairs that
    # share points are examined (the number of pairs grows with the square of the images).
    rows = np.concatenate([np.full(len(data[i][3]), k) for k, i in enumerate(ids)])
    cols = np.searchsorted(all_pids, np.concatenate([data[i][3] for i in ids]))
    A = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ids), len(all_pids)))
    covis = (A @ A.T).tocoo()
    score = {i: {} for i in ids}
    shared_ids: dict[tuple[int, int], np.ndarray] = {}
    for a, b in zip(covis.row, covis.col):
        if a < b:
            i, j = ids[a], ids[b]
            shared = np.intersect1d(data[i][3], data[j][3], assume_unique=True)
            pts = xyz[np.searchsorted(all_pids, shared)]
            ri, rj = pts - data[i][1], pts - data[j][1]
            cos = np.sum(ri * rj, 1) / (np.linalg.norm(ri, axis=1) * np.linalg.norm(rj, axis=1) + 1e-12)
            if np.percentile(np.arccos(np.clip(cos, -1, 1)), opts.angle_percentile) >= min_angle:
                score[i][j] = score[j][i] = len(shared) * _axis_weight(data[i][2], data[j][2], opts)
                shared_ids[i, j] = shared

    centres = np.array([data[i][1] for i in ids])
    long_pts = track >= opts.range_min_track
    normal = None
    if opts.slab:
        normal = scene_normal(xyz[long_pts] if long_pts.sum() >= opts.min_points else xyz, centres,
                              opts.slab_planarity)
        if normal is None:
            logger.info("the tie points are not plane-like; depth ranges without a scene slab")

    own: dict[int, tuple[float, float] | None] = {}
    slabs: dict[int, tuple[float, float] | None] = {}
    for i in ids:
        pids = data[i][3]
        T = data[i][2]
        k = np.searchsorted(all_pids, pids)
        z = (xyz[k] @ T[:, :3].T + T[:, 3])[:, 2] if len(pids) else np.zeros(0)
        keep = z > 0
        if (keep & long_pts[k]).sum() >= opts.min_points:
            keep &= long_pts[k]
        z = z[keep]
        own[i] = slabs[i] = None
        if len(z) >= opts.min_points:
            lo, hi = np.percentile(z, opts.depth_percentiles)
            own[i] = (float(lo * opts.depth_widen[0]), float(hi * opts.depth_widen[1]))
            if normal is not None:
                slabs[i] = slab_heights(xyz[k[keep]] @ normal, float(data[i][1] @ normal),
                                        opts.slab_margin, opts.depth_percentiles)
    valid_ranges = [r for r in own.values() if r is not None]
    if not valid_ranges:
        raise SdlmvsError(f"no image sees {opts.min_points} sparse points; cannot set depth ranges")

    out: dict[str, ViewSelection] = {}
    fallbacks = []
    for i in ids:
        ranked = _pick_sources(i, score[i], shared_ids, data[i][3], opts)
        rng, slab = own[i], slabs[i]
        fallback = rng is None
        if fallback:
            borrowed = [own[j] for j, _ in ranked if own[j] is not None] or valid_ranges
            rng = (min(r[0] for r in borrowed), max(r[1] for r in borrowed))
            theirs = [slabs[j] for j, _ in ranked if slabs[j] is not None]
            slab = (min(r[0] for r in theirs), max(r[1] for r in theirs)) if theirs else None
            fallbacks.append(data[i][0])
        out[data[i][0]] = ViewSelection(
            sources=[data[j][0] for j, _ in ranked], depth_min=rng[0], depth_max=rng[1],
            fallback=fallback, n_points=len(data[i][3]), scores=[s for _, s in ranked],
            slab=None if slab is None else (*map(float, normal), *slab))
    if fallbacks:
        logger.warning("%d images see fewer than %d sparse points; depth range taken from neighbours: %s",
                       len(fallbacks), opts.min_points, ", ".join(fallbacks))
    lonely = [n for n, v in out.items() if not v.sources]
    if lonely:
        logger.warning("%d images have no source view with enough parallax: %s", len(lonely), ", ".join(lonely))
    return out
