"""Large flights: split the photos into overlapping blocks, reconstruct each, merge by area tile.

``reconstruct(..., ReconstructOptions(split=N))`` (``sdlmvs reconstruct --split N``) takes this
path when the flight has more than N photos. Layout::

    OUT/blocks/bNN/            one sfm + dense workspace per block (photos/ holds links to the inputs)
    OUT/blocks/bNN/dsm_block.tif   the block's own DSM over its whole extent (measured cells)
    OUT/blocks.json            the block set: photos per block, core areas, similarity block -> merged
                               frame, alignment residuals, seam errors between blocks
    OUT/georef.json            the merged frame: CRS and offset (the local frame = world - offset)
    OUT/tiles/tile_NN.laz      the fused points of block NN's core area (real CRS coordinates)
    OUT/tiles/tile_NN.tif      block NN's DSM inside its core area (+ _uncertainty, _mask)
    OUT/fused.laz              all tiles in one file (streamed, never all in memory; optional)
    OUT/dsm.tif                the tiles merged by rasterio into one COG with overviews
                               (+ dsm_uncertainty.tif, dsm_mask.tif, dsm_hillshade.png)
    OUT/tiles/mesh_NN.ply      block NN's mesh (made from its own depth maps) cut to its core
    OUT/mesh.ply OUT/mesh.glb  the mesh tiles in one (merged frame; up to MAX_MERGED_TRIANGLES)
    OUT/report.json OUT/report.html   blocks, seams, products, timings

Blocks (:func:`plan_blocks`): with GPS on every photo, recursive bisection of the GPS
positions along the longer axis, cut in the widest gap near the balanced position (between
flight lines or rows, not through them); each leaf's *core* is its cell of the bisection
(a rectangle; the cells tile the plane) and the block is every photo within ``overlap_m``
of the core. Without GPS, spectral bisection of the view graph (inlier matches between
photos from a quick extraction + matching of the whole flight), each core grown by its
best-connected outside photos; the core area is then "nearest core camera".

Alignment (:func:`align_blocks`): each block is georegistered from its own GPS, so all land
in one CRS but with their own offsets; the merged frame takes one offset (the median GPS of
all photos) and each block's local frame is first shifted by its offset difference. Then a
similarity per block, fitted to the blocks already aligned (largest first, then by shared
data), on the shared photos' camera centres and on the 3D points that both blocks
triangulated from the same keypoints (feature extraction is deterministic, so a shared
photo's keypoint k is the same pixel in both blocks). Residuals before and after go in
blocks.json. Without GPS the similarity alone puts every block into the first one's frame.

Products per core area: a block's fused cloud is moved into the merged frame, its core part
written as a LAZ tile; its DSM is made over the whole block (so cells near the core edge see
points from both sides) on the common grid (one cell size, edges on multiples of it, as
``dsm.rasterize`` does), and only the core cells go into the tile, so tiles abut exactly.
One block's cloud is in memory at a time.

Ray: with ``ray`` set the blocks' SfM runs as Ray tasks, one block per worker at a time
(:class:`BlockJob`; each worker's COLMAP gets the threads Ray reserved for it), then each
block's dense step runs on Ray through densify's own Ray path (the network is where the
time goes), then the blocks' fusions run side by side as Ray tasks. Without Ray the blocks
run here one after the other.

What pycolmap 4.2 offers: ``hierarchical_mapping`` (``HierarchicalPipelineOptions`` with
``SceneClusteringOptions``: branching, image_overlap, leaf_max_num_images) clusters the
view graph of one database (normalized cuts), maps each cluster incrementally and merges
the sub-models into one reconstruction. It is a way to get *one* sparse model of a large
flight faster, but the clusters themselves are not exposed to Python (no SceneClustering
binding) and it needs the whole flight's features and matches in one database first; the
dense step, fusion and the DSM still need blocks of a bounded size, which this module must
plan anyway. So the blocks here are planned by GPS (or our own view-graph bisection, in
the same spirit as SceneClustering's), each block runs our own sfm (georegistration
included), and the blocks' models are kept as a documented set (blocks.json: model paths
and similarities) rather than merged into one. ``align_reconstructions_via_points``
expects identical keypoints and finds one similarity between two models; the alignment
here does the same from the same correspondences, jointly with the camera centres, robustly,
and against several already-aligned blocks at once.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from . import logger
from .atomic import atomic_path, write_json
from .errors import SdlmvsError

NODATA = -9999.0


@dataclass
class SplitOptions:
    """Options of the split-merge path.

    ``photos_per_block``: most photos in a block's core (the overlap adds to it, as COLMAP's
    leaf_max_num_images + image_overlap). ``overlap_m``: margin around each core (metres,
    GPS); None: ``overlap_spacings`` x the median distance between neighbouring photos,
    about one photo footprint's half height at 75 % forward overlap, so a point at the core
    edge is seen by (nearly) all its photos within the block. ``graph_overlap``: without
    GPS, extra photos per block as a fraction of its core. ``merged_laz``: also write one
    ``fused.laz`` of all tiles; the merge is serial, 2-3 us a point (``bench/scale_out.py``:
    the bottleneck of a 2,000-photo survey beyond 4 nodes), so large surveys turn it off and
    load ``tiles/tile_*.laz`` (QGIS and CloudCompare open several files as one cloud).
    """

    photos_per_block: int = 40
    overlap_m: float | None = None
    overlap_spacings: float = 2.5
    graph_overlap: float = 0.5
    min_shared: int = 3  # shared camera centres / points for a block-to-block similarity
    align_iterations: int = 4  # robust re-fits (3 MAD-sigmas, at least align_min_threshold_m)
    align_min_threshold_m: float = 0.05
    merged_laz: bool = True


@dataclass
class Block:
    """One block: ``core`` photos (each photo is in exactly one core), ``images`` = core +
    overlap. ``rect``: the core area (xmin, ymin, xmax, ymax) in the CRS, None for
    view-graph blocks (then the core area is "nearest core camera")."""

    name: str
    core: list[str]
    images: list[str]
    rect: list[float] | None = None


# --------------------------------------------------------------------------- planning


def _gps_margin(xy: np.ndarray, opts: SplitOptions) -> float:
    from scipy.spatial import cKDTree

    if opts.overlap_m is not None:
        return float(opts.overlap_m)
    d, _ = cKDTree(xy).query(xy, k=2)
    return float(opts.overlap_spacings * np.median(d[:, 1]))


def _cut_index(values: np.ndarray, n1_target: int, lo: int, hi: int) -> int:
    """Split sorted ``values`` into [:i] / [i:], i in [lo, hi]: the widest gap within 15 %
    of the length around the target (ties: nearest the target), so a cut runs between rows."""
    n = len(values)
    span = max(1, int(round(0.15 * n)))
    cands = np.arange(max(lo, n1_target - span, 1), min(hi, n1_target + span, n - 1) + 1)
    if len(cands) == 0:
        return int(np.clip(n1_target, max(lo, 1), min(hi, n - 1)))
    gaps = values[cands] - values[cands - 1]
    best = np.flatnonzero(gaps >= gaps.max() - 1e-9)
    return int(cands[best[np.argmin(np.abs(cands[best] - n1_target))]])


def plan_blocks_gps(names: list[str], xy: np.ndarray, photos_per_block: int, margin: float) -> list[Block]:
    """Recursive bisection of photo positions ``xy`` (n, 2) into blocks of at most
    ``photos_per_block`` core photos, each grown by ``margin`` (same units as xy)."""
    n = len(names)
    if photos_per_block < 2:
        raise SdlmvsError(f"--split needs at least 2 photos per block, got {photos_per_block}")
    xy = np.asarray(xy, np.float64)
    rank = np.argsort(np.argsort(names))  # ties broken by name: the input order does not matter
    leaves: list[tuple[np.ndarray, list[float]]] = []

    def bisect(idx: np.ndarray, rect: list[float], k: int) -> None:
        if k == 1:
            leaves.append((idx, rect))
            return
        ext = np.ptp(xy[idx], axis=0)
        axis = int(ext[1] > ext[0])
        order = idx[np.lexsort((rank[idx], xy[idx, axis]))]
        k1 = k // 2
        k2 = k - k1
        m = len(order)
        vals = xy[order, axis]
        i = _cut_index(vals, int(round(m * k1 / k)), m - k2 * photos_per_block, k1 * photos_per_block)
        cut = float((vals[i - 1] + vals[i]) / 2)
        left, right = list(rect), list(rect)
        left[axis + 2], right[axis] = cut, cut
        bisect(order[:i], left, k1)
        bisect(order[i:], right, k2)

    k = int(np.ceil(n / photos_per_block))
    bisect(np.arange(n), [-np.inf, -np.inf, np.inf, np.inf], k)
    # Leaves in a stable spatial order: by core centre, north to south, then west to east.
    centre = [xy[idx].mean(0) for idx, _ in leaves]
    order = sorted(range(len(leaves)), key=lambda j: (-round(centre[j][1], 3), round(centre[j][0], 3)))
    blocks = []
    for b, j in enumerate(order):
        idx, rect = leaves[j]
        x0, y0, x1, y1 = rect
        grown = ((xy[:, 0] >= x0 - margin) & (xy[:, 0] < x1 + margin)
                 & (xy[:, 1] >= y0 - margin) & (xy[:, 1] < y1 + margin))
        core = sorted(names[i] for i in idx)
        blocks.append(Block(f"b{b:02d}", core, sorted(set(core) | {names[i] for i in np.flatnonzero(grown)}),
                            [float(v) for v in rect]))
    return blocks


def plan_blocks_graph(names: list[str], weights: np.ndarray, photos_per_block: int,
                      overlap: float = 0.5) -> list[Block]:
    """Recursive spectral bisection of a view graph: ``weights`` (n, n) symmetric, e.g. the
    inlier matches between photos. Each core is grown by the ``overlap`` x its size outside
    photos with the most matches into it."""
    n = len(names)
    if photos_per_block < 2:
        raise SdlmvsError(f"--split needs at least 2 photos per block, got {photos_per_block}")
    W = np.asarray(weights, np.float64)
    W = (W + W.T) / 2
    np.fill_diagonal(W, 0)
    rank = np.argsort(np.argsort(names))
    leaves: list[np.ndarray] = []

    def bisect(idx: np.ndarray, k: int) -> None:
        if k == 1:
            leaves.append(idx)
            return
        sub = W[np.ix_(idx, idx)]
        d = sub.sum(1)
        dinv = 1 / np.sqrt(np.maximum(d, 1e-12))
        L = np.eye(len(idx)) - dinv[:, None] * sub * dinv[None, :]
        _, vec = np.linalg.eigh(L)
        f = vec[:, 1] * dinv  # the Fiedler vector of the random-walk Laplacian
        # eigh's sign is arbitrary: orient it by the photos' names, for a deterministic plan.
        if np.dot(f, rank[idx] - rank[idx].mean()) < 0:
            f = -f
        order = idx[np.lexsort((rank[idx], f))]
        k1 = k // 2
        m = len(order)
        i = int(np.clip(round(m * k1 / k), m - (k - k1) * photos_per_block, k1 * photos_per_block))
        bisect(order[:i], k1)
        bisect(order[i:], k - k1)

    bisect(np.arange(n), int(np.ceil(n / photos_per_block)))
    blocks = []
    for b, idx in enumerate(leaves):
        inside = np.zeros(n, bool)
        inside[idx] = True
        link = W[:, idx].sum(1)
        link[inside] = -1
        extra = int(np.ceil(overlap * len(idx)))
        cand = [i for i in np.lexsort((rank, -link)) if link[i] > 0][:extra]
        core = sorted(names[i] for i in idx)
        blocks.append(Block(f"b{b:02d}", core, sorted(set(core) | {names[i] for i in cand})))
    return blocks


def view_graph(images: Path, work: Path, sfm_opts) -> tuple[list[str], np.ndarray]:
    """Photo names and the (n, n) inlier-match counts of the whole flight (features and
    matches in ``work/database.db``), for planning blocks without GPS."""
    import pycolmap

    from .images import prepare_images
    from .sfm import _matcher_for, matching_kwargs

    work.mkdir(parents=True, exist_ok=True)
    imset = prepare_images(images, work / "images")
    names = [im.name for im in imset.images]
    db = work / "database.db"
    if db.exists():
        db.unlink()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = min(sfm_opts.max_image_size, 1000)  # the graph needs no fine keypoints
    extraction.sift.max_num_features = min(sfm_opts.max_num_features, 4096)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = sfm_opts.camera_model
    pycolmap.extract_features(db, imset.root, image_names=names, camera_mode=pycolmap.CameraMode.PER_FOLDER,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.auto)
    if _matcher_for(sfm_opts, len(names), False) == "exhaustive":
        pycolmap.match_exhaustive(db, **matching_kwargs(sfm_opts))
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = sfm_opts.sequential_overlap
        pycolmap.match_sequential(db, pairing_options=pairing, **matching_kwargs(sfm_opts))
    database = pycolmap.Database.open(str(db))
    try:
        id_to_name = {im.image_id: im.name for im in database.read_all_images()}
        pair_ids, inliers = database.read_two_view_geometry_num_inliers()
    finally:
        database.close()
    index = {nm: i for i, nm in enumerate(names)}
    W = np.zeros((len(names), len(names)))
    for pid, k in zip(pair_ids, inliers):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        i, j = index[id_to_name[a]], index[id_to_name[b]]
        W[i, j] = W[j, i] = k
    return names, W


def photo_positions(files: list[Path]) -> tuple[list[str], np.ndarray | None, str | None]:
    """Names of the readable photos, their GPS positions in UTM (n, 2) and its CRS; positions
    None unless every readable photo has a fix."""
    from .georef import gps_to_utm, utm_epsg
    from .images import read_gps

    names, fixes = [], []
    for f in files:
        try:
            fix = read_gps(f)
        except Exception as e:  # unreadable: sfm skips it too, with its own warning
            logger.warning("split: %s left out of the plan (%s)", f.name, e)
            continue
        names.append(f.name)
        fixes.append(fix)
    if not names:
        raise SdlmvsError("no readable photo to split into blocks")
    if any(f is None for f in fixes):
        return names, None, None
    crs = f"EPSG:{utm_epsg(float(np.median([f.lat for f in fixes])), float(np.median([f.lon for f in fixes])))}"
    return names, gps_to_utm(fixes, crs)[:, :2], crs


# --------------------------------------------------------------------------- alignment


@dataclass
class Sim3:
    """x_merged = s R x_block + t (block local frame -> merged local frame)."""

    s: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.s * np.asarray(x, np.float64) @ self.R.T + self.t

    def to_json(self) -> dict:
        return {"scale": float(self.s), "rotation": self.R.tolist(), "translation": self.t.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "Sim3":
        return cls(float(d["scale"]), np.array(d["rotation"], float), np.array(d["translation"], float))


def _robust_similarity(src: np.ndarray, dst: np.ndarray, opts: SplitOptions) -> tuple[Sim3, np.ndarray]:
    """Umeyama similarity dst ~ s R src + t, refitted without residuals beyond 3 MAD-sigmas."""
    from .georef import similarity_3d

    keep = np.ones(len(src), bool)
    for _ in range(opts.align_iterations):
        s, R, t = similarity_3d(src[keep], dst[keep])
        r = np.linalg.norm(dst - (s * src @ R.T + t), axis=1)
        thr = max(opts.align_min_threshold_m, 3 * 1.4826 * float(np.median(np.abs(r[keep] - np.median(r[keep])))) +
                  float(np.median(r[keep])))
        new = r <= thr
        if new.sum() < opts.min_shared or np.array_equal(new, keep):
            break
        keep = new
    return Sim3(s, R, t), keep


def _correspondences(rec_a, rec_b) -> tuple[np.ndarray, np.ndarray, int]:
    """Matching 3D positions in two models: camera centres of the shared registered photos,
    then 3D points triangulated in both from the same keypoint of a shared photo."""
    by_name_b = {rec_b.image(i).name: i for i in rec_b.reg_image_ids()}
    a_pts, b_pts, pairs = [], [], set()
    n_centres = 0
    for ia in rec_a.reg_image_ids():
        im_a = rec_a.image(ia)
        ib = by_name_b.get(im_a.name)
        if ib is None:
            continue
        im_b = rec_b.image(ib)
        a_pts.append(np.asarray(im_a.projection_center()))
        b_pts.append(np.asarray(im_b.projection_center()))
        n_centres += 1
        if len(im_a.points2D) != len(im_b.points2D):
            continue  # different keypoints: the point ids would not correspond
        for pa, pb in zip(im_a.points2D, im_b.points2D):
            if pa.has_point3D() and pb.has_point3D():
                pairs.add((pa.point3D_id, pb.point3D_id))
    for pa, pb in sorted(pairs):
        a_pts.append(np.asarray(rec_a.points3D[pa].xyz))
        b_pts.append(np.asarray(rec_b.points3D[pb].xyz))
    return np.array(a_pts).reshape(-1, 3), np.array(b_pts).reshape(-1, 3), n_centres


def _stats(r: np.ndarray) -> dict:
    if len(r) == 0:
        return {"n": 0, "rms_m": None, "median_m": None, "p90_m": None}
    return {"n": int(len(r)), "rms_m": float(np.sqrt(np.mean(r ** 2))), "median_m": float(np.median(r)),
            "p90_m": float(np.percentile(r, 90))}


def align_blocks(recs: list, initial: list[Sim3], opts: SplitOptions, georeferenced: bool) -> tuple[list[Sim3], list[dict]]:
    """Similarities block -> merged frame: ``initial`` (offset shifts) refined on the data
    the blocks share. The largest block stays as it is; the others follow, the one with the
    most correspondences to the aligned blocks first."""
    n = len(recs)
    corr: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, int]] = {}
    for a in range(n):
        for b in range(a + 1, n):
            corr[(a, b)] = _correspondences(recs[a], recs[b])

    def pair(a: int, b: int):
        pa, pb, nc = corr[(min(a, b), max(a, b))]
        return (pa, pb, nc) if a < b else (pb, pa, nc)

    sims: list[Sim3 | None] = [None] * n
    info: list[dict] = [{} for _ in range(n)]
    ref = max(range(n), key=lambda k: (recs[k].num_reg_images(), -k))
    sims[ref] = initial[ref]
    info[ref] = {"reference": True}
    while any(s is None for s in sims):
        todo = [k for k in range(n) if sims[k] is None]
        counts = {k: sum(len(pair(k, j)[0]) for j in range(n) if sims[j] is not None) for k in todo}
        k = max(todo, key=lambda j: (counts[j], -j))
        src, dst, n_centres = [], [], 0
        for j in range(n):
            if sims[j] is None or j == k:
                continue
            pk, pj, nc = pair(k, j)
            if len(pk):
                src.append(pk)
                dst.append(sims[j].apply(pj))
                n_centres += nc
        src = np.concatenate(src) if src else np.zeros((0, 3))
        dst = np.concatenate(dst) if dst else np.zeros((0, 3))
        before = np.linalg.norm(initial[k].apply(src) - dst, axis=1)
        if len(src) < opts.min_shared or n_centres < 2:
            if not georeferenced:
                raise SdlmvsError(f"block b{k:02d} shares too little with the other blocks ({len(src)} "
                                  "correspondences) to be put into one frame without GPS; use a smaller "
                                  "--split or more overlap")
            logger.warning("split: block b%02d shares only %d correspondences: kept at its own GPS registration",
                           k, len(src))
            sims[k] = initial[k]
            info[k] = {"refined": False, "before": _stats(before), "after": _stats(before)}
            continue
        sim, keep = _robust_similarity(src, dst, opts)
        after = np.linalg.norm(sim.apply(src) - dst, axis=1)
        sims[k] = sim
        delta = sim.apply(np.zeros(3)) - initial[k].apply(np.zeros(3))
        info[k] = {"refined": True, "n_correspondences": int(len(src)), "n_camera_centres": int(n_centres),
                   "n_inliers": int(keep.sum()), "before": _stats(before), "after": _stats(after[keep]),
                   "scale_change": float(sim.s / initial[k].s - 1),
                   "shift_m": [float(v) for v in delta]}
        logger.info("split: block b%02d aligned on %d correspondences: residual %.3f m -> %.3f m (RMS)", k,
                    len(src), info[k]["before"]["rms_m"], info[k]["after"]["rms_m"])
    return sims, info


# --------------------------------------------------------------------------- products


def _owners(xy_world: np.ndarray, blocks: list[Block], core_centres: list[np.ndarray] | None) -> np.ndarray:
    """Index of the block whose core area holds each point (n, 2) in CRS/world coordinates."""
    if blocks[0].rect is not None:
        own = np.full(len(xy_world), -1, np.int64)
        for k, b in enumerate(blocks):
            x0, y0, x1, y1 = b.rect
            inside = ((xy_world[:, 0] >= x0) & (xy_world[:, 0] < x1) & (xy_world[:, 1] >= y0)
                      & (xy_world[:, 1] < y1) & (own < 0))
            own[inside] = k
        return own
    from scipy.spatial import cKDTree

    pts = np.concatenate(core_centres)
    label = np.concatenate([np.full(len(c), k) for k, c in enumerate(core_centres)])
    _, nearest = cKDTree(pts[:, :2]).query(xy_world)
    return label[nearest]


def _cell_centres(r) -> np.ndarray:
    rows, cols = r.height.shape
    x = r.x0 + (np.arange(cols) + 0.5) * r.gsd
    y = r.y1 - (np.arange(rows) + 0.5) * r.gsd
    X, Y = np.meshgrid(x, y)
    return np.column_stack([X.ravel(), Y.ravel()])


def _crop(r, keep: np.ndarray):
    """The raster's cells where ``keep`` (others nodata), cut to their bounding box."""
    from .dsm import Raster

    rows, cols = np.nonzero(keep)
    if len(rows) == 0:
        return None
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    sl = (slice(r0, r1), slice(c0, c1))
    k = keep[sl]
    return Raster(np.where(k, r.height[sl], np.nan).astype(np.float32),
                  np.where(k, r.uncertainty[sl], np.nan).astype(np.float32),
                  np.where(k, r.mask[sl], 0).astype(np.uint8),
                  r.x0 + c0 * r.gsd, r.y1 - r0 * r.gsd, r.gsd)


