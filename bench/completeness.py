"""Fusion settings vs DSM completeness on a finished ``end_to_end.py`` run (no network rerun).

    nice -n 5 .venv/bin/python bench/completeness.py --work DIR [--depth-type geometric photometric]
        [--min-views 2 3] [--min-confidence 0 0.2] [--min-consistent 1] [--fusion-seeing all unoccluded]

DIR is an ``end_to_end.py --work`` folder (``flight/`` with the truth, ``out/`` with the
densified workspace). For every combination, the workspace's depth maps are fused in memory
with those ``FusionOptions`` (outliers removed as ``fuse`` does) and scored against the
truth over the inner footprint: the unfilled 90th-percentile grid (``grid90``:
completeness@1 m and median |dz|, the yardstick's metric) and point by point (``cloud``).
``--min-consistent N`` first redoes densify's geometric filter (not the network) with N
consistent sources instead of the default on a copy of the workspace (``DIR/refilter_N``);
``--filter-seeing`` redoes it with ``DensifyOptions.filter_seeing`` (``DIR/refilter_N_seeing``).
``--fusion-seeing``: ``FusionOptions.seeing`` values to try.
Tune on a flight of the training family (A); report the held-out family (B) with the
chosen settings only. Prints JSON.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--depth-type", nargs="+", default=["geometric", "photometric"])
    ap.add_argument("--min-views", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--min-confidence", type=float, nargs="+", default=[0.0, 0.2])
    ap.add_argument("--fusion-seeing", nargs="+", default=["all"], choices=("all", "unoccluded"))
    ap.add_argument("--min-cover", type=int, default=3)
    ap.add_argument("--min-consistent", type=int, default=None, help="refilter with this many consistent sources")
    ap.add_argument("--filter-seeing", action="store_true",
                    help="refilter with DensifyOptions.filter_seeing (fewer sources see it: all of those)")
    args = ap.parse_args()

    from dsm_accuracy import inner_footprint_mask

    from sdlmvs_colmap.eval_dsm import cloud_grid_vs_dsm, cloud_vs_dsm
    from sdlmvs_colmap.fusion import FusionOptions, fuse_points, remove_outliers
    from sdlmvs_colmap.workspace import open_workspace

    flight, out = args.work / "flight", args.work / "out"
    truth = json.loads((flight / "truth.json").read_text())
    gt = flight / "dsm_gt.tif"
    mask = inner_footprint_mask(truth, gt, args.work / "inner_mask.tif", args.min_cover)
    if args.min_consistent is not None or args.filter_seeing:
        import os
        import shutil

        from _reuse import densify_options_of

        from sdlmvs_colmap.densify import densify

        done = json.loads((out / "dense" / "stereo" / "densify.json").read_text())
        n = args.min_consistent if args.min_consistent is not None else done.get("min_consistent", 2)
        copy = args.work / f"refilter_{n}{'_seeing' if args.filter_seeing else ''}" / "out"
        if not copy.exists():  # hard links: densify replaces files atomically, the run stays as it is
            shutil.copytree(out, copy, symlinks=True, copy_function=os.link)
        # the run's own settings but the filter's: densify refilters and keeps the network's maps
        densify(copy, densify_options_of(done, min_consistent=n, filter_seeing=args.filter_seeing, device="cpu"))
        out = copy
    rows = []
    for depth_type, min_views, min_conf, fseeing in itertools.product(
            args.depth_type, args.min_views, args.min_confidence, args.fusion_seeing):
        opts = FusionOptions(depth_type=depth_type, min_views=min_views, min_confidence=min_conf, seeing=fseeing)
        t = time.perf_counter()
        ws = open_workspace(out, depth_type)
        pts = fuse_points(ws, opts)
        pts = remove_outliers(pts, opts.outlier_neighbors, opts.outlier_std)
        xyz = pts.xyz + np.asarray(ws.georef.offset, float)
        rows.append({"depth_type": depth_type, "min_views": min_views, "min_confidence": min_conf, "seeing": fseeing,
                     "points": len(pts), "seconds": round(time.perf_counter() - t, 1),
                     "grid90": cloud_grid_vs_dsm(xyz, gt, mask=mask),
                     "cloud": cloud_vs_dsm(xyz, gt, mask=mask)})
    print(json.dumps({"work": str(args.work), "min_consistent": args.min_consistent,
                      "filter_seeing": args.filter_seeing, "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
