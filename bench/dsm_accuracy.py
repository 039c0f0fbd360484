"""DSM accuracy of the fuse -> dsm chain on a synthetic flight, against the generator's GT DSM.

Two modes:

* ``--mode gt-depth`` (default): render a flight with ``write_flight`` (seed 777, disjoint from
  the training seeds), build a dense workspace from its true cameras with ground-truth depth
  maps ray-cast from the same town (optionally with Gaussian depth noise and matching sigma
  maps), then fuse, rasterise and evaluate. This checks the fusion/DSM chain alone.
* ``--mode workspace --ws WS --flight FLIGHT``: evaluate an existing (densified) workspace of
  that flight, e.g. one made by ``sdlmvs densify`` with the trained network.

The evaluation region is the inner footprint: GT cells seen by at least ``--min-cover``
cameras (ignoring occlusion), shrunk by ``--buffer`` metres. Prints one JSON object;
``--figure PNG`` also writes our hillshade beside the GT's.

    nice -n 10 .venv/bin/python bench/dsm_accuracy.py --work /tmp/sdlmvs_bench --figure docs/img/dsm_hillshade.png
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

SEED = 777
TARGETS = {"median_abs_dz": 0.25, "completeness_1m": 0.90}


def check_town(town, truth: dict, gt_tif: Path) -> None:
    import rasterio

    with rasterio.open(gt_tif) as ds:
        gt = ds.read(1).astype(np.float64)
        cell = ds.res[0]
        nodata = ds.nodata
    x0, y0, x1, y1 = truth["dsm_bounds_local"]
    ours = town.dsm(x0, y0, x1, y1, cell).astype(np.float64) + truth["offset"][2]
    same = np.isclose(np.where(gt == nodata, np.nan, gt), ours, atol=1e-3, equal_nan=True)
    if same.mean() < 0.999:
        raise SystemExit("bench: the rebuilt town does not match dsm_gt.tif")


def make_flight(work: Path, n_images: int, width: int, height: int, seed: int):
    """write_flight into work/flight once; returns (flight dir, truth dict, FlightOptions)."""
    from sdlmvs_colmap.synth import FlightOptions, write_flight

    opts = FlightOptions(n_images=n_images, width=width, height=height, seed=seed)
    flight = work / f"flight_s{seed}_{n_images}_{width}x{height}"
    if not (flight / "truth.json").exists():
        write_flight(flight, opts)
    return flight, json.loads((flight / "truth.json").read_text()), opts


def build_gt_workspace(work: Path, flight: Path, truth: dict, opts, depth_scale: float = 1.0,
                       noise: float = 0.0) -> Path:
    """Dense workspace with true cameras and ray-cast depth maps (+ noise, sigma maps)."""
    import shutil

    import pycolmap

    from sdlmvs_colmap.atomic import write_json
    from sdlmvs_colmap.geometry import centre_to_colmap_K, scale_centre_K
    from sdlmvs_colmap.io.colmap_bin import write_array
    from sdlmvs_colmap.synth import RenderOptions, flight_town, render_view

    ws = work / f"{flight.name}_ws_d{depth_scale:g}_n{noise:g}"
    if (ws / "dense" / "sparse" / "images.bin").exists():
        return ws
    town = flight_town(opts)
    check_town(town, truth, flight / "dsm_gt.tif")
    dense = ws / "dense"
    stereo = dense / "stereo"
    for sub in ("images", "sparse", "stereo/depth_maps", "stereo/confidence_maps", "stereo/sigma_maps"):
        (dense / sub).mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    rng = np.random.default_rng(SEED)
    quiet = RenderOptions(shadows=False, read_noise=0, shot_noise=0)
    for i, im in enumerate(truth["images"]):
        K, T = np.array(im["K"]), np.array(im["cam_from_world"])
        w, h = im["width"], im["height"]
        Kc = centre_to_colmap_K(K)
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            model="PINHOLE", width=w, height=h, params=[Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]], camera_id=i + 1))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=im["name"], camera_id=i + 1, image_id=i + 1),
                                         pycolmap.Rigid3d(T[:3]))
        shutil.copy(flight / "images" / im["name"], dense / "images" / im["name"])
        dw, dh = round(w * depth_scale), round(h * depth_scale)
        _, depth = render_view(town, scale_centre_K(K, dw / w, dh / h), T, dw, dh, quiet, i)
        if noise > 0:
            depth = np.where(depth > 0, depth + rng.normal(0, noise, depth.shape), 0)
            write_array(stereo / "sigma_maps" / f"{im['name']}.bin", np.full((dh, dw), noise, np.float32))
        write_array(stereo / "depth_maps" / f"{im['name']}.geometric.bin", depth.astype(np.float32))
        write_array(stereo / "confidence_maps" / f"{im['name']}.bin", np.ones((dh, dw), np.float32))
    rec.write(str(dense / "sparse"))
    write_json(ws / "georef.json", {"crs": f"EPSG:{truth['epsg']}", "offset": truth["offset"],
                                    "method": "truth", "residual_m": 0.0})
    return ws


def camera_cover(truth: dict, transform, heights: np.ndarray) -> np.ndarray:
    """(rows, cols) count of the truth's cameras whose frame holds each cell's point at
    ``heights`` (the GT surface; occlusion ignored), on the grid of ``transform``."""
    import rasterio

    rows, cols = np.mgrid[0:heights.shape[0], 0:heights.shape[1]]
    xs, ys = rasterio.transform.xy(transform, rows.ravel(), cols.ravel())
    off = np.asarray(truth["offset"], np.float64)
    pts = np.column_stack([np.asarray(xs) - off[0], np.asarray(ys) - off[1], heights.ravel() - off[2]])
    cover = np.zeros(len(pts), np.int32)
    for im in truth["images"]:
        K, T = np.array(im["K"]), np.array(im["cam_from_world"])
        pc = pts @ T[:3, :3].T + T[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
            v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
        cover += (pc[:, 2] > 0) & (u >= 0) & (u <= im["width"] - 1) & (v >= 0) & (v <= im["height"] - 1)
    return cover.reshape(heights.shape)


def inner_footprint_mask(truth: dict, gt_tif: Path, out_tif: Path, min_cover: int) -> Path:
    """uint8 raster on the GT grid: 1 where >= min_cover cameras see the GT surface point."""
    import rasterio

    with rasterio.open(gt_tif) as ds:
        gt = ds.read(1).astype(np.float64)
        profile = ds.profile
        cover = camera_cover(truth, ds.transform, gt)
        valid = gt != ds.nodata
    mask = ((cover >= min_cover) & valid).astype(np.uint8)
    profile.update(dtype="uint8", nodata=None, count=1)
    with rasterio.open(out_tif, "w", **profile) as dst:
        dst.write(mask, 1)
    return out_tif


def hillshade_figure(dsm_tif: Path, gt_tif: Path, out_png: Path) -> Path:
    """Our hillshade (left) beside the GT's resampled onto our grid (right), one PNG."""
    import rasterio
    from PIL import Image, ImageDraw
    from rasterio.warp import Resampling, reproject

    from sdlmvs_colmap.atomic import atomic_path
    from sdlmvs_colmap.dsm import hillshade

    with rasterio.open(dsm_tif) as d, rasterio.open(gt_tif) as g:
        ours = d.read(1).astype(np.float64)
        ours[ours == d.nodata] = np.nan
        gt = np.full(ours.shape, np.nan)
        reproject(g.read(1).astype(np.float64), gt, src_transform=g.transform, src_crs=g.crs,
                  src_nodata=g.nodata, dst_transform=d.transform, dst_crs=d.crs, dst_nodata=np.nan,
                  resampling=Resampling.bilinear)
        gsd = d.res[0]
    panels = []
    for z, label in ((ours, "ours (sdlmvs dsm)"), (gt, "ground truth")):
        s = hillshade(z, gsd)
        img = Image.fromarray(np.where(np.isfinite(s), 30 + 225 * np.nan_to_num(s), 0).astype(np.uint8))
        ImageDraw.Draw(img).text((8, 8), label, fill=255)
        panels.append(img)
    w, h = panels[0].size
    canvas = Image.new("L", (2 * w + 10, h), 0)
    canvas.paste(panels[0], (0, 0))
    canvas.paste(panels[1], (w + 10, 0))
    scale = min(1.0, 1600 / canvas.size[0])
    canvas = canvas.resize((int(canvas.size[0] * scale), int(canvas.size[1] * scale)), Image.LANCZOS)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_png) as tmp:
        canvas.save(tmp, format="PNG")
    return out_png