def merge_laz(tiles: list[Path], out: Path, chunk: int = 1_000_000) -> int:
    """Concatenate LAZ tiles of one frame (same offsets, scales, extra dimensions) into one
    file, chunk by chunk; returns the point count."""
    import laspy

    with laspy.open(str(tiles[0])) as first:
        header = first.header
        header.point_count = 0
    n = 0
    with atomic_path(out) as tmp:
        with laspy.open(str(tmp), mode="w", header=header, do_compress=out.suffix.lower() == ".laz") as w:
            for t in tiles:
                with laspy.open(str(t)) as r:
                    for pts in r.chunk_iterator(chunk):
                        w.write_points(pts)
                        n += len(pts)
    return n


def merge_rasters(tiles: list[Path], out: Path, nodata: float | int, resampling: str = "average",
                  blocksize: int = 256) -> Path:
    """Tiles on one grid -> one COG with overviews: rasterio.merge writes a tiled GeoTIFF
    window by window, GDAL's COG driver adds the overviews."""
    import rasterio
    import rasterio.shutil
    from rasterio.merge import merge

    tmp_gtiff = out.with_name(f".{out.stem}.merge.tif")
    srcs = [rasterio.open(p) for p in tiles]
    try:
        merge(srcs, nodata=nodata, method="first", dst_path=str(tmp_gtiff),
              dst_kwds={"tiled": True, "blockxsize": blocksize, "blockysize": blocksize, "compress": "DEFLATE"})
    finally:
        for s in srcs:
            s.close()
    with rasterio.open(tmp_gtiff) as src, atomic_path(out) as tmp:
        rasterio.shutil.copy(src, tmp, driver="COG", compress="DEFLATE", blocksize=blocksize,
                             overview_resampling=resampling, overviews="AUTO")
    tmp_gtiff.unlink()
    return out


