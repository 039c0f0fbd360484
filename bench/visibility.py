"""Where a flight can be measured at all: truth cells by how many photos see them, and the DSM there.

    nice -n 5 .venv/bin/python bench/visibility.py --work /tmp/e2e/B_rig [--dsm OTHER/dsm.tif] [--rel-depth 0.01]
        [--cloud /tmp/e2e/B_rig/out/fused.ply]

WORK is an ``end_to_end.py --work`` folder (``flight/`` with the truth, ``out/`` with the
densified workspace and ``dsm.tif``). Each registered photo's view of the true surface is
ray-cast (``slab_depth.dsm_raycast``, a height field: facades are walls) at its depth map's
size. A truth cell's centre is seen by a photo when it projects inside the frame within
``--rel-depth`` x its depth of that surface, so occlusions count; the inner footprint that
``end_to_end.py`` scores counts frusta only (``dsm_accuracy.inner_footprint_mask``).
Over that footprint the cells are classed by the photos that see them (0-1, 2, 3 or more),
and for each class the JSON gives:
* the share of cells, and the share within 1 m of the DSM;
* the DSM's measured (either cloud) and filled shares, and the share within 1 m of each;
* the same for its ground and raised cells (``dsm_breakdown.py``'s classes) and their
  filled ones (every share is of the class's cells);
* with ``--cloud``, the unfilled 90th-percentile grid of that cloud (``end_to_end.py``'s
  ``grid90``): the share of the class's cells that hold a point, and that are within 1 m; for
  its empty cells (``empty``) the photo counts below, the shares that lie within 1.5 and 3
  cells of a cell with a point (1.5: a pinhole between samples, not a hole), that two or more
  photos' kept depth gets right, and the kept pixels they could hold: the cell's area in
  pixels summed over the photos whose kept depth is right there (below 1: no photo's lattice
  need drop a sample in it), also its median for the cells that hold a point;
* the mean number of photos that see a cell, and of those whose raw (photometric) and kept
  (geometric) depth at the cell agrees with it to the same tolerance, and whose raw depth
  lies beyond it (farther along the ray: the cell put on what stands behind it), also for
  the class's raised cells that the DSM fills and those it measures.
``by_cover`` splits the cells by how many photos hold them in their frame (occlusion
ignored, ``dsm_accuracy.camera_cover``, the count the inner footprint thresholds): per band,
its share, the shares of its cells that 0-1, 2 and 3+ photos actually see, and the DSM
within 1 m over the band and over its 3+ cells. The footprint's rim (few frames, all of
them tilted and far) is where occlusion hides the most.
No network runs, and no 2 m edge buffer (``end_to_end.py`` trims one), so ``within_1m`` is
not its completeness. A fused point needs two photos, so the "0-1" class is filling's alone.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

CLASSES = (("0-1", 0, 1), ("2", 2, 2), ("3+", 3, 10 ** 6))


def _looks(view, maps: list[np.ndarray], x: np.ndarray, y: np.ndarray, z: np.ndarray, rel: float):
    """For points (N,) in the local frame: whether each projects inside the photo, and per map
    of ``maps`` (each (h, w), 0 = none) whether its depth at the point's nearest pixel is
    within ``rel`` x the point's depth of it, and whether it is beyond that. The points are
    projected once for all maps."""
    from sdlmvs_colmap.fusion import _Cam

    cam = _Cam(view, *maps[0].shape)
    u, v, w = cam.project(x, y, z)
    agrees, beyond = [], []
    for depth in maps:
        d, _, inside = cam.lookup(depth, u, v, w)
        with np.errstate(invalid="ignore"):
            agrees.append(inside & (np.abs(d - w) <= rel * w))
            beyond.append(inside & (d > (1 + rel) * w))
    return inside, agrees, beyond


def _cell_pixels(cam, x, y, z, half: float) -> np.ndarray:
    """Area (N,) in pixels of the horizontal square of half-side ``half`` m centred on each
    point, projected into ``cam`` (shoelace over its four corners): how many pixel centres of
    that photo's map a cell holds on average, the most samples it can give that cell."""
    corners = [cam.project(x + sx * half, y + sy * half, z)[:2]
               for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    area = np.zeros(len(x), np.float64)
    for k in range(4):
        (u1, v1), (u2, v2) = corners[k], corners[(k + 1) % 4]
        area += u1.astype(np.float64) * v2 - u2.astype(np.float64) * v1
    return np.abs(area) / 2


def visibility(work: Path, dsm: Path, rel: float = 0.01, min_cover: int = 3, cloud: Path | None = None) -> dict:
    """The JSON of this bench for ``dsm`` on the run ``work`` (and the unfilled grid of ``cloud``)."""
    import rasterio
    from rasterio.enums import Resampling
    from scipy import ndimage

    from dsm_accuracy import camera_cover, inner_footprint_mask
    from dsm_breakdown import _onto, cover_bands, mean_or_none
    from slab_depth import dsm_raycast

    from sdlmvs_colmap.fusion import _Cam
    from sdlmvs_colmap.workspace import open_workspace

    flight = work / "flight"
    truth_json = json.loads((flight / "truth.json").read_text())
    inner_tif = inner_footprint_mask(truth_json, flight / "dsm_gt.tif", work / "inner_mask.tif", min_cover)
    with rasterio.open(flight / "dsm_gt.tif") as gt:
        g = gt.read(1).astype(np.float64)
        if gt.nodata is not None:
            g[g == gt.nodata] = np.nan
        transform = gt.transform
        pred = _onto(dsm, gt, Resampling.nearest)
        state = _onto(dsm.with_name(dsm.stem + "_mask.tif"), gt, Resampling.nearest)
        inner = (_onto(inner_tif, gt, Resampling.nearest) > 0) & np.isfinite(g)
    raw = open_workspace(work / "out", "photometric")
    geometric = open_workspace(work / "out", "geometric")
    kept = {v.name: v for v in geometric.views}
    offset = np.asarray(raw.georef.offset, float)
    rows, cols = np.nonzero(inner)
    xs, ys = rasterio.transform.xy(transform, rows, cols)  # cell centres
    x = (np.asarray(xs) - offset[0]).astype(np.float32)
    y = (np.asarray(ys) - offset[1]).astype(np.float32)
    z = (g[rows, cols] - offset[2]).astype(np.float32)
    seen, right_raw, right_kept, beyond_raw = (np.zeros(len(rows), np.int32) for _ in range(4))
    kept_pixels = np.zeros(len(rows), np.float64)  # summed cell area (px) of photos whose kept depth is right
    surface = np.where(np.isfinite(g), g, np.nanmin(g))  # rays through nodata cells fall through
    for view in raw.views:
        d = raw.read_depth(view)
        h, w = d.shape
        true_depth = dsm_raycast(view.K_at(w, h), view.cam_from_world, (w, h), surface, transform, offset,
                                 0.5 * float(d[d > 0].min()), 2.0 * float(d.max())).astype(np.float32)
        # a photo densify wrote no geometric map for keeps nothing
        geo = geometric.read_depth(kept[view.name]) if view.name in kept else np.zeros_like(d)
        _, (visible, raw_ok, kept_ok), (_, raw_far, _) = _looks(view, [true_depth, d, geo], x, y, z, rel)
        seen += visible
        right_raw += visible & raw_ok
        right_kept += visible & kept_ok
        kept_pixels += np.where(visible & kept_ok, _cell_pixels(_Cam(view, h, w), x, y, z, transform.a / 2), 0)
        beyond_raw += visible & raw_far
    # raised as in dsm_breakdown.py: more than 2.5 m above the truth's 40 m grey opening
    opening = ndimage.grey_opening(surface, size=max(3, int(40.0 / transform.a)))
    raised = (g - opening > 2.5)[rows, cols]
    ok = (np.abs(pred - g) < 1.0)[rows, cols]
    grid = None
    if cloud is not None:  # the yardstick's unfilled grid: does a cell hold a point, is it right
        from sdlmvs_colmap.eval_dsm import cloud_grid
        from sdlmvs_colmap.fusion import read_ply

        full = cloud_grid(read_ply(cloud).xyz + offset, flight / "dsm_gt.tif")
        # how far (cells) an empty cell is from one with a point: 1 a pinhole between samples
        gap = ndimage.distance_transform_edt(~np.isfinite(full))[rows, cols]
        grid = full[rows, cols]
        grid_ok = np.abs(grid - g[rows, cols]) < 1.0
    st = state[rows, cols]
    measured, filled = (st == 1) | (st == 3), st == 2
    out = {"work": str(work), "dsm": str(dsm), "rel_depth": rel, "photos": len(raw.views),
           "cells": int(len(rows)), "within_1m": float(ok.mean()), "classes": {}}
    for name, lo, hi in CLASSES:
        cls = (seen >= lo) & (seen <= hi)

        def part(sel):
            return {"share": float(sel.sum() / max(cls.sum(), 1)),
                    "within_1m": float(ok[sel].mean()) if sel.any() else None}

        def photos(sel):
            return {k: float(a[sel].mean()) if sel.any() else None for k, a in (
                ("seeing", seen), ("right_raw", right_raw), ("beyond_raw", beyond_raw), ("right_kept", right_kept))}

        out["classes"][name] = {
            "share": float(cls.mean()),
            "within_1m": float(ok[cls].mean()) if cls.any() else None,
            "measured": part(cls & measured), "filled": part(cls & filled),
            "ground": {**part(cls & ~raised), "filled": part(cls & ~raised & filled)},
            "raised": {**part(cls & raised), "filled": part(cls & raised & filled)},
            **{f"photos_{k}": v for k, v in photos(cls).items()},
            "photos_raised_filled": photos(cls & raised & filled),
            "photos_raised_measured": photos(cls & raised & measured),
        }
        if grid is not None:
            empty = cls & ~np.isfinite(grid)
            out["classes"][name]["grid90"] = {
                "with_point": float(np.isfinite(grid[cls]).mean()) if cls.any() else None,
                "within_1m": float(grid_ok[cls].mean()) if cls.any() else None,
                # empty cells: too few photos right (the network or the geometric filter), or
                # right but sampled too coarsely to drop a pixel in the cell (fusion's lattice)
                "empty": {"photos": photos(empty),
                          **{f"share_gap_to_{r}_cells": float((gap[empty] <= r).mean()) if empty.any() else None
                             for r in (1.5, 3)},
                          "kept_pixels_median": float(np.median(kept_pixels[empty])) if empty.any() else None,
                          "share_kept_right_2plus": float((right_kept[empty] >= 2).mean()) if empty.any() else None,
                          "share_kept_pixels_below_1": (float((kept_pixels[empty] < 1).mean())
                                                        if empty.any() else None)},
                "with_point_kept_pixels_median": (float(np.median(kept_pixels[cls & np.isfinite(grid)]))
                                                  if (cls & np.isfinite(grid)).any() else None)}
    cover = camera_cover(truth_json, transform, surface)[rows, cols]
    out["by_cover"] = {label: {
        "share": float(band.mean()), "within_1m": float(ok[band].mean()),
        **{f"seen_{name}": float(((seen >= a) & (seen <= b))[band].mean()) for name, a, b in CLASSES},
        "within_1m_seen_3+": mean_or_none(ok, band & (seen >= 3))} for label, band in cover_bands(cover)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--dsm", type=Path, default=None, help="default: WORK/out/dsm.tif")
    ap.add_argument("--rel-depth", type=float, default=0.01,
                    help="a photo sees a cell when the cell lies within this x its depth of the ray-cast surface")
    ap.add_argument("--min-cover", type=int, default=3, help="as end_to_end.py --min-cover")
    ap.add_argument("--cloud", type=Path, default=None,
                    help="also the unfilled 90th-percentile grid of this fused PLY per class (e.g. WORK/out/fused.ply)")
    a = ap.parse_args()
    print(json.dumps(visibility(a.work, a.dsm or a.work / "out" / "dsm.tif", a.rel_depth, a.min_cover, a.cloud),
                     indent=1))


if __name__ == "__main__":
    main()