def uncertainty_calibration(dsm_tif: Path, unc_tif: Path, cells_tif: Path, gt_tif: Path, region_tif: Path) -> dict:
    """How often the true error is within 1 and 2 predicted sigmas, measured and filled cells
    apart (a calibrated Gaussian sigma gives 0.68 and 0.95), on the GT grid inside the region."""
    import rasterio
    from rasterio.warp import Resampling, reproject

    with rasterio.open(gt_tif) as g, rasterio.open(region_tif) as reg:
        gt = g.read(1).astype(np.float64)
        region = (reg.read(1) > 0) & (gt != g.nodata)

        def onto(path, resampling):
            with rasterio.open(path) as src:
                out = np.full(gt.shape, np.nan)
                reproject(src.read(1).astype(np.float64), out, src_transform=src.transform, src_crs=src.crs,
                          src_nodata=src.nodata, dst_transform=g.transform, dst_crs=g.crs, dst_nodata=np.nan,
                          resampling=resampling)
            return out

        h = onto(dsm_tif, Resampling.nearest)
        u = onto(unc_tif, Resampling.nearest)
        kind = onto(cells_tif, Resampling.nearest)
    result = {}
    for name, code in (("measured", 1), ("filled", 2)):
        sel = region & (kind == code) & np.isfinite(h) & np.isfinite(u)
        err = np.abs(h[sel] - gt[sel])
        result[name] = {"cells": int(sel.sum()),
                        "within_1_sigma": float(np.mean(err <= u[sel])) if sel.any() else None,
                        "within_2_sigma": float(np.mean(err <= 2 * u[sel])) if sel.any() else None,
                        "median_abs_dz": float(np.median(err)) if sel.any() else None,
                        "median_sigma": float(np.median(u[sel])) if sel.any() else None}
    return result


