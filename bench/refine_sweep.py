"""Densify's refinement options, one at a time, on a finished run's stored network maps.

    nice -n 5 .venv/bin/python bench/refine_sweep.py --work /tmp/e2e/A_rig [--every 8]
        [--window 5 9] [--hypotheses 5 17] [--sigmas 1 3] [--min-zncc 0 0.5] [--max-half-range 0.06]

WORK is an ``end_to_end.py --work`` folder densified without refinement. Every ``--every``-th
photo's photometric map is refined with ``RefineOptions()`` and with each listed value of one
field (the others at their defaults), and scored against the ray-cast truth (as
``workspace_depth.py``): within 0.5 m and 0.1 m, median |error|, and the median |error| of
the pixels that were within 0.5 m before (precision where the network was right). No fusion:
``refine_stored.py`` + ``fusion_tolerance.py`` take a setting end to end. Tune on family A.
Prints JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def scores(depth: np.ndarray, gt: np.ndarray, before: np.ndarray) -> dict:
    m = (gt > 0) & (depth > 0)
    err, was_right = np.abs(depth - gt)[m], (np.abs(before - gt) < 0.5)[m]
    return {"n": int(m.sum()), "within_0.5m": float(np.mean(err < 0.5)), "within_0.1m": float(np.mean(err < 0.1)),
            "median_abs": float(np.median(err)), "median_abs_where_right": float(np.median(err[was_right]))}


def main() -> None:
    from sdlmvs_colmap.refine import RefineOptions

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--every", type=int, default=8)
    d = RefineOptions()
    for f in dataclasses.fields(RefineOptions):
        ap.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(d, f.name)), nargs="*", default=[])
    args = ap.parse_args()

    import rasterio

    from refine_stored import view_inputs
    from slab_depth import dsm_raycast

    from sdlmvs_colmap.refine import refine_with_images
    from sdlmvs_colmap.workspace import open_workspace

    settings = {"default": d}
    for f in dataclasses.fields(RefineOptions):
        for value in getattr(args, f.name):
            settings[f"{f.name}={value}"] = dataclasses.replace(d, **{f.name: value})
    with rasterio.open(args.work / "flight" / "dsm_gt.tif") as ds:
        dsm, transform = ds.read(1).astype(np.float64), ds.transform
    ws = open_workspace(args.work / "out", depth_type="photometric")
    meta = json.loads((ws.stereo / "densify.json").read_text())
    if meta.get("refine"):
        raise SystemExit(f"{args.work}: its maps are refined already")
    views = {v.name: v for v in ws.views}
    offset = np.asarray(ws.georef.offset, float)
    rows = {name: [] for name in ["network", *settings]}
    for name in [v.name for v in ws.views][:: args.every]:
        v = views[name]
        depth = ws.read_depth(v)
        h, w = depth.shape
        K = v.K_at(w, h)
        gt = dsm_raycast(K, v.cam_from_world, (w, h), dsm, transform, offset,
                         0.5 * float(depth[depth > 0].min()), 2.0 * float(depth.max()))
        rgbs, Ks, Ts = view_inputs(ws, views, name, meta["images"][name]["sources"], (h, w))
        sigma = ws.read_sigma(v, depth.shape)
        rows["network"].append(scores(depth, gt, depth))
        for key, opts in settings.items():
            rows[key].append(scores(refine_with_images(depth, sigma, rgbs, Ks, Ts, opts)[0], gt, depth))

    def pooled(rs):  # pixel-weighted means over photos
        n = sum(r["n"] for r in rs)
        return {k: sum(r[k] * r["n"] for r in rs) / n for k in rs[0] if k != "n"}

    print(json.dumps({"work": str(args.work), "every": args.every, "photos": len(rows["network"]),
                      "default": dataclasses.asdict(d), "results": {k: pooled(r) for k, r in rows.items()}},
                     indent=1))


if __name__ == "__main__":
    main()
