"""Fusion's consistency tolerances vs the *filled* DSM, on finished ``end_to_end.py`` runs.

    nice -n 5 .venv/bin/python bench/fusion_tolerance.py --work /tmp/e2e/A_rig [/tmp/e2e/A_rig_obl ...]
        [--max-rel-depth 0.01 0.005] [--max-reproj 1.0 0.5] [--max-rel-sigma off 0.005]
        [--two-view-sigma off 0.002] [--sigma-weight-floor off 0.1] [--percentile 75 90]
        [--min-confidence-weight 0.05 1] [--fill-terrain off 80] [--gsd-factor 2 1.5]
        [--emit-once on off] [--max-spacing off 1]

For each WORK (an ``end_to_end.py --work`` folder: ``flight/`` with the truth, ``out/`` with
the densified workspace) and each combination, the product's own ``fuse`` and ``make_dsm``
run as ``reconstruct`` runs them (the same ``FusionOptions`` for both, the other fields at
their defaults; each cloud makes one DSM per ``--sigma-weight-floor``, ``--percentile`` and
``--min-confidence-weight``, ``--fill-terrain`` (``fill_terrain_window_m``; off = None) and
``--gsd-factor``, the ``DsmOptions`` fields of those names) into ``WORK/fusion_tolerance/``, and the DSM is scored like
``end_to_end.py`` scores ``out/dsm.tif`` (completeness@1 m, median |dz| over the inner
footprint), with the cloud's unfilled 90th-percentile grid beside it (and, with sub-pixel
samples, where they land on it: ``grid90_subpixel_cells``, :func:`new_cells`). No network runs.
``bench/completeness.py`` sweeps the other fusion switches on the grid only. Tune on family A;
report family B with the chosen values only. Prints JSON.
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


def new_cells(cloud, gt: Path, mask: Path) -> dict:
    """Where the sub-pixel samples of ``cloud`` (FusedPoints, GT CRS) land on the unfilled grid:
    the cells that hold a measured point (their median |dz| with and without the samples, the
    share whose height changes) and the cells only the samples fill (count, within 1 m, median)."""
    import rasterio

    from sdlmvs_colmap.eval_dsm import cloud_grid

    with rasterio.open(gt) as g, rasterio.open(mask) as m:
        h = g.read(1).astype(np.float64)
        if g.nodata is not None:
            h[h == g.nodata] = np.nan
        region = (m.read(1) != 0) & np.isfinite(h)
    without = cloud_grid(cloud.xyz[~cloud.interpolated], gt)
    with_ = cloud_grid(cloud.xyz, gt)
    held = region & np.isfinite(without)
    new = region & ~np.isfinite(without) & np.isfinite(with_)
    a, b = np.abs(without - h), np.abs(with_ - h)
    return {"held_cells": int(held.sum()), "held_median_without": float(np.median(a[held])),
            "held_median_with": float(np.median(b[held])), "held_changed": float((without[held] != with_[held]).mean()),
            "new_cells": int(new.sum()), "new_share_of_region": float(new.sum() / region.sum()),
            "new_within_1m": float((b[new] < 1.0).mean()) if new.any() else None,
            "new_median": float(np.median(b[new])) if new.any() else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, nargs="+", required=True)
    ap.add_argument("--max-rel-depth", type=float, nargs="+", default=[0.01, 0.005])
    ap.add_argument("--max-reproj", type=float, nargs="+", default=[1.0])
    ap.add_argument("--max-rel-sigma", nargs="+", default=["off"], help="FusionOptions.max_rel_sigma; off = None")
    ap.add_argument("--two-view-sigma", nargs="+", default=["off"],
                    help="FusionOptions.two_view_max_rel_sigma; off = None")
    ap.add_argument("--sigma-weight-floor", nargs="+", default=["off"],
                    help="DsmOptions.sigma_weight_floor_m (metres); off = None")
    ap.add_argument("--percentile", type=float, nargs="+", default=[75.0], help="DsmOptions.percentile")
    ap.add_argument("--min-confidence-weight", type=float, nargs="+", default=[0.05],
                    help="DsmOptions.min_confidence_weight (1: the uncertainty ignores confidence)")
    ap.add_argument("--buffer", type=float, default=2.0, help="as end_to_end.py --buffer")
    ap.add_argument("--fill-terrain", nargs="+", default=["80"],
                    help="DsmOptions.fill_terrain_window_m (m); off = None (hole planes only)")
    ap.add_argument("--gsd-factor", type=float, nargs="+", default=[2.0],
                    help="DsmOptions.gsd_factor: the DSM cell in depth-map GSDs")
    ap.add_argument("--min-cover", type=int, default=3, help="as end_to_end.py --min-cover")
    ap.add_argument("--emit-once", nargs="+", default=["on"], choices=("on", "off"),
                    help="FusionOptions.emit_once (off: every view emits its agreeing pixels)")
    ap.add_argument("--max-spacing", nargs="+", default=["1"],
                    help="FusionOptions.max_spacing (GSDs; off = None: no sub-pixel samples)")
    args = ap.parse_args()

    from dsm_accuracy import inner_footprint_mask

    from sdlmvs_colmap.dsm import DsmOptions, make_dsm
    from sdlmvs_colmap.eval_dsm import EvalOptions, cloud_grid_vs_dsm, eval_dsm
    from sdlmvs_colmap.fusion import FusionOptions, fuse, read_ply
    from sdlmvs_colmap.georef import read_georef

    runs = []
    for work in args.work:
        flight, out = work / "flight", work / "out"
        truth = json.loads((flight / "truth.json").read_text())
        mask = inner_footprint_mask(truth, flight / "dsm_gt.tif", work / "inner_mask.tif", args.min_cover)
        offset = np.array(read_georef(out / "georef.json").offset, float)
        weights = json.loads((out / "dense" / "stereo" / "densify.json").read_text()).get("weights")
        dest = work / "fusion_tolerance"
        dest.mkdir(exist_ok=True)
        for rel, reproj, sig, two, once, spacing in itertools.product(
                args.max_rel_depth, args.max_reproj, args.max_rel_sigma, args.two_view_sigma, args.emit_once,
                args.max_spacing):
            t = time.perf_counter()
            sigma = None if sig == "off" else float(sig)
            two_view = None if two == "off" else float(two)
            max_spacing = None if spacing == "off" else float(spacing)
            opts = FusionOptions(max_rel_depth=rel, max_reproj_px=reproj, max_rel_sigma=sigma,
                                 two_view_max_rel_sigma=two_view, emit_once=once == "on", max_spacing=max_spacing,
                                 write_laz=False)
            tag = f"{rel:g}_{reproj:g}_{sig}_{two}_{once}_{spacing}"
            ply = dest / f"fused_{tag}.ply"
            fused = fuse(out, ply, opts)
            cloud = read_ply(ply)
            cloud.xyz += offset
            grid = cloud_grid_vs_dsm(cloud.xyz, flight / "dsm_gt.tif", mask=mask)
            cells = new_cells(cloud, flight / "dsm_gt.tif", mask) if fused.n_interpolated else None
            del cloud
            for floor, pct, cmin, terrain, factor in itertools.product(
                    args.sigma_weight_floor, args.percentile, args.min_confidence_weight, args.fill_terrain,
                    args.gsd_factor):
                tif = dest / f"dsm_{tag}_{floor}_{pct:g}_{cmin:g}_{terrain}_{factor:g}.tif"
                window = None if terrain == "off" else float(terrain)
                make_dsm(out, tif, DsmOptions(points=ply, fusion=opts, percentile=pct, min_confidence_weight=cmin,
                                              sigma_weight_floor_m=None if floor == "off" else float(floor),
                                              fill_terrain_window_m=window, gsd_factor=factor))
                dsm = eval_dsm(tif, flight / "dsm_gt.tif", EvalOptions(mask=mask, buffer_m=args.buffer))
                runs.append({"work": str(work), "weights": weights, "max_rel_depth": rel, "max_reproj_px": reproj,
                             "max_rel_sigma": sigma, "two_view_max_rel_sigma": two_view, "emit_once": once == "on",
                             "max_spacing": max_spacing,
                             "sigma_weight_floor_m": None if floor == "off" else float(floor), "percentile": pct,
                             "min_confidence_weight": cmin, "fill_terrain_window_m": window, "gsd_factor": factor,
                             "seconds": round(time.perf_counter() - t, 1),
                             "dsm": {k: dsm[k] for k in ("completeness_1m", "median_abs_dz", "mean_dz")},
                             "points": fused.n_points, "interpolated": fused.n_interpolated,
                             "grid90": {k: grid[k] for k in ("completeness_1m", "median_abs_dz")},
                             "grid90_subpixel_cells": cells})
                print(json.dumps(runs[-1]), file=sys.stderr, flush=True)
    print(json.dumps({"runs": runs}, indent=1))


if __name__ == "__main__":
    main()
