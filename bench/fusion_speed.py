"""Seconds and peak RSS of fuse, mesh (TSDF) and dsm on the synthetic flight.

The workspace is the ground-truth-depth workspace of ``bench/dsm_accuracy.py`` (20 images of
1600 x 1200, full-resolution depth maps by default; built once, then reused). Each stage runs
in its own process so its peak RSS is its own; ``rss_after_imports_mb`` is the same process
before the stage starts (numpy, Open3D, rasterio loaded). ``dsm`` reads the fused PLY, as
``sdlmvs dsm --points`` does. ``--workspace WS`` runs the stages on an existing dense
workspace instead (e.g. a ``bench/end_to_end.py`` run's ``out``; outputs in
``WORK/speed_workspace``), ``--stages`` picks them. Prints one JSON object.

    nice -n 10 .venv/bin/python bench/fusion_speed.py --work /tmp/sdlmvs_bench
    .venv/bin/python bench/fusion_speed.py --work /tmp/fs --workspace /tmp/e2e/B_rig/out --stages fuse
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def run_stage(stage: str, ws: Path, out: Path) -> dict:
    """Run one stage in this process; returns timing, peak RSS and the stage's counts."""
    import open3d  # noqa: F401  (imported up front so the stage timing excludes it)
    import rasterio  # noqa: F401

    from sdlmvs_colmap.dsm import DsmOptions, make_dsm
    from sdlmvs_colmap.fusion import fuse
    from sdlmvs_colmap.mesh import mesh

    base = _rss_mb()
    t0 = time.perf_counter()
    if stage == "fuse":
        r = fuse(ws, out / "fused.ply")
        info = {"points": r.n_points, "views": r.n_views_used, "outliers_removed": r.n_outliers_removed}
    elif stage == "mesh":
        r = mesh(ws, out / "mesh.ply")
        info = {"triangles": r.n_triangles, "voxel_m": r.voxel_size}
    else:
        r = make_dsm(ws, out / "dsm.tif", DsmOptions(points=out / "fused.ply"))
        info = {"cells": r.shape[0] * r.shape[1], "gsd_m": r.gsd, "points": r.n_points}
    return {"seconds": round(time.perf_counter() - t0, 2), "peak_rss_mb": round(_rss_mb(), 1),
            "rss_after_imports_mb": round(base, 1), **info}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("/tmp/sdlmvs_bench"))
    p.add_argument("--images", type=int, default=20)
    p.add_argument("--size", type=int, nargs=2, default=[1600, 1200], metavar=("W", "H"))
    p.add_argument("--depth-scale", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=777)
    p.add_argument("--workspace", type=Path, default=None, help="an existing dense workspace to run the stages on")
    p.add_argument("--stages", nargs="+", choices=["fuse", "mesh", "dsm"], default=["fuse", "mesh", "dsm"])
    p.add_argument("--stage", choices=["fuse", "mesh", "dsm"], help=argparse.SUPPRESS)
    p.add_argument("--ws", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.stage:  # child process; Open3D prints to stdout, so the result goes to a file
        (args.out / f"{args.stage}.json").write_text(json.dumps(run_stage(args.stage, args.ws, args.out)))
        return 0

    if args.workspace is not None:
        ws, out = args.workspace, args.work / "speed_workspace"
        result = {"workspace": str(ws)}
    else:
        from dsm_accuracy import build_gt_workspace, make_flight

        flight, truth, opts = make_flight(args.work, args.images, *args.size, args.seed)
        ws = build_gt_workspace(args.work, flight, truth, opts, args.depth_scale)
        out = args.work / f"speed_{ws.name}"
        result = {"workspace": str(ws), "images": len(truth["images"]),
                  "depth_map_size": [round(args.size[0] * args.depth_scale), round(args.size[1] * args.depth_scale)]}
    out.mkdir(parents=True, exist_ok=True)
    result.update({"cpus": os.cpu_count(), "load_average_at_start": os.getloadavg()[0]})
    for stage in args.stages:
        child = subprocess.run([sys.executable, __file__, "--stage", stage, "--ws", str(ws), "--out", str(out)],
                               capture_output=True, text=True)
        if child.returncode != 0:
            raise SystemExit(f"bench: {stage} failed:\n{child.stderr}")
        result[stage] = json.loads((out / f"{stage}.json").read_text())
    result["load_average_at_end"] = os.getloadavg()[0]
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
