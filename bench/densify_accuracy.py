"""Densify accuracy on a synthetic flight, judged by COLMAP itself against the true DSM.

    nice -n 10 .venv/bin/python bench/densify_accuracy.py --work /tmp/densify_acc [--weights default]
        [--gps-sigma 0.8,1.5]

Chain: ``write_flight`` (seed 777, disjoint from training seeds) -> ``run_sfm`` (GPS
georegistration) -> ``undistort`` -> ``densify`` -> Debian ``colmap stereo_fusion``
(geometric) -> every fused point, moved to UTM with georef.json's offset, compared with
the ground-truth DSM at its (E, N). Prints JSON: median / 90th percentile vertical error
(target: median <= 0.3 m), the fraction of points within 0.5 m, point count, timings; and,
since GPS georegistration moves the whole cloud, the registered camera centres' mean error
against the truth and the cloud's error after removing its own median offset.
Meaningful only with trained weights; ``--weights none`` checks the plumbing.

``--gps-sigma H,V`` sets the EXIF noise of the flight (std per horizontal axis, vertical):
0.8,1.5 is a consumer drone, 0.02,0.03 an RTK one. With consumer GPS the absolute error is
the georegistration's (a mean of 12 noisy fixes), which no dense step can remove; the RTK
flight measures what the dense chain adds, plus the self-calibration's vertical scale
error of a nadir flight (``SfmOptions.refine_intrinsics``); ``--fixed-intrinsics`` keeps the
(exact, synthetic) EXIF focal length, as with a calibrated camera. Use one ``--work``
folder per setting.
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
    ap.add_argument("--gps-sigma", default="0.8,1.5", metavar="H,V", help="EXIF GPS noise std (m)")
    ap.add_argument("--fixed-intrinsics", action="store_true", help="sfm keeps the EXIF focal length")
    ap.add_argument("--reuse-depth", action="store_true", help="keep depth maps already in the workspace")
    args = ap.parse_args()

    from sdlmvs_colmap.densify import DensifyOptions, densify
    from sdlmvs_colmap.eval_dsm import cloud_vs_dsm
    from sdlmvs_colmap.fusion import read_ply
    from sdlmvs_colmap.georef import read_georef
    from sdlmvs_colmap.sfm import SfmOptions, run_sfm
    from sdlmvs_colmap.synth import FlightOptions, write_flight
    from sdlmvs_colmap.undistort import UndistortOptions, undistort

    sigma_h, sigma_v = (float(v) for v in args.gps_sigma.split(","))
    t: dict[str, float] = {}
    flight, ws = args.work / "flight", args.work / "ws"
    if not (flight / "truth.json").exists():
        t0 = time.perf_counter()
        write_flight(flight, FlightOptions(n_images=args.images, width=args.width, height=args.height, seed=SEED,
                                           gps_sigma_h=sigma_h, gps_sigma_v=sigma_v))
        t["flight"] = time.perf_counter() - t0
    if not (ws / "sparse" / "images.bin").exists():
        t0 = time.perf_counter()
        run_sfm(flight / "images", ws, SfmOptions(max_image_size=max(args.width, args.height),
                                                  refine_intrinsics=not args.fixed_intrinsics))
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
    offset = np.array(georef.offset, float)
    pts = read_ply(fused).xyz + offset
    cloud = cloud_vs_dsm(pts, flight / "dsm_gt.tif")
    # GPS georegistration error (12 noisy fixes) shifts the whole cloud: report the
    # registered camera centres' error too (the cloud's own bias is in ``cloud``).
    import pycolmap

    truth = {im["name"]: np.array(im["utm"]) for im in json.loads((flight / "truth.json").read_text())["images"]}
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    centre_err = np.array([rec.image(i).projection_center() + offset - truth[rec.image(i).name]
                           for i in rec.reg_image_ids()])
    out = {"benchmark": "densify_accuracy", "weights": args.weights, "device": res.device,
           "images": args.images, "gps_sigma_m": [sigma_h, sigma_v],
           "refine_intrinsics": not args.fixed_intrinsics, "size": [args.width, args.height],
           "max_size": args.max_size, "views": args.views, "georef": georef.crs,
           **cloud, "camera_centre_mean_error_m": centre_err.mean(0).tolist(),
           "target_median_abs_dz_m": 0.3, "valid_geometric": res.mean_valid_geometric, "seconds": t}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
