"""``sdlmvs reconstruct`` end to end on a synthetic flight: per-stage seconds, peak RSS, DSM accuracy.

    nice -n 5 .venv/bin/python bench/end_to_end.py [--images 20] [--size 1600x1200] [--seed 4242] [--work DIR]
        [--family B --oblique --gps rtk]      # the held-out hard flight of issue #12
        [--family B --rig --gps rtk]          # the same from a 5-camera oblique rig
        [--poses truth]                       # dense step on the true cameras (yardsticks' setting)

Generates the flight (seed disjoint from training, kept in --work for reruns), runs
reconstruct in a subprocess (so peak RSS is the run's own), scores ``dsm.tif`` against the
generator's ground truth with eval-dsm over the inner footprint, and the fused cloud point
by point against the same truth (``cloud_vs_truth``) and as the yardstick's unfilled DSM, a
90th-percentile grid of the cloud on the truth's cells (``grid90_vs_truth``), and prints one
JSON object. ``--family B`` renders the held-out scenes (photo textures, cloud shadows,
specular roofs), ``--oblique`` tilts the photos in turn forward/right/back/left, ``--rig``
shoots from a 5-camera oblique rig instead (nadir plus four 30° tilts at each station, as the
issue's hard flight), ``--gps rtk``
gives centimetre camera positions (georegistration then aligns the SfM to the true camera centres).
``--poses truth`` runs SfM for its matches only and replaces its model with the true cameras
(tie points triangulated from those matches with the true poses), the yardsticks' "SfM
aligned to the true cameras" even where SfM itself fails (family B's mirror-tiled photo
textures give thousands of consistent false matches on oblique flights).
Targets: issue #6, 20 images at 1600x1200 in <= 8 minutes on 2 CPU cores; issue #12, the
40-photo oblique family-B flight with grid90 completeness@1 m >= 95 %, median <= 0.05 m.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=20)
    ap.add_argument("--size", default="1600x1200")
    ap.add_argument("--max-size", type=int, default=1600)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--buffer", type=float, default=2.0, help="m trimmed off the inner footprint for eval-dsm")
    ap.add_argument("--min-cover", type=int, default=3, help="inner footprint: GT cells seen by this many images")
    ap.add_argument("--family", choices=("A", "B"), default="A")
    ap.add_argument("--oblique", action="store_true", help="photos tilted 30 deg in turn (an oblique survey)")
    ap.add_argument("--rig", action="store_true",
                    help="a 5-camera oblique rig: nadir + 4 photos tilted 30 deg at each station (implies --oblique)")
    ap.add_argument("--gps", choices=("consumer", "rtk"), default="consumer")
    ap.add_argument("--slope-deg", type=float, default=0.0,
                    help="family A: a planar terrain slope (a steep tuning twin of family B's terrain)")
    ap.add_argument("--terrain-relief", type=float, default=None,
                    help="family A: the terrain's undulation, peak to peak (m); default: the town's")
    ap.add_argument("--poses", choices=("sfm", "truth"), default="sfm",
                    help="truth: the dense step on the flight's true cameras (SfM for its matches only)")
    ap.add_argument("--no-slab", action="store_true", help="reconstruct --no-slab (one depth range per image)")
    ap.add_argument("--no-refine", action="store_true", help="reconstruct --no-refine (the network's depth as it is)")
    ap.add_argument("--zncc-weight", type=float, default=None, help="reconstruct --zncc-weight (the classical ZNCC prior)")
    ap.add_argument("--test-passes", type=int, default=None, help="reconstruct --test-passes (test-time flips)")
    ap.add_argument("--test-scales", default=None, metavar="S,S,...", help="reconstruct --test-scales (test-time view scales)")
    ap.add_argument("--adapt", type=float, default=None, help="reconstruct --adapt MINUTES")
    ap.add_argument("--ray", default=None, metavar="ADDRESS|local",
                    help="reconstruct --ray (densify on Ray; peak RSS then misses the Ray workers)")
    ap.add_argument("--precision", choices=("auto", "fp32", "bf16"), default=None, help="reconstruct --precision")
    ap.add_argument("--workers", type=int, default=None,
                    help="reconstruct --workers (densify's local processes; peak RSS is the largest one)")
    ap.add_argument("--from", dest="base", type=Path, default=None,
                    help="an earlier --work of the same flight: reuse its flight, SfM and undistortion")
    ap.add_argument("--reuse", action="store_true", help="score an existing run in --work instead of rerunning")
    args = ap.parse_args()
    if args.family == "B" and (args.slope_deg or args.terrain_relief is not None):
        ap.error("--slope-deg and --terrain-relief shape family A towns only")
    width, height = (int(v) for v in args.size.lower().split("x"))
    work = args.work or Path(tempfile.mkdtemp(prefix="sdlmvs_e2e_"))
    flight, out = work / "flight", work / "out"
    if args.base is not None and not (out / "report.json").exists():
        from _reuse import copy_sparse_run  # bench/ sibling

        work.mkdir(parents=True, exist_ok=True)
        if not flight.exists():
            flight.symlink_to((args.base / "flight").resolve())
        if args.poses == "sfm":
            copy_sparse_run(args.base / "out", out)

    if not (flight / "truth.json").exists():
        from sdlmvs_colmap.synth import FlightOptions, write_flight

        write_flight(flight, FlightOptions(n_images=args.images, width=width, height=height, seed=args.seed,
                                           family=args.family, oblique=args.oblique or args.rig,
                                           rig=args.rig, gps=args.gps, terrain_slope_deg=args.slope_deg,
                                           terrain_relief=args.terrain_relief))
    marker = out / ".sdlmvs" / "sfm.json"
    if args.poses == "truth" and not (marker.exists() and json.loads(marker.read_text()).get("poses") == "truth"):
        from _reuse import truth_sparse_run  # bench/ sibling

        matches = args.base / "out" if args.base is not None else work / "sfm"
        if not (matches / "database.db").exists():
            proc = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "-q", "sfm", str(flight / "images"),
                                   "-o", str(matches)], capture_output=True, text=True)
            if not (matches / "database.db").exists():
                raise SystemExit(f"sfm failed: {(proc.stderr.strip().splitlines() or ['?'])[-1]}")
        truth_sparse_run(matches, flight, out)
    wall = peak_rss_mb = None
    if not (args.reuse and (out / "report.json").exists()):
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "sdlmvs_colmap", "-q", "reconstruct", str(flight / "images"), "-o", str(out),
               "--views", str(args.views), "--max-size", str(args.max_size), "--weights", args.weights]
        cmd += [] if args.base is not None or args.poses == "truth" else ["--force"]
        cmd += ["--adapt", str(args.adapt)] if args.adapt else []
        cmd += ["--no-slab"] if args.no_slab else []
        cmd += ["--no-refine"] if args.no_refine else []
        cmd += ["--zncc-weight", str(args.zncc_weight)] if args.zncc_weight is not None else []
        cmd += ["--test-passes", str(args.test_passes)] if args.test_passes is not None else []
        cmd += ["--test-scales", args.test_scales] if args.test_scales is not None else []
        cmd += ["--ray", args.ray] if args.ray else []
        cmd += ["--workers", str(args.workers)] if args.workers else []
        cmd += ["--precision", args.precision] if args.precision else []
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f"reconstruct failed: {proc.stderr.strip().splitlines()[-1]}")
        peak_rss_mb = round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)

    from _machine import machine  # bench/ siblings
    from dsm_accuracy import inner_footprint_mask  # cells seen by >= min_cover images

    from sdlmvs_colmap.eval_dsm import EvalOptions, cloud_grid_vs_dsm, cloud_vs_dsm, eval_dsm
    from sdlmvs_colmap.fusion import read_ply
    from sdlmvs_colmap.georef import read_georef

    report = json.loads((out / "report.json").read_text())
    truth = json.loads((flight / "truth.json").read_text())
    mask = inner_footprint_mask(truth, flight / "dsm_gt.tif", work / "inner_mask.tif", args.min_cover)
    dsm_eval = eval_dsm(out / "dsm.tif", flight / "dsm_gt.tif", EvalOptions(mask=mask, buffer_m=args.buffer))
    cloud = read_ply(out / "fused.ply").xyz + np.array(read_georef(out / "georef.json").offset, float)
    cloud_eval = cloud_vs_dsm(cloud, flight / "dsm_gt.tif", mask=mask)
    grid_eval = cloud_grid_vs_dsm(cloud, flight / "dsm_gt.tif", mask=mask)
    print(json.dumps({
        "flight": {"family": args.family, "oblique": args.oblique or args.rig, "rig": args.rig,
                   "gps": args.gps, "seed": args.seed, "slope_deg": args.slope_deg,
                   "terrain_relief": args.terrain_relief},
        "poses": args.poses,
        "slab": not args.no_slab, "refine": not args.no_refine, "zncc_weight": args.zncc_weight, "test_passes": args.test_passes, "test_scales": args.test_scales, "adapt_minutes": args.adapt, "ray": args.ray, "workers": args.workers, "precision": args.precision, "images": args.images, "size": [width, height], "max_size": args.max_size, "views": args.views,
        "weights": args.weights, "weights_sha256": report["weights_sha256"],
        "seconds_total": None if wall is None else round(wall, 1),
        "seconds_per_stage": {k: round(v["seconds"], 1) for k, v in report["stages"].items()},
        "peak_rss_mb": peak_rss_mb,
        "registered": report["images"]["registered"], "points": report["points"],
        "dsm": report["dsm"], "dsm_vs_truth": dsm_eval, "cloud_vs_truth": cloud_eval,
        "grid90_vs_truth": grid_eval,
        "target_seconds": 480, "work": str(work), "machine": machine(),
    }, indent=2))


if __name__ == "__main__":
    main()