def seam_errors(blocks: list[Block], rasters: list[Path]) -> dict:
    """Height differences between the blocks' own DSMs (measured cells) where both have
    one: per pair and pooled (median, p90 of |dz|)."""
    import rasterio
    from rasterio.windows import from_bounds

    pairs, pooled = [], []
    for a in range(len(blocks)):
        for b in range(a + 1, len(blocks)):
            with rasterio.open(rasters[a]) as ra, rasterio.open(rasters[b]) as rb:
                left, bottom = max(ra.bounds.left, rb.bounds.left), max(ra.bounds.bottom, rb.bounds.bottom)
                right, top = min(ra.bounds.right, rb.bounds.right), min(ra.bounds.top, rb.bounds.top)
                if right - left < ra.res[0] or top - bottom < ra.res[0]:
                    continue
                za = ra.read(1, window=from_bounds(left, bottom, right, top, ra.transform).round_offsets().round_lengths(),
                             masked=True)
                zb = rb.read(1, window=from_bounds(left, bottom, right, top, rb.transform).round_offsets().round_lengths(),
                             masked=True)
            h, w = min(za.shape[0], zb.shape[0]), min(za.shape[1], zb.shape[1])
            both = ~(np.ma.getmaskarray(za[:h, :w]) | np.ma.getmaskarray(zb[:h, :w]))
            dz = np.abs(za[:h, :w].data[both].astype(np.float64) - zb[:h, :w].data[both])
            if len(dz) == 0:
                continue
            pooled.append(dz)
            pairs.append({"blocks": [blocks[a].name, blocks[b].name], "n_cells": int(len(dz)),
                          "median_abs_dz_m": float(np.median(dz)), "p90_abs_dz_m": float(np.percentile(dz, 90)),
                          "mean_dz_m": float(np.mean(za[:h, :w].data[both].astype(np.float64) - zb[:h, :w].data[both]))})
    allz = np.concatenate(pooled) if pooled else np.zeros(0)
    return {"pairs": pairs, "n_cells": int(len(allz)),
            "median_abs_dz_m": float(np.median(allz)) if len(allz) else None,
            "p90_abs_dz_m": float(np.percentile(allz, 90)) if len(allz) else None}


