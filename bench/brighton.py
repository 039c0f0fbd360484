"""Real photos end to end: sfm -> undistort -> densify on the 18 Brighton Beach photos.

    nice -n 10 .venv/bin/python bench/brighton.py --ws /tmp/brighton_ws [--max-size 800]

Prints one JSON object: registered/unregistered images, georef (crs, residual, checks),
undistorted size, densify counts and timings. An existing ``WS/sparse`` is reused
(``--redo-sfm`` reruns it), so densify settings can be varied cheaply. ``--weights none``
runs a random-init network (plumbing and timing only; its depths are meaningless).
"""
from __future__ import annotations

import argparse
import json
import logging
import resource
import time
from pathlib import Path

from sdlmvs_colmap import logger
from sdlmvs_colmap.densify import DensifyOptions, densify
from sdlmvs_colmap.georef import read_georef
from sdlmvs_colmap.sfm import SfmOptions, run_sfm
from sdlmvs_colmap.undistort import UndistortOptions, undistort

# ../shared beside the repository, as in the development and CI checkouts.
IMAGES = Path(__file__).resolve().parents[2] / "shared" / "data" / "brighton_beach" / "images"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ws", type=Path, required=True)
    ap.add_argument("--images", type=Path, default=IMAGES)
    ap.add_argument("--redo-sfm", action="store_true")
    ap.add_argument("--undistort-size", type=int, default=1600)
    ap.add_argument("--max-size", type=int, default=1600, help="network input long side")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--weights", default="default", help="default, baseline, a path, or none")
    ap.add_argument("--device", default="auto")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logger.setLevel(logging.INFO)

    out: dict = {}
    t0 = time.perf_counter()
    if args.redo_sfm or not (args.ws / "sparse" / "images.bin").exists():
        sfm = run_sfm(args.images, args.ws, SfmOptions())
        out["sfm"] = {"n_images": sfm.n_images, "n_registered": sfm.n_registered,
                      "unregistered": sfm.unregistered, "n_points": sfm.n_points,
                      "reprojection_error_px": sfm.mean_reprojection_error_px, "seconds": sfm.seconds}
    else:
        out["sfm"] = json.loads((args.ws / "sfm.json").read_text())
    out["georef"] = read_georef(args.ws / "georef.json").to_json()
    und = undistort(args.ws, UndistortOptions(max_size=args.undistort_size))
    out["undistort"] = {"n_images": und.n_images, "image_size": und.image_size, "seconds": und.seconds,
                        "reused": und.reused}
    weights = None if args.weights.lower() == "none" else args.weights
    res = densify(args.ws, DensifyOptions(views=args.views, max_size=args.max_size, weights=weights,
                                          device=args.device, force=True))
    depth_maps = sorted((res.dense / "stereo" / "depth_maps").glob("*.geometric.bin"))
    out["densify"] = {"weights": args.weights, "device": res.device, "views": args.views,
                      "max_size": args.max_size, "n_images": res.n_images, "n_computed": len(res.computed),
                      "n_depth_maps": len(depth_maps), "no_sources": res.no_sources,
                      "fallback_ranges": res.fallback_ranges,
                      "input_size": sorted(set(map(tuple, res.input_size.values()))),
                      "seconds_per_image": res.seconds_per_image, "seconds": res.seconds,
                      "valid_photometric": res.mean_valid_photometric,
                      "valid_geometric": res.mean_valid_geometric}
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["seconds_total"] = time.perf_counter() - t0
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
