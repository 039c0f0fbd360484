"""Real photos: ``sdlmvs reconstruct`` on Brighton Beach, and its DSM against two references.

    nice -n 5 .venv/bin/python bench/brighton_products.py --out /tmp/brighton [--max-size 1600]
    nice -n 5 .venv/bin/python bench/brighton_products.py --out /tmp/brighton_adapt --adapt 5 --from /tmp/brighton

1. Runs reconstruct on the 18 photos (skipped when ``--out`` already holds a finished run).
2. DSM vs the SfM tie points: dsm.tif sampled at every sparse point's (E, N), dz = DSM - z.
3. DSM vs OpenDroneMap's cloud of the same flight (``model.laz``, a peer's result, not
   ground truth): the ODM points are gridded like ours (75th percentile per cell) and compared
   with eval-dsm, raw and after a vertical bias + horizontal shift search (the two
   georegistrations differ by GPS error).
``--adapt M`` runs ``reconstruct --adapt M``; with ``--from RUN`` it starts from that run's
SfM and undistortion (same poses), so the two DSMs differ by the dense step alone.
``--dsm FILE`` scores another DSM of the same run (the report's numbers stay the run's).
``--focal-from-relative-altitude`` passes that SfM option on (the drone took off on the beach).
Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "brighton_beach"


def tie_point_agreement(out: Path, dsm: Path) -> dict:
    import pycolmap
    import rasterio

    georef = json.loads((out / "georef.json").read_text())
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    xyz = np.array([p.xyz for p in rec.points3D.values()]) + np.asarray(georef["offset"], float)
    with rasterio.open(dsm) as ds:
        z = np.array([v[0] for v in ds.sample(xyz[:, :2])], float)
        z[z == ds.nodata] = np.nan
    dz = z - xyz[:, 2]
    ok = np.isfinite(dz)
    return {"n_points": int(len(xyz)), "n_on_dsm": int(ok.sum()),
            "median_abs_dz_m": float(np.median(np.abs(dz[ok]))), "median_dz_m": float(np.median(dz[ok])),
            "within_0.5m": float(np.mean(np.abs(dz[ok]) < 0.5))}


def odm_agreement(dsm: Path, work: Path) -> dict:
    import laspy
    import rasterio

    from sdlmvs_colmap.dsm import fill_gaps, rasterize, write_cog
    from sdlmvs_colmap.eval_dsm import EvalOptions, eval_dsm

    las = laspy.read(DATA / "model.laz")
    crs = las.header.parse_crs().to_string()
    with rasterio.open(dsm) as ds:
        ours_crs, gsd = ds.crs.to_string(), float(ds.res[0])
    if crs != ours_crs:
        return {"error": f"ODM cloud is in {crs}, our DSM in {ours_crs}"}
    xyz = np.column_stack([las.x, las.y, las.z]).astype(np.float64)
    n = len(xyz)
    raster = fill_gaps(rasterize(xyz, np.full(n, np.nan), np.ones(n), gsd))
    odm_tif = work / "odm_dsm.tif"
    height = np.where(np.isfinite(raster.height), raster.height, -9999.0).astype(np.float32)
    write_cog(odm_tif, height, raster, crs, -9999.0)
    res = eval_dsm(dsm, odm_tif, EvalOptions(align=True, buffer_m=2.0))
    return {"odm_points": n, "gsd_m": gsd, **{k: res[k] for k in res if k not in ("pred", "gt", "options")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--max-size", type=int, default=1600)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--adapt", type=float, default=None, metavar="MINUTES")
    ap.add_argument("--from", dest="base", type=Path, default=None, help="reuse this run's SfM and undistortion")
    ap.add_argument("--focal-from-relative-altitude", action="store_true")
    ap.add_argument("--dsm", type=Path, default=None,
                    help="score this DSM of the run instead of OUT/dsm.tif (e.g. one from `sdlmvs dsm`)")
    args = ap.parse_args()
    dsm = args.dsm or args.out / "dsm.tif"
    t0 = time.perf_counter()
    if not (args.out / "report.json").exists():
        if args.base is not None:
            from _reuse import copy_sparse_run

            copy_sparse_run(args.base, args.out)
        cmd = [sys.executable, "-m", "sdlmvs_colmap", "reconstruct", str(DATA / "images"), "-o", str(args.out),
               "--max-size", str(args.max_size), "--views", str(args.views)]
        cmd += ["--adapt", str(args.adapt)] if args.adapt else []
        cmd += ["--focal-from-relative-altitude"] if args.focal_from_relative_altitude else []
        subprocess.run(cmd, check=True)
    report = json.loads((args.out / "report.json").read_text())
    print(json.dumps({
        "adapt_minutes": args.adapt, "from": None if args.base is None else str(args.base),
        "seconds_this_run": round(time.perf_counter() - t0, 1),
        "seconds_per_stage": {k: round(v["seconds"], 1) for k, v in report["stages"].items()},
        "registered": f"{report['images']['registered']}/{report['images']['total']}",
        "georef": {k: report["georef"].get(k) for k in ("crs", "offset", "residual_m", "agl_check",
                                                         "focal_from_relative_altitude")},
        "points": report["points"], "dsm": report["dsm"],
        "dsm_file": str(dsm),
        "dsm_vs_tie_points": tie_point_agreement(args.out, dsm),
        "dsm_vs_odm_cloud": odm_agreement(dsm, args.out),
    }, indent=2))


if __name__ == "__main__":
    main()
