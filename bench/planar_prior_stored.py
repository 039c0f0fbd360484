"""Planar priors (after ACMP, Xu & Tao 2020) in a finished run's stored depth maps.

    nice -n 5 .venv/bin/python bench/planar_prior_stored.py --work /tmp/e2e/As_rig --out /tmp/e2e/As_rig_pp
        [--block 8] [--max-edge 64] [--max-slope 50] [--min-kept 0.25]
    nice -n 5 .venv/bin/python bench/fusion_tolerance.py --work /tmp/e2e/As_rig_pp --max-rel-depth 0.01 \\
        --sigma-weight-floor 0.1 --fill-terrain 80

Where the network is wrong on a textureless roof, the pixels around it that densify's filter
kept often still outline the plane. In each photo, one kept pixel per ``--block`` square
(the one nearest the block's median depth, where at least ``--min-kept`` of the block is
kept) becomes a vertex of a Delaunay triangulation in the image. Triangles with an edge
longer than ``--max-edge`` px, or whose plane in the world is steeper than ``--max-slope``
degrees (across a roof edge, down a facade), are dropped. Every pixel the filter did *not*
keep that lies in a remaining triangle takes the triangle's depth (inverse depth is linear
in the image on a plane); its confidence is raised to 0.5 so fusion reads it. The kept pixels
stay as they are. Fusion's multi-view check then decides which priors are real: a plane
guessed alike from several photos passes, a guess across a discontinuity does not.

OUT is a hard-linked copy of WORK (``_reuse.linked_copy``); only the rewritten maps are new
files, so WORK is untouched. Score OUT with ``fusion_tolerance.py`` as any run. Prints JSON:
the fraction of pixels that took a prior, per photo and in all.
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def planar_prior(depth: np.ndarray, kept: np.ndarray, cam, block: int, max_edge: float, max_slope: float,
                 min_kept: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the unkept pixels inside a valid triangle, and their prior depths."""
    from scipy.spatial import Delaunay, QhullError

    h, w = depth.shape
    hb, wb = h // block, w // block

    def blocks(a):
        return a[:hb * block, :wb * block].reshape(hb, block, wb, block).transpose(0, 2, 1, 3).reshape(hb, wb, -1)

    kb, db = blocks(kept), blocks(depth)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # blocks with nothing kept
        med = np.nanmedian(np.where(kb, db, np.nan), -1)
    br, bc = np.nonzero(kb.mean(-1) >= min_kept)
    none = np.zeros(0, np.int64), np.zeros(0, np.float32)
    if len(br) < 3:
        return (none[0], none[0]), none[1]
    pick = np.argmin(np.where(kb[br, bc], np.abs(db[br, bc] - med[br, bc, None]), np.inf), -1)
    vv, uu = br * block + pick // block, bc * block + pick % block
    dv = depth[vv, uu].astype(np.float64)
    P = np.column_stack([uu, vv]).astype(np.float64)
    try:
        tri = Delaunay(P)
    except QhullError:
        return (none[0], none[0]), none[1]
    s = tri.simplices
    edge = np.stack([np.linalg.norm(P[s[:, a]] - P[s[:, b]], axis=1) for a, b in ((0, 1), (1, 2), (2, 0))], 1).max(1)
    X = np.stack(cam.to_world(uu.astype(np.float32), vv.astype(np.float32), dv.astype(np.float32)), -1).astype(np.float64)
    n = np.cross(X[s[:, 1]] - X[s[:, 0]], X[s[:, 2]] - X[s[:, 0]])
    slope = np.degrees(np.arccos(np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-12)))
    good = (edge <= max_edge) & (slope <= max_slope)
    ys, xs = np.nonzero(~kept)
    q = np.column_stack([xs, ys]).astype(np.float64)
    simplex = tri.find_simplex(q)
    ok = simplex >= 0
    ok[ok] = good[simplex[ok]]
    T = tri.transform[simplex[ok]]
    bary = np.einsum("nij,nj->ni", T[:, :2], q[ok] - T[:, 2])
    bary = np.column_stack([bary, 1 - bary.sum(1)])
    prior = 1.0 / (bary / dv[s[simplex[ok]]]).sum(1)
    return (ys[ok], xs[ok]), prior.astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--block", type=int, default=8, help="px, one vertex per block")
    ap.add_argument("--max-edge", type=float, default=64.0, help="px, longest triangle edge")
    ap.add_argument("--max-slope", type=float, default=50.0, help="degrees from horizontal of a triangle's plane")
    ap.add_argument("--min-kept", type=float, default=0.25, help="kept fraction a block needs for a vertex")
    a = ap.parse_args()

    from _reuse import linked_copy

    from sdlmvs_colmap.fusion import _Cam
    from sdlmvs_colmap.io.colmap_bin import read_array, write_array
    from sdlmvs_colmap.workspace import open_workspace

    linked_copy(a.work, a.out)
    raw = open_workspace(a.work / "out", "photometric")
    stereo_in = a.work / "out" / "dense" / "stereo"
    stereo_out = a.out / "out" / "dense" / "stereo"
    per_photo, total, pixels = {}, 0, 0
    for view in raw.views:
        depth = raw.read_depth(view)
        geometric = stereo_in / "depth_maps" / f"{view.name}.geometric.bin"
        kept = read_array(geometric) > 0 if geometric.exists() else np.zeros(depth.shape, bool)
        (rows, cols), prior = planar_prior(depth, kept, _Cam(view, *depth.shape), a.block, a.max_edge,
                                           a.max_slope, a.min_kept)
        out = depth.copy()
        out[rows, cols] = prior
        write_array(stereo_out / "depth_maps" / f"{view.name}.photometric.bin", out)
        conf_path = stereo_out / "confidence_maps" / f"{view.name}.bin"
        if conf_path.exists():
            conf = read_array(conf_path).copy()
            conf[rows, cols] = np.maximum(conf[rows, cols], 0.5)
            write_array(conf_path, conf)
        per_photo[view.name] = round(len(rows) / depth.size, 4)
        total += len(rows)
        pixels += depth.size
    print(json.dumps({"work": str(a.work), "out": str(a.out), "block": a.block, "max_edge_px": a.max_edge,
                      "max_slope_deg": a.max_slope, "min_kept": a.min_kept,
                      "prior_fraction": total / max(pixels, 1), "per_photo": per_photo}, indent=1))


if __name__ == "__main__":
    main()
