"""Densify accuracy on a synthetic flight, judged by COLMAP itself against the true DSM.

    nice -n 10 .venv/bin/python bench/densify_accuracy.py --work /tmp/densify_acc [--weights default]

Chain: ``write_flight`` (seed 777, disjoint from training seeds) -> ``run_sfm`` (GPS
georegistration) -> ``undistort`` -> ``densify`` -> Debian ``colmap stereo_fusion``
(geometric) -> every fused point, moved to UTM with georef.json's offset, compared with
the ground-truth DSM at its (E, N). Prints JSON: median / 90th percentile vertical error
(target: median <= 0.3 m), the fraction of points within 0.5 m, point count, timings; and,
since GPS georegistration moves the whole cloud, the registered camera centres' mean error
against the truth and the cloud's error after removing its own median offset.
Meaningful only with trained weights; ``--weights none`` checks the plumbing.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

SEED = 777


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--images", type=int, default=12)
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument("--max-size", type=int, default=800)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--reuse-depth", action="store_true", help="keep depth maps already in the workspace")
    args = ap.parse_args()

    import open3d as o3d
    import rasterio

    from sdlmvs_colmap.densify import DensifyOptions, densify
    from sdlmvs_colmap.georef import read_georef
    from sdlmvs_colmap.sfm import SfmOptions, run_sfm
    from sdlmvs_colmap.synth import FlightOptions, write_flight
    from sdlmvs_colmap.undistort import UndistortOptions, undistort

    t: dict[str, float] = {}
    flight, ws = args.work / "flight", args.work / "ws"
    if not (flight / "truth.json").exists():
        t0 = time.perf_counter()
        write_flight(flight, FlightOptions(n_images=args.images, width=args.width, height=args.height, seed=SEED))
        t["flight"] = time.perf_counter() - t0
    if not (ws / "sparse" / "images.bin").exists():
        t0 = time.perf_counter()
        run_sfm(flight / "images", ws, SfmOptions(max_image_size=max(args.width, args.height)))
        t["sfm"] = time.perf_counter() - t0
    undistort(ws, UndistortOptions(max_size=max(args.width, args.height)))
    weights = None if args.weights.lower() == "none" else args.weights
    res = densify(ws, DensifyOptions(views=args.views, max_size=args.max_size, weights=weights,
                                     device=args.device, force=not args.reuse_depth))
    t["densify"] = res.seconds
    fused = args.work / "fused.ply"
    t0 = time.perf_counter()
    subprocess.run([shutil.which("colmap") or "colmap", "stereo_fusion", "--workspace_path", str(ws / "dense"),
                    "--input_type", "geometric", "--output_path", str(fused)], check=True, capture_output=True)
    t["fusion"] = time.perf_counter() - t0

    georef = read_georef(ws / "georef.json")
    pts = np.asarray(o3d.io.read_point_cloud(str(fused)).points).reshape(-1, 3) + np.array(georef.offset, float)
    with rasterio.open(flight / "dsm_gt.tif") as ds:
        col_f, row_f = ~ds.transform * (pts[:, 0], pts[:, 1])
        rows, cols = np.floor(row_f).astype(np.int64), np.floor(col_f).astype(np.int64)
        dsm = ds.read(1)
        inside = (rows >= 0) & (cols >= 0) & (rows < ds.height) & (cols < ds.width)
        z = np.full(len(pts), np.nan)
        z[inside] = dsm[rows[inside], cols[inside]]
        z[z == ds.nodata] = np.nan
    dz = pts[:, 2] - z
    ok = np.isfinite(dz)
    # GPS georegistration error (12 fixes, 0.8 / 1.5 m noise) shifts the whole cloud: report
    # the registered camera centres' error too, and the cloud's error after its own bias.
    import pycolmap

    truth = {im["name"]: np.array(im["utm"]) for im in json.loads((flight / "truth.json").read_text())["images"]}
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    centre_err = np.array([rec.image(i).projection_center() + np.array(georef.offset, float) - truth[rec.image(i).name]
                           for i in rec.reg_image_ids()])
    bias = float(np.median(dz[ok])) if ok.any() else 0.0
    out = {"benchmark": "densify_accuracy", "weights": args.weights, "device": res.device,
           "images": args.images, "size": [args.width, args.height], "max_size": args.max_size,
           "views": args.views, "georef": georef.crs, "n_points": int(len(pts)),
           "n_on_dsm": int(ok.sum()),
           "median_abs_dz_m": float(np.median(np.abs(dz[ok]))) if ok.any() else None,
           "p90_abs_dz_m": float(np.percentile(np.abs(dz[ok]), 90)) if ok.any() else None,
           "within_0.5m": float(np.mean(np.abs(dz[ok]) < 0.5)) if ok.any() else None,
           "median_dz_m": bias, "camera_centre_mean_error_m": centre_err.mean(0).tolist(),
           "median_abs_dz_after_bias_m": float(np.median(np.abs(dz[ok] - bias))) if ok.any() else None,
           "within_0.5m_after_bias": float(np.mean(np.abs(dz[ok] - bias) < 0.5)) if ok.any() else None,
           "target_median_abs_dz_m": 0.3, "valid_geometric": res.mean_valid_geometric, "seconds": t}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