def run_chain(ws: Path, flight: Path, truth: dict, out: Path, args) -> dict:
    import rasterio

    from sdlmvs_colmap.dsm import DsmOptions, make_dsm
    from sdlmvs_colmap.eval_dsm import EvalOptions, eval_dsm
    from sdlmvs_colmap.fusion import FusionOptions, fuse

    t0 = time.perf_counter()
    fused = fuse(ws, out / "fused.ply", FusionOptions(min_views=args.min_views))
    t1 = time.perf_counter()
    dsm = make_dsm(ws, out / "dsm.tif", DsmOptions(points=fused.ply, gsd=args.gsd, percentile=args.percentile,
                                                  fusion=FusionOptions(min_views=args.min_views)))
    t2 = time.perf_counter()
    mask = inner_footprint_mask(truth, flight / "dsm_gt.tif", out / "inner_mask.tif", args.min_cover)
    ev = eval_dsm(dsm.dsm, flight / "dsm_gt.tif", EvalOptions(mask=mask, buffer_m=args.buffer, align=True))
    with rasterio.open(dsm.uncertainty) as u, rasterio.open(dsm.mask) as m:
        unc, cells = u.read(1), m.read(1)
    result = {
        "fuse": {"points": fused.n_points, "outliers_removed": fused.n_outliers_removed,
                 "seconds": round(t1 - t0, 2)},
        "dsm": {"gsd": dsm.gsd, "shape": list(dsm.shape), "measured_fraction": round(dsm.completeness, 4),
                "median_uncertainty_measured": float(np.median(unc[cells == 1])),
                "median_uncertainty_filled": float(np.median(unc[cells == 2])) if (cells == 2).any() else None,
                "seconds": round(t2 - t1, 2)},
        "eval": {k: v for k, v in ev.items() if k not in ("options", "pred", "gt")},
        "uncertainty_calibration": uncertainty_calibration(dsm.dsm, dsm.uncertainty, dsm.mask,
                                                           flight / "dsm_gt.tif", mask),
        "targets": TARGETS,
        "targets_met": bool(ev["median_abs_dz"] <= TARGETS["median_abs_dz"]
                            and ev["completeness_1m"] >= TARGETS["completeness_1m"]),
    }
    if args.figure:
        result["figure"] = str(hillshade_figure(dsm.dsm, flight / "dsm_gt.tif", Path(args.figure)))
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", choices=["gt-depth", "workspace"], default="gt-depth")
    p.add_argument("--work", type=Path, default=Path("/tmp/sdlmvs_bench"), help="scratch folder (reused)")
    p.add_argument("--ws", type=Path, help="workspace mode: the densified workspace")
    p.add_argument("--flight", type=Path, help="workspace mode: the flight folder (truth.json, dsm_gt.tif)")
    p.add_argument("--seed", type=int, default=SEED)
    p.add_argument("--images", type=int, default=20)
    p.add_argument("--size", type=int, nargs=2, default=[1600, 1200], metavar=("W", "H"))
    p.add_argument("--depth-scale", type=float, default=1.0, help="gt-depth: depth map size / image size")
    p.add_argument("--noise", type=float, default=0.0, help="gt-depth: depth noise std (m), also the sigma maps")
    p.add_argument("--min-views", type=int, default=3)
    p.add_argument("--gsd", type=float, default=None, help="DSM cell (default auto)")
    p.add_argument("--percentile", type=float, default=75.0)
    p.add_argument("--min-cover", type=int, default=3, help="cameras that must see an evaluated cell")
    p.add_argument("--buffer", type=float, default=2.0, help="shrink the inner footprint by this (m)")
    p.add_argument("--figure", help="write our hillshade beside the GT's here (PNG)")
    args = p.parse_args(argv)

    if args.mode == "gt-depth":
        flight, truth, opts = make_flight(args.work, args.images, *args.size, args.seed)
        ws = build_gt_workspace(args.work, flight, truth, opts, args.depth_scale, args.noise)
    else:
        if not (args.ws and args.flight):
            p.error("--mode workspace needs --ws and --flight")
        ws, flight = args.ws, args.flight
        truth = json.loads((flight / "truth.json").read_text())
    out = args.work / f"out_{ws.name}"
    result = {"mode": args.mode, "workspace": str(ws), "flight": str(flight), "seed": args.seed if args.mode == "gt-depth" else None,
              "images": len(truth["images"]), "image_size": [truth["images"][0]["width"], truth["images"][0]["height"]],
              "depth_scale": args.depth_scale if args.mode == "gt-depth" else None,
              "noise": args.noise if args.mode == "gt-depth" else None,
              **run_chain(ws, flight, truth, out, args)}
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