# --------------------------------------------------------------------------- the flow


def _stage(marker: Path, fn, force: bool = False) -> dict:
    """Run ``fn`` once: its JSON result is kept in ``marker``; a rerun reads it back."""
    from .reconstruct import _jsonable

    if marker.exists() and not force:
        return json.loads(marker.read_text())
    t0 = time.perf_counter()
    res = _jsonable(fn())
    res["_seconds"] = time.perf_counter() - t0
    write_json(marker, res)
    return res


@dataclass
class BlockJob:
    """A block's SfM and fusion as a picklable job for :func:`distributed.run_job`:
    ``sfm(name)`` / ``fuse(name)`` run (or, after a crash, resume) that stage of the block
    in ``root/name`` and return its summary; the markers make reruns skip finished work."""

    root: Path  # out/blocks: every Ray node must see it
    sfm_options: object  # SfmOptions
    fusion: object  # FusionOptions (no LAZ: a block's cloud is cut into its core tile later)
    device: str = "cpu"

    @property
    def shared_dir(self) -> Path:
        return self.root

    def sfm(self, name: str) -> dict:
        from .reconstruct import MIN_REGISTERED
        from .sfm import run_sfm

        ws = self.root / name

        def checked():
            res = run_sfm(ws / "photos", ws, self.sfm_options)
            if res.n_registered < MIN_REGISTERED:
                raise SdlmvsError(f"block {name}: only {res.n_registered} of {res.n_images} images registered")
            return res

        return _stage(ws / ".sdlmvs" / "sfm.json", checked)

    def fuse(self, name: str) -> dict:
        ws = self.root / name
        return _stage(ws / ".sdlmvs" / "fuse.json", lambda: _fuse_block(ws, self.fusion))


