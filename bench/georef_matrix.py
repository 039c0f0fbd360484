"""Georegistration matrix: terrain slope x GPS quality x XMP attitude x GCPs, judged on the truth.

    nice -n 5 .venv/bin/python bench/georef_matrix.py --work /tmp/georef_matrix [--terrains flat,slope4,slope8]

Per terrain, one synthetic flight (``synth.write_flight``, seeds 5101.., disjoint from the
training and other bench seeds) is rendered, COLMAP's SfM runs once (georeferencing off),
and the dense step runs once on the model aligned to the *true* camera centres: its DSM is
the floor. Every matrix cell then draws its own photo metadata from the generator's error
models (GPS: rtk 2/3 cm, consumer 2/4 m, drift = consumer + 1.5 m per photo + random walk,
none; DJI XMP gimbal attitude with 0.3 deg noise and barometric altitude, or none; 6 GCP
targets with 2 held out as checkpoints, or none), runs ``georegister`` on the COLMAP-frame
model and moves the floor's fused cloud by the resulting similarity relative to the true
one: the cell's DSM differs from the floor only by its georegistration. Where survey-grade
GPS triggers COLMAP's pose-prior BA the model is also reshaped, which a moved cloud cannot
show: there the best similarity of the camera centres moves it, and ``target_rms_m`` (all
six targets triangulated in the cell's final model vs their true positions) shows the gain.

Per cell: tilt error (deg, angle between the true and estimated vertical), horizontal and
vertical camera-centre RMS error (m), DSM median |dz| and completeness@1 m against the true
DSM over the inner footprint (10 m in from the GT's edge), raw and after removing the median
vertical bias, checkpoint RMS, the sources used and the stated tilt sigma. DSM: 75th
percentile cells at 2 x GSD, unfilled. Prints JSON (also written to --json).
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

TERRAINS = {  # name: (slope deg, undulation m, mission, oblique)
    "flat": (0.0, 3.0, "constant", False),
    "slope4": (4.0, 8.0, "terrain-following", False),
    "slope8": (8.0, 8.0, "constant", False),
    "slope8-follow": (8.0, 10.0, "terrain-following", False),
    "oblique6": (6.0, 8.0, "constant", True),  # every photo 30 deg off nadir, in turn fwd/right/back/left
}
GPS = {
    "rtk": dict(gps="rtk"),
    "consumer": dict(gps="consumer", gps_sigma_h=2.0, gps_sigma_v=4.0),
    "drift": dict(gps="consumer", gps_sigma_h=2.0, gps_sigma_v=2.0, alt_drift=1.5, alt_walk=0.5),
    "none": dict(gps="none"),
}
CHECKPOINTS = ("GCP02", "GCP05")


def _flight_options(args, terrain: str, seed: int, **extra):
    from sdlmvs_colmap.synth import FlightOptions

    slope, relief, mission, oblique = TERRAINS[terrain]
    return FlightOptions(n_images=args.images * (2 if oblique else 1), width=args.width, height=args.height,
                         seed=seed, terrain_slope_deg=slope, terrain_relief=relief, mission=mission,
                         oblique=oblique, forward_overlap=0.8 if oblique else 0.75, n_gcps=6, **extra)


def _true_alignment(rec, truth: dict):
    """Similarity SfM -> true local frame from the registered camera centres (exact cameras)."""
    from sdlmvs_colmap.georef import similarity_3d

    centres = {im["name"]: np.array(im["centre_local"]) for im in truth["images"]}
    names = [rec.image(i).name for i in rec.reg_image_ids()]
    src = np.array([rec.find_image_with_name(n).projection_center() for n in names])
    return similarity_3d(src, np.array([centres[n] for n in names]))


def _prepare(args, terrain: str, seed: int) -> dict:
    """Flight, SfM (COLMAP frame) and the true-aligned dense step; resumable."""
    import pycolmap

    from sdlmvs_colmap.densify import DensifyOptions, densify
    from sdlmvs_colmap.fusion import fuse
    from sdlmvs_colmap.georef import Georef, write_georef
    from sdlmvs_colmap.sfm import SfmOptions, run_sfm, write_model
    from sdlmvs_colmap.synth import write_flight
    from sdlmvs_colmap.undistort import UndistortOptions, undistort

    root = args.work / terrain
    flight, sfm_ws, ws = root / "flight", root / "sfm", root / "aligned"
    t: dict[str, float] = {}
    if not (flight / "truth.json").exists():
        t0 = time.perf_counter()
        write_flight(flight, _flight_options(args, terrain, seed))
        t["flight"] = time.perf_counter() - t0
    truth = json.loads((flight / "truth.json").read_text())
    if not (sfm_ws / "sparse" / "images.bin").exists():
        t0 = time.perf_counter()
        run_sfm(flight / "images", sfm_ws, SfmOptions(max_image_size=max(args.width, args.height), georeference=False))
        t["sfm"] = time.perf_counter() - t0
    if not (ws / "fused.ply").exists():
        rec = pycolmap.Reconstruction(str(sfm_ws / "sparse"))
        s, R, tr = _true_alignment(rec, truth)
        rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), tr))
        ws.mkdir(parents=True, exist_ok=True)
        if not (ws / "images").exists():
            shutil.copytree(sfm_ws / "images", ws / "images", symlinks=True)
        write_model(rec, ws / "sparse")
        write_georef(ws / "georef.json", Georef(f"EPSG:{truth['epsg']}", list(truth["offset"]), "truth",
                                                details={"frame": "crs"}))
        t0 = time.perf_counter()
        undistort(ws, UndistortOptions(max_size=max(args.width, args.height)))
        res = densify(ws, DensifyOptions(views=args.views, max_size=args.depth_size, weights=args.weights))
        fuse(ws, ws / "fused.ply")
        t["dense"] = time.perf_counter() - t0
        t["densify_valid_geometric"] = res.mean_valid_geometric
    return {"flight": flight, "sfm": sfm_ws, "aligned": ws, "truth": truth, "seconds": t}


def _dsm_metrics(xyz_crs: np.ndarray, points, gt: Path, gsd: float, tmp: Path, crs: str) -> dict:
    """Unfilled DSM of the cloud vs the true DSM: raw and after removing the median bias."""
    from sdlmvs_colmap.dsm import NODATA, drop_islands, rasterize, write_cog
    from sdlmvs_colmap.eval_dsm import EvalOptions, eval_dsm

    r = rasterize(xyz_crs, points.sigma, points.confidence, gsd)
    r = drop_islands(r, int(np.ceil(4.0 / gsd ** 2)))
    write_cog(tmp, np.where(np.isfinite(r.height), r.height, NODATA).astype(np.float32), r, crs, NODATA)
    e = eval_dsm(tmp, gt, EvalOptions(align=True, max_shift_m=0.0, buffer_m=10.0))
    return {"median_abs_dz": e["median_abs_dz"], "completeness_1m": e["completeness_1m"],
            "bias_m": e["aligned"]["bias_m"], "median_abs_dz_unbiased": e["aligned"]["median_abs_dz"],
            "completeness_1m_unbiased": e["aligned"]["completeness_1m"]}


def _cell(args, prep: dict, gps: str, xmp: bool, gcp: bool, seed: int, floor_points) -> dict:
    import pycolmap

    from sdlmvs_colmap.gcp import read_gcp_file, triangulate_gcps
    from sdlmvs_colmap.georef import GeorefOptions, georegister
    from sdlmvs_colmap.georef import similarity_3d
    from sdlmvs_colmap.synth.flight import capture_metadata

    truth, terrain = prep["truth"], prep["flight"].parent.name
    o = _flight_options(args, terrain, seed, xmp=xmp, **GPS[gps])
    cams = [np.array(im["cam_from_world"]) for im in truth["images"]]
    rng = np.random.default_rng(np.random.SeedSequence([seed, sorted(GPS).index(gps), 0x6E0]))
    names = [im["name"] for im in truth["images"]]
    metas = dict(zip(names, (m for m, _ in capture_metadata(o, cams, rng, truth["offset"], truth["epsg"]))))
    rec = pycolmap.Reconstruction(str(prep["sfm"] / "sparse"))
    s_true, R_true, t_true = _true_alignment(rec, truth)
    sfm_centres = {rec.image(i).name: np.array(rec.image(i).projection_center()) for i in rec.reg_image_ids()}
    gcps = read_gcp_file(prep["flight"] / "gcp_list.txt") if gcp else None
    g = georegister(rec, metas, GeorefOptions(checkpoints=CHECKPOINTS if gcp else ()), gcps)
    row = {"terrain": terrain, "gps": gps, "xmp": xmp, "gcp": gcp, "crs": g.crs, "frame": g.details.get("frame"),
           "sources": g.details.get("sources_used"), "tilt_sigma_deg": g.details.get("tilt_sigma_deg"),
           "gps_v": g.details.get("gps_v"), "camera_plane_used": g.details.get("camera_plane_used")}
    # The estimated model frame vs the true one: M = est o true^-1 (both from the SfM frame).
    truth_c = {im["name"]: np.array(im["centre_local"]) for im in truth["images"]}
    reg = [rec.image(i) for i in rec.reg_image_ids()]
    est = np.array([im.projection_center() for im in reg])
    sfm = np.array([sfm_centres[im.name] for im in reg])
    s_est, R_est, t_est = similarity_3d(sfm, est)  # exact: rec was moved by one similarity
    R_m = R_est @ R_true.T
    up = R_m @ np.array([0.0, 0.0, 1.0])
    row["tilt_error_deg"] = float(np.degrees(np.arccos(np.clip(up[2], -1, 1))))
    if g.crs is None:
        row["note"] = g.details.get("reason")
        return row
    off_est, off_true = np.array(g.offset, float), np.array(truth["offset"], float)
    err = est + off_est - (np.array([truth_c[im.name] for im in reg]) + off_true)
    row["centre_rms_h_m"] = float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, 1))))
    row["centre_rms_v_m"] = float(np.sqrt(np.mean(err[:, 2] ** 2)))
    # floor cloud (true local) -> SfM frame -> estimated local -> CRS
    p = floor_points.xyz.astype(np.float64)
    p_sfm = (p - t_true) @ R_true / s_true
    xyz = p_sfm @ (s_est * R_est).T + t_est + off_est
    row["dsm"] = _dsm_metrics(xyz, floor_points, prep["flight"] / "dsm_gt.tif", 2 * truth["gsd"],
                              args.work / "cell.tif", g.crs)
    # Every cell: the targets triangulated in its final model against their true positions
    # (an independent check that also sees a reshaped model, e.g. after pose-prior BA).
    placed, _ = triangulate_gcps(rec, read_gcp_file(prep["flight"] / "gcp_list.txt"))
    true_t = {t["name"]: np.array(t["true_local"]) + off_true for t in truth["gcps"]}
    d = np.array([p.xyz_model + off_est - true_t[p.name] for p in placed]).reshape(-1, 3)
    if len(d):
        row["target_rms_m"] = {"horizontal": float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2, 1)))),
                               "vertical": float(np.sqrt(np.mean(d[:, 2] ** 2))), "mean_dz": float(d[:, 2].mean())}
    row["pose_prior_ba"] = "pose_prior_ba" in g.details
    cp = g.details.get("checkpoint_rms_m")
    if cp:
        row["checkpoint_rms_m"] = cp
        row["gcp_rms_m"] = g.details.get("gcp_rms_m")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--terrains", default="flat,slope4,slope8")
    ap.add_argument("--gps", default=",".join(GPS))
    ap.add_argument("--images", type=int, default=20)
    ap.add_argument("--width", type=int, default=1200)
    ap.add_argument("--height", type=int, default=900)
    ap.add_argument("--depth-size", type=int, default=800)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import pycolmap

    from sdlmvs_colmap.fusion import read_ply

    pycolmap.logging.minloglevel = int(pycolmap.logging.WARNING)
    args.work.mkdir(parents=True, exist_ok=True)
    rows, floors, seconds = [], {}, {}
    for terrain in args.terrains.split(","):
        seed = 5101 + list(TERRAINS).index(terrain)
        prep = _prepare(args, terrain, seed)
        seconds[terrain] = prep["seconds"]
        pts = read_ply(prep["aligned"] / "fused.ply")
        truth = prep["truth"]
        floors[terrain] = _dsm_metrics(pts.xyz + np.array(truth["offset"], float), pts, prep["flight"] / "dsm_gt.tif",
                                       2 * truth["gsd"], args.work / "cell.tif", f"EPSG:{truth['epsg']}")
        floors[terrain]["gsd_m"] = truth["gsd"]
        for gps in args.gps.split(","):
            for xmp in (False, True):
                for gcp in (False, True):
                    row = _cell(args, prep, gps, xmp, gcp, seed, pts)
                    row["floor_median_abs_dz"] = floors[terrain]["median_abs_dz"]
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    out = {"benchmark": "georef_matrix", "images": args.images, "size": [args.width, args.height],
           "floors": floors, "cells": rows, "targets": _targets(rows, floors), "seconds": seconds}
    text = json.dumps(out, indent=2)
    if args.json:
        args.json.write_text(text)
    print(text)


def _targets(rows: list[dict], floors: dict) -> dict:
    """The issue's targets: consumer GPS on sloping terrain (tilt <= 0.2 deg, DSM median <=
    1.5 x floor), and with GCPs checkpoint RMS <= 2 / 3 GSD (horizontal / vertical)."""
    out = []
    for r in rows:
        f = floors[r["terrain"]]
        if r["gps"] in ("consumer", "drift") and r["terrain"] != "flat":
            d = r.get("dsm") or {}
            out.append({"cell": f"{r['terrain']}/{r['gps']}/xmp={r['xmp']}/gcp={r['gcp']}",
                        "tilt_ok": r["tilt_error_deg"] <= 0.2,
                        "dsm_ok": d.get("median_abs_dz") is not None and d["median_abs_dz"] <= 1.5 * f["median_abs_dz"],
                        "dsm_unbiased_ok": d.get("median_abs_dz_unbiased") is not None
                        and d["median_abs_dz_unbiased"] <= 1.5 * f["median_abs_dz"]})
        if r.get("checkpoint_rms_m"):
            cp = r["checkpoint_rms_m"]
            out.append({"cell": f"{r['terrain']}/{r['gps']}/xmp={r['xmp']}/gcp=True/checkpoints",
                        "h_ok": cp["horizontal"] <= 2 * f["gsd_m"], "v_ok": cp["vertical"] <= 3 * f["gsd_m"]})
    return {"checks": out, "all_met": all(all(v for k, v in c.items() if k != "cell") for c in out)}


if __name__ == "__main__":
    main()