def _on_ray(job: BlockJob, method: str, names: list[str], opts) -> None:
    """``job.<method>`` of these blocks as Ray tasks, one block per worker at a time."""
    from .distributed import RayOptions, run_job

    t0 = time.perf_counter()
    run_job(job, [(method, name, ()) for name in names],
            RayOptions(address=opts.ray, workers=opts.ray_workers, threads=max(1, opts.ray_threads)),
            what=f"block {method}")
    logger.info("split: %s of %d blocks on Ray in %.0f s", method, len(names), time.perf_counter() - t0)


def _link_photos(files: dict[str, Path], names: list[str], folder: Path) -> Path:
    """A folder of links to the block's photos (the inputs are never copied or written)."""
    folder.mkdir(parents=True, exist_ok=True)
    want = set(names)
    for p in folder.iterdir():
        if p.name not in want:
            p.unlink()
    for nm in names:
        dst = folder / nm
        if not dst.is_symlink() and not dst.exists():
            try:
                os.symlink(files[nm].resolve(), dst)
            except OSError:
                shutil.copy2(files[nm], dst)
    return folder


def run_split(images: Path, out: Path, opts, device: str, state: Path) -> dict:
    """The split-merge flow for ``reconstruct`` (``opts``: ReconstructOptions with ``split``).
    Returns the report (also written to ``out/report.json``)."""
    from .adapt import AdaptOptions, adapt
    from .densify import densify
    from .georef import Georef, read_georef, write_georef
    from .images import discover_images
    from .reconstruct import CPU_DEPTH_SIZE, densify_options
    from .undistort import UndistortOptions, undistort

    sopts: SplitOptions = opts.split_options or SplitOptions()
    sopts = SplitOptions(**{**asdict(sopts), "photos_per_block": opts.split})
    t_start = time.perf_counter()
    files = {p.name: p for p in discover_images(images)}
    if opts.force and (out / "blocks").exists():
        shutil.rmtree(out / "blocks")
    stages: dict[str, float] = {}

    def plan():
        names, xy, crs = photo_positions(list(files.values()))
        if xy is not None:
            margin = _gps_margin(xy, sopts)
            blocks = plan_blocks_gps(names, xy, sopts.photos_per_block, margin)
            return {"method": "gps", "crs": crs, "margin_m": margin, "blocks": [_block_json(b) for b in blocks],
                    "settings": {"photos_per_block": sopts.photos_per_block, "overlap_m": sopts.overlap_m}}
        logger.info("split: not every photo has GPS: blocks from the view graph")
        gnames, W = view_graph(images, out / "plan", opts.sfm)
        blocks = plan_blocks_graph(gnames, W, sopts.photos_per_block, sopts.graph_overlap)
        return {"method": "view-graph", "crs": None, "margin_m": None, "blocks": [_block_json(b) for b in blocks],
                "settings": {"photos_per_block": sopts.photos_per_block, "overlap_m": sopts.overlap_m}}

    planned = _stage(state / "split_plan.json", plan)
    settings = {"photos_per_block": sopts.photos_per_block, "overlap_m": sopts.overlap_m}
    if planned.setdefault("settings", settings) != settings:
        raise SdlmvsError(f"{out} was split with {planned['settings']}, now {settings}: "
                          "use --force to redo the blocks, or the earlier --split")
    blocks = [Block(b["name"], b["core"], b["images"], None if b["rect"] is None else
                    [float("inf") * (1 if i >= 2 else -1) if v is None else float(v) for i, v in enumerate(b["rect"])])
              for b in planned["blocks"]]
    logger.info("split: %d photos into %d blocks (%s), %s photos per block with the overlap", len(files),
                len(blocks), planned["method"], ", ".join(str(len(b.images)) for b in blocks))

    depth_size = opts.depth_size or (opts.max_size if device == "cuda" else min(opts.max_size, CPU_DEPTH_SIZE))
    for b in blocks:
        (out / "blocks" / b.name / ".sdlmvs").mkdir(parents=True, exist_ok=True)
        _link_photos(files, b.images, out / "blocks" / b.name / "photos")
    fusion = type(opts.fusion)(**{**asdict(opts.fusion), "write_laz": False})
    sfm_opts = opts.sfm
    if planned["crs"] and not opts.sfm.georef.crs:  # one zone for all blocks, also across a zone border
        sfm_opts = replace(opts.sfm, georef=replace(opts.sfm.georef, crs=planned["crs"]))
    job = BlockJob(out / "blocks", sfm_opts, fusion)

    def todo(stage_name):
        return [b.name for b in blocks if not (out / "blocks" / b.name / ".sdlmvs" / f"{stage_name}.json").exists()]

    sfm_todo = todo("sfm")
    if opts.ray and len(sfm_todo) > 1:
        # each worker's COLMAP gets the threads Ray reserved for it, not the whole node
        threads = max(1, opts.ray_threads)
        _on_ray(replace(job, sfm_options=replace(sfm_opts, num_threads=threads)), "sfm", sfm_todo, opts)
    weights = str(out / "adapt" / "weights.pt") if opts.adapt_minutes else opts.weights
    results = []
    for k, b in enumerate(blocks):
        ws = out / "blocks" / b.name
        bstate = ws / ".sdlmvs"
        logger.info("[block %d/%d %s] %d photos (%d core)", k + 1, len(blocks), b.name, len(b.images), len(b.core))
        r = {"sfm": job.sfm(b.name)}
        r["undistort"] = _stage(bstate / "undistort.json",
                                lambda ws=ws: undistort(ws, UndistortOptions(max_size=opts.max_size, force=opts.force)))
        if opts.adapt_minutes and k == 0:
            # one adaptation, on the first block's photos, poses and filtered depth, serves
            # every block: the photos of one flight share camera, light and scene type
            r["densify_for_adapt"] = _stage(bstate / "densify_for_adapt.json", lambda ws=ws: densify(
                ws, densify_options(opts, depth_size, opts.weights, device)))
            r["adapt"] = _stage(bstate / "adapt.json", lambda ws=ws: adapt(ws, Path(weights), AdaptOptions(
                minutes=opts.adapt_minutes, weights=opts.weights, max_size=depth_size, device=device,
                precision=opts.precision)))
        r["densify"] = _stage(bstate / "densify.json", lambda ws=ws: densify(
            ws, densify_options(opts, depth_size, weights, device)))
        results.append(r)
    fuse_todo = todo("fuse")
    if opts.ray and len(fuse_todo) > 1:  # fusion is serial per block: the blocks side by side
        _on_ray(job, "fuse", fuse_todo, opts)
    for b, r in zip(blocks, results):
        r["fuse"] = job.fuse(b.name)
    stages["blocks"] = time.perf_counter() - t_start

    # ---- one frame
    t0 = time.perf_counter()
    georefs = [read_georef(out / "blocks" / b.name / "georef.json") for b in blocks]
    georeferenced = all(g.crs is not None for g in georefs)
    if not georeferenced and any(g.crs is not None for g in georefs):
        raise SdlmvsError("some blocks are georeferenced and some not ("
                          + ", ".join(b.name for b, g in zip(blocks, georefs) if g.crs is None)
                          + "): cannot merge them; check the photos' GPS")
    crs = georefs[0].crs
    if georeferenced and len({g.crs for g in georefs}) > 1:
        raise SdlmvsError(f"blocks fell into different CRSs ({sorted({g.crs for g in georefs})}): "
                          "were some blocks registered by an earlier version? rerun with --force")

    def align():
        import pycolmap

        recs = [pycolmap.Reconstruction(str(out / "blocks" / b.name / "sparse")) for b in blocks]
        if georeferenced:
            offs = np.array([g.offset for g in georefs], float)
            # The merged offset: the blocks' offsets are medians of their GPS; their median, rounded.
            offset = [int(round(float(v))) for v in np.median(offs, axis=0)]
            initial = [Sim3(1.0, np.eye(3), o - np.asarray(offset, float)) for o in offs]
        else:
            offset = [0, 0, 0]
            initial = [Sim3() for _ in blocks]
        sims, info = align_blocks(recs, initial, sopts, georeferenced)
        datum = np.zeros(3)
        if georeferenced:
            # The relative fit leaves the whole set at the reference block's GPS registration
            # (one block's altitude error); move it to the mean of every block's own one, as
            # one model registered on all the GPS fixes would be.
            d = [initial[k].apply(c) - sims[k].apply(c) for k, rec in enumerate(recs)
                 for c in [np.array([rec.image(i).projection_center() for i in rec.reg_image_ids()])]]
            datum = np.concatenate(d).mean(0)
            sims = [Sim3(sm.s, sm.R, sm.t + datum) for sm in sims]
            logger.info("split: merged datum moved by %s m to the blocks' mean GPS registration",
                        np.round(datum, 3).tolist())
        core_centres = []
        for b, rec, sim in zip(blocks, recs, sims):
            core = set(b.core)
            c = [np.asarray(rec.image(i).projection_center()) for i in rec.reg_image_ids()
                 if rec.image(i).name in core]
            core_centres.append((sim.apply(np.array(c).reshape(-1, 3)) + np.asarray(offset, float)).tolist())
        return {"offset": offset, "sims": [s.to_json() for s in sims], "alignment": info,
                "core_centres": core_centres, "datum_shift_m": datum.tolist()}

    aligned = _stage(state / "split_align.json", align)
    offset = aligned["offset"]
    sims = [Sim3.from_json(s) for s in aligned["sims"]]
    core_centres = [np.array(c).reshape(-1, 3) for c in aligned["core_centres"]]
    after = [a.get("after", {}).get("rms_m") for a in aligned["alignment"]]
    after = [v for v in after if v is not None]
    g0 = georefs[0]
    merged_georef = Georef(
        crs=crs, offset=offset, method="split-merge" if georeferenced else "split-merge-local",
        residual_m=None if not georeferenced else float(np.sqrt(np.mean([g.residual_m ** 2 for g in georefs
                                                                          if g.residual_m is not None] or [0]))),
        details={"frame": "crs" if georeferenced else g0.details.get("frame", "local-levelled"),
                 "blocks": [b.name for b in blocks], "block_models": [f"blocks/{b.name}/sparse" for b in blocks],
                 "alignment_rms_m": max(after) if after else None,
                 "datum_shift_m": aligned.get("datum_shift_m"),
                 "sources_used": sorted({s for g in georefs for s in g.details.get("sources_used", [])}),
                 "tilt_sigma_deg": max((g.details.get("tilt_sigma_deg") or 0.0) for g in georefs)})
    write_georef(out / "georef.json", merged_georef)
    stages["align"] = time.perf_counter() - t0

    # ---- products by core area, one block's cloud at a time
    t0 = time.perf_counter()
    gsd = _stage(state / "split_gsd.json", lambda: {"gsd": _common_gsd(out, blocks, opts)})["gsd"]
    tile_res = _stage(state / "split_tiles.json", lambda: _make_tiles(
        out, blocks, sims, merged_georef, core_centres, gsd, opts))
    stages["tiles"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    try:
        meshed = _stage(state / "split_mesh.json",
                        lambda: _mesh_tiles(out, blocks, sims, merged_georef, core_centres, opts))
    except SdlmvsError as e:  # the mesh is optional, as in the one-block flow
        logger.warning("split: no mesh product: %s", e)
        meshed = None
    stages["mesh"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    merged = _stage(state / "split_merge.json",
                    lambda: _merge_products(out, blocks, tile_res, merged_georef, opts, sopts.merged_laz))
    stages["merge"] = time.perf_counter() - t0

    seams = seam_errors(blocks, [out / "blocks" / b.name / "dsm_block.tif" for b in blocks])
    blocks_doc = {
        "method": planned["method"], "photos_per_block": sopts.photos_per_block, "margin_m": planned["margin_m"],
        "crs": crs, "offset": offset, "merged_frame": "world = local + offset; block local -> merged local: "
                                                      "x_merged = scale * rotation @ x_block + translation",
        "ray": opts.ray, "blocks": [], "seams": seams}
    for k, (b, r) in enumerate(zip(blocks, results)):
        blocks_doc["blocks"].append({
            "name": b.name, "workspace": f"blocks/{b.name}", "sparse": f"blocks/{b.name}/sparse",
            "images": b.images, "core": b.core, "core_rect": _block_json(b)["rect"],
            "registered": r["sfm"]["n_registered"], "unregistered": r["sfm"]["unregistered"],
            "block_georef": georefs[k].to_json(), "to_merged": sims[k].to_json(),
            "alignment": aligned["alignment"][k], "tile": tile_res["tiles"][k]})
    write_json(out / "blocks.json", blocks_doc)
    return _report(images, out, opts, device, blocks_doc, merged, merged_georef, stages, core_centres, meshed)


def _block_json(b: Block) -> dict:
    """The block as JSON: unbounded core edges (the flight's outside) as null."""
    rect = None if b.rect is None else [None if not np.isfinite(v) else float(v) for v in b.rect]
    return {"name": b.name, "core": b.core, "images": b.images, "rect": rect}


def _fuse_block(ws: Path, fusion) -> dict:
    from .fusion import fuse

    res = fuse(ws, ws / "fused.ply", fusion)
    return {"n_points": res.n_points, "n_outliers_removed": res.n_outliers_removed}


def _common_gsd(out: Path, blocks: list[Block], opts) -> float:
    """One DSM cell for every tile: the option, else the dsm default (2 x the depth maps'
    GSD) of the blocks' median, rounded to a millimetre so tile edges fall on exact multiples."""
    from .dsm import DsmOptions, estimate_gsd
    from .workspace import open_workspace

    if opts.dsm_gsd is not None:
        return float(opts.dsm_gsd)
    factor = DsmOptions().gsd_factor
    values = [estimate_gsd(open_workspace(out / "blocks" / b.name, opts.fusion.depth_type)) for b in blocks]
    return max(0.001, round(factor * float(np.median(values)), 3))


def _to_merged(pts, sim: Sim3):
    """A block's fused points (its local frame) moved into the merged frame, in place."""
    pts.xyz = sim.apply(pts.xyz)
    pts.normal = (pts.normal.astype(np.float64) @ sim.R.T).astype(np.float32)
    pts.sigma = (pts.sigma * sim.s).astype(np.float32)
    return pts


def _make_tiles(out: Path, blocks: list[Block], sims: list[Sim3], georef, core_centres, gsd: float, opts) -> dict:
    """Per block: its cloud in the merged frame, the core part as a LAZ (or PLY) tile; its DSM
    over the whole block (saved as dsm_block.tif, measured cells) and the filled core as a DSM tile."""
    from .dsm import (DsmOptions, drop_islands, fill_gaps, raster_with_support, rasterize_cloud, support_points,
                      survey_footprint, survey_ground, write_cog, write_dsm_products)
    from .fusion import read_ply, write_laz, write_ply
    from .workspace import open_workspace

    dopts = DsmOptions(gsd=gsd)
    tiles = out / "tiles"
    tiles.mkdir(exist_ok=True)
    offset = np.asarray(georef.offset, float)
    res = []
    for k, b in enumerate(blocks):
        ws = out / "blocks" / b.name
        pts = _to_merged(read_ply(ws / "fused.ply"), sims[k])
        world = pts.xyz + offset
        own = _owners(world[:, :2], blocks, core_centres) == k
        entry = {"points": int(own.sum()), "laz": None, "ply": None, "dsm": None}
        if own.any():
            if georef.crs is not None:
                write_laz(pts.subset(own), tiles / f"tile_{k:02d}.laz", georef)
                entry["laz"] = f"tiles/tile_{k:02d}.laz"
            else:
                write_ply(pts.subset(own), tiles / f"tile_{k:02d}.ply")
                entry["ply"] = f"tiles/tile_{k:02d}.ply"
        raster = rasterize_cloud(pts.primaries(), offset, gsd, dopts)  # as make_dsm
        raster = drop_islands(raster, int(np.ceil(dopts.min_island_m2 / gsd ** 2)))
        write_cog(ws / "dsm_block.tif", np.where(np.isfinite(raster.height), raster.height, NODATA).astype(np.float32),
                  raster, georef.crs, NODATA)
        block_ws = open_workspace(ws, opts.fusion.depth_type)
        support = support_points(block_ws, opts.fusion, dopts.support_min_views)
        if support is not None:
            raster = raster_with_support(raster, _to_merged(support, sims[k]), offset, dopts)
        survey = None
        if dopts.fill_survey:
            ground = survey_ground(raster, world[:, 2], dopts.survey_terrain_window_m)
            # The block's cameras are in its own frame: its offset, near the merged one.
            survey = survey_footprint(block_ws, raster, ground, dopts.survey_min_views)
        raster = fill_gaps(raster, dopts.fill_low_tolerance_m, survey=survey, survey_reach_m=dopts.survey_reach_m,
                           ground_tile_m=dopts.fill_ground_tile_m, terrain_window_m=dopts.fill_terrain_window_m)
        owner = _owners(_cell_centres(raster), blocks, core_centres).reshape(raster.height.shape) == k
        tile = _crop(raster, owner & np.isfinite(raster.height))
        del pts, world, raster
        if tile is not None:
            write_dsm_products(tile, tiles / f"tile_{k:02d}.tif", georef.crs, dopts.blocksize, images=False)
            entry["dsm"] = f"tiles/tile_{k:02d}.tif"
        res.append(entry)
        logger.info("split: tile %02d: %d points, DSM %s", k, entry["points"], entry["dsm"] or "none")
    return {"tiles": res, "gsd": gsd}


MAX_MERGED_TRIANGLES = 20_000_000  # larger surveys keep their mesh as tiles only (~1 GB in memory)


def _mesh_tiles(out: Path, blocks: list[Block], sims: list[Sim3], georef, core_centres, opts) -> dict:
    """Per block: a mesh from its own depth maps (``mesh.mesh``), moved into the merged
    frame, cut to the triangles whose centre lies in the block's core area; then the tiles
    in one ``mesh.ply`` / ``mesh.glb``. Tiles meet along the core edges (each cut there on
    its own side: seams are not welded). One block's mesh is in memory at a time."""
    import open3d as o3d

    from .mesh import MeshOptions, export_mesh, mesh

    offset = np.asarray(georef.offset, float)
    entries, n_tri = [], 0
    for k, b in enumerate(blocks):
        ws = out / "blocks" / b.name
        try:
            mesh(ws, ws / "mesh_block.ply", MeshOptions(method=opts.mesh_method, fusion=opts.fusion, also_glb=False))
        except SdlmvsError as e:
            logger.warning("split: block %s has no mesh: %s", b.name, e)
            entries.append({"mesh": None, "triangles": 0})
            continue
        tri = o3d.io.read_triangle_mesh(str(ws / "mesh_block.ply"))
        v = sims[k].apply(np.asarray(tri.vertices))
        tri.vertices = o3d.utility.Vector3dVector(v)
        centres = v[np.asarray(tri.triangles)].mean(axis=1)
        tri.remove_triangles_by_mask(_owners(centres[:, :2] + offset[:2], blocks, core_centres) != k)
        tri.remove_unreferenced_vertices()
        tri.compute_vertex_normals()
        entry = {"mesh": None, "triangles": len(tri.triangles)}
        if len(tri.triangles):
            export_mesh(tri, out / "tiles" / f"mesh_{k:02d}.ply")
            entry["mesh"] = f"tiles/mesh_{k:02d}.ply"
        entries.append(entry)
        n_tri += entry["triangles"]
    if not n_tri:
        raise SdlmvsError("no block made a mesh")
    merged = None
    if n_tri <= MAX_MERGED_TRIANGLES:
        whole = o3d.geometry.TriangleMesh()
        for e in entries:
            if e["mesh"]:
                whole += o3d.io.read_triangle_mesh(str(out / e["mesh"]))
        export_mesh(whole, out / "mesh.ply")
        export_mesh(whole, out / "mesh.glb")
        merged = "mesh.ply"
    else:
        logger.warning("split: %d triangles: the mesh stays in tiles (tiles/mesh_*.ply)", n_tri)
    return {"tiles": entries, "triangles": n_tri, "merged": merged}


def _merge_products(out: Path, blocks: list[Block], tile_res: dict, georef, opts, merged_laz: bool = True) -> dict:
    import rasterio

    from .dsm import FILLED, SUPPORTED, colour_relief, has_measurement, hillshade, write_png

    tiles = tile_res["tiles"]
    dsm_tiles = [out / t["dsm"] for t in tiles if t["dsm"]]
    if not dsm_tiles:
        raise SdlmvsError("no block made a DSM tile: nothing to merge")
    merge_rasters(dsm_tiles, out / "dsm.tif", NODATA)
    merge_rasters([p.with_name(p.stem + "_uncertainty.tif") for p in dsm_tiles], out / "dsm_uncertainty.tif", NODATA)
    merge_rasters([p.with_name(p.stem + "_mask.tif") for p in dsm_tiles], out / "dsm_mask.tif", 0,
                  resampling="nearest")
    n_points = sum(t["points"] for t in tiles)
    laz = [out / t["laz"] for t in tiles if t["laz"]]
    if laz and merged_laz:
        n_points = merge_laz(laz, out / "fused.laz")
    with rasterio.open(out / "dsm.tif") as ds:
        h = ds.read(1, masked=True)
        bounds, shape, gsd = tuple(ds.bounds), ds.shape, ds.res[0]
    with rasterio.open(out / "dsm_mask.tif") as ds:
        m = ds.read(1)
    n_meas, n_fill, n_sup = int(has_measurement(m).sum()), int((m == FILLED).sum()), int((m == SUPPORTED).sum())
    if h.size <= 50_000_000:  # the quick looks need the whole raster in memory
        height = h.filled(np.nan).astype(np.float32)
        shade = hillshade(height, gsd)
        grey = np.where(np.isfinite(shade), 30 + 225 * np.nan_to_num(shade), 0)
        write_png(out / "dsm_hillshade.png", np.where(m == FILLED, 0.55 * grey, grey).astype(np.uint8))
        relief = colour_relief(height, np.nan_to_num(shade))
        relief[m == FILLED, 3] = 150
        write_png(out / "dsm_relief.png", relief)
    total = max(n_meas + n_fill, 1)
    logger.info("split: merged DSM %dx%d cells at %.3f m from %d tiles, %d points in %s",
                shape[0], shape[1], gsd, len(dsm_tiles), n_points,
                "fused.laz" if laz and merged_laz else "the LAZ tiles (no merged file)")
    return {"dsm": {"crs": georef.crs, "gsd": gsd, "bounds": bounds, "shape": shape, "completeness": n_meas / total,
                    "filled_fraction": n_fill / total, "supported_fraction": n_sup / total}, "n_points": n_points}


def _report(images, out, opts, device, blocks_doc, merged, georef, stages, core_centres, meshed=None) -> dict:
    from .dsm import completeness_text
    from .reconstruct import _jsonable
    from .report import write_report

    n_images = len({n for b in blocks_doc["blocks"] for n in b["images"]})
    registered = {n for b in blocks_doc["blocks"] for n in b["images"] if n not in b["unregistered"]}
    warnings = []
    for b in blocks_doc["blocks"]:
        warnings += [f"{b['name']}: not registered by SfM: {n}" for n in b["unregistered"]]
        if not b["alignment"].get("refined", True):
            warnings.append(f"{b['name']}: not aligned to the other blocks (too little shared), GPS registration kept")
    if georef.crs is None:
        warnings.append("not georeferenced: products in a local frame, no CRS")
    report = {
        "input": str(Path(images).resolve()), "output": str(Path(out).resolve()), "device": device,
        "weights": str(out / "adapt" / "weights.pt") if opts.adapt_minutes else opts.weights,
        "options": _jsonable(opts), "split": True,
        "stages": {k: {"seconds": v} for k, v in stages.items()},
        "images": {"total": n_images, "registered": len(registered)},
        "blocks": [{"name": b["name"], "images": len(b["images"]), "core": len(b["core"]),
                    "registered": b["registered"], "alignment_rms_m": b["alignment"].get("after", {}).get("rms_m"),
                    "tile_points": b["tile"]["points"]} for b in blocks_doc["blocks"]],
        "seams": {k: blocks_doc["seams"][k] for k in ("n_cells", "median_abs_dz_m", "p90_abs_dz_m")},
        "georef": georef.to_json(),
        "points": merged["n_points"],
        "dsm": {"crs": merged["dsm"]["crs"], "frame": georef.details.get("frame"), "gsd_m": merged["dsm"]["gsd"],
                "extent": merged["dsm"]["bounds"], "shape": merged["dsm"]["shape"],
                "completeness": merged["dsm"]["completeness"], "filled_fraction": merged["dsm"]["filled_fraction"],
                "supported_fraction": merged["dsm"].get("supported_fraction", 0.0)},
        "mesh": None if meshed is None else {"triangles": meshed["triangles"], "merged": meshed["merged"]},
        "products": sorted(p for p in ("fused.laz", "dsm.tif", "dsm_uncertainty.tif", "dsm_mask.tif",
                                       "dsm_hillshade.png", "mesh.ply", "mesh.glb", "blocks.json", "georef.json",
                                       "report.html")
                           if (out / p).exists() or p == "report.html")
        + sorted(f"tiles/{p.name}" for p in (out / "tiles").glob("*_*.*")),
        "warnings": warnings,
    }
    seams = blocks_doc["seams"]
    report["summary"] = {
        "blocks": f"{len(blocks_doc['blocks'])} ({', '.join(str(len(b['images'])) for b in blocks_doc['blocks'])} photos)",
        "registered images": f"{len(registered)} / {n_images}",
        "block alignment RMS": "n/a" if georef.details.get("alignment_rms_m") is None
        else f"{georef.details['alignment_rms_m']:.3f} m (worst block)",
        "seam |dz| median / p90": "n/a" if seams["median_abs_dz_m"] is None
        else f"{seams['median_abs_dz_m']:.3f} / {seams['p90_abs_dz_m']:.3f} m",
        "fused points": merged["n_points"],
        "mesh triangles": "n/a" if meshed is None else meshed["triangles"],
        "DSM GSD": f"{merged['dsm']['gsd']:.3f} m",
        "DSM completeness": completeness_text(merged["dsm"]),
        "CRS": georef.crs or "none (local frame)",
        "total time": f"{sum(stages.values()):.0f} s",
    }
    depth_maps = sorted((out / "blocks" / blocks_doc["blocks"][0]["name"] / "dense" / "stereo" / "depth_maps")
                        .glob("*.geometric.bin"))
    centres = np.concatenate([np.asarray(c).reshape(-1, 3) for c in core_centres])
    write_report(out, _jsonable(report), depth_maps=depth_maps,
                 hillshade=out / "dsm_hillshade.png" if (out / "dsm_hillshade.png").exists() else None,
                 camera_centres=centres, camera_registered=[True] * len(centres))
    logger.info("made in %s: %d blocks, %s points, DSM %s, seams median |dz| %s m", out, len(blocks_doc["blocks"]),
                merged["n_points"], "x".join(map(str, merged["dsm"]["shape"])),
                "n/a" if blocks_doc["seams"]["median_abs_dz_m"] is None else f"{blocks_doc['seams']['median_abs_dz_m']:.3f}")
    return report
