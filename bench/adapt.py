"""Depth with and without ``adapt`` on a synthetic flight, against ray-cast ground truth.

    nice -n 10 .venv/bin/python bench/adapt.py --work /tmp/sdlmvs_bench --minutes 3
        [--family B --oblique --images 24 --size 800x600]   # the held-out hard flight

Renders a flight (``write_flight``, seed 777, disjoint from the training seeds; ``--images``
640 x 480 photos) and builds its COLMAP dense workspace from the *true* cameras, with tie
points drawn from the true surface (kept only where no camera sees them occluded, moved by
``--point-noise`` metres), so SfM errors are out of the loop as in ``flight_depth.py``.
Then ``densify`` with the starting weights, ``adapt --minutes M`` on the same workspace
(learning from those filtered maps too, unless ``--w-pseudo 0``) and ``densify`` with the
adapted weights. For each it prints, over pixels whose true depth
lies inside densify's range: MAE, median and the share within 0.6 m of the network's depth
(``raw``), the same for the geometric-filtered maps (``filtered``) and ``completeness``:
the share of those pixels with a filtered depth within 0.6 m of the truth. ``--family B``
renders the held-out generator's scenes (photo textures, cloud shadows, specular roofs),
``--oblique`` tilts the photos 30 degrees in turn forward/right/back/left. Prints JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np

SEED = 777


def depth_errors(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> dict:
    err = np.abs(pred - gt)[mask]
    if err.size == 0:
        return {"mae": None, "median": None, "acc_0.6m": None, "n": 0}
    return {"mae": float(err.mean()), "median": float(np.median(err)), "acc_0.6m": float((err < 0.6).mean()),
            "n": int(err.size)}


def build_workspace(flight: Path, ws: Path, truth: dict, gts: list[np.ndarray], n_points: int,
                    noise: float, seed: int) -> None:
    """``ws/dense``: the flight's photos with their true PINHOLE cameras and tie points."""
    from sdlmvs_colmap.geometry import backproject, project
    from sdlmvs_colmap.sfm import reconstruction_from_poses

    rng = np.random.default_rng(seed)
    cams = [{"name": im["name"], "K": np.array(im["K"]), "cam_from_world": np.array(im["cam_from_world"]),
             "width": im["width"], "height": im["height"]} for im in truth["images"]]
    pts = []
    for c, gt in zip(cams, gts):
        P = backproject(gt, c["K"], c["cam_from_world"])[gt > 0]
        pts.append(P[rng.choice(len(P), n_points, replace=False)])
    pts = np.concatenate(pts)
    visible = np.ones(len(pts), bool)
    for c, gt in zip(cams, gts):  # a point hidden from a camera that would "see" it is no tie point
        u, v, z = project(pts, c["K"], c["cam_from_world"])
        ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
        inside = (z > 0) & (ui >= 0) & (vi >= 0) & (ui < c["width"]) & (vi < c["height"])
        d = np.zeros(len(pts))
        d[inside] = gt[vi[inside], ui[inside]]
        visible &= ~inside | (np.abs(d - z) < 0.3)
    pts = pts[visible] + rng.normal(0, noise, (int(visible.sum()), 3))
    if ws.exists():
        shutil.rmtree(ws)
    (ws / "dense" / "sparse").mkdir(parents=True)
    shutil.copytree(flight / "images", ws / "dense" / "images")
    reconstruction_from_poses(cams, pts).write(ws / "dense" / "sparse")


def score(ws: Path, gts: dict[str, np.ndarray]) -> dict:
    """Errors of the workspace's depth maps against the truth. The network's input is the
    photo resized to multiples of 16 (800 x 600 -> 800 x 592): the truth is resampled to it
    (nearest), which is exact up to half a pixel."""
    import cv2

    from sdlmvs_colmap.io.colmap_bin import read_array

    stereo = ws / "dense" / "stereo"
    ranges = {n: v["depth_range"] for n, v in json.loads((stereo / "densify.json").read_text())["images"].items()}
    raw, filt = [], []
    for name, (lo, hi) in ranges.items():
        gt = gts[name]
        photo = read_array(stereo / "depth_maps" / f"{name}.photometric.bin")
        geo = read_array(stereo / "depth_maps" / f"{name}.geometric.bin")
        if photo.shape != gt.shape:
            gt = cv2.resize(gt, photo.shape[::-1], interpolation=cv2.INTER_NEAREST)
        inside = (gt >= lo) & (gt <= hi)
        raw.append((photo, gt, inside & (photo > 0)))
        filt.append((geo, gt, inside & (geo > 0), inside))

    def pooled(rows):
        return depth_errors(*(np.concatenate([r[k].ravel() for r in rows]) for k in range(3)))

    good = sum(int((np.abs(r[0] - r[1]) < 0.6)[r[2]].sum()) for r in filt)
    return {"raw": pooled(raw), "filtered": {**pooled(filt), "kept": float(
        sum(int(r[2].sum()) for r in filt) / sum(int(r[3].sum()) for r in filt))},
            "completeness": good / sum(int(r[3].sum()) for r in filt)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--images", type=int, default=10)
    ap.add_argument("--views", type=int, default=5, help="densify views per reference")
    ap.add_argument("--points", type=int, default=300, help="tie points drawn per image")
    ap.add_argument("--point-noise", type=float, default=0.05, help="tie point noise (m, per axis)")
    ap.add_argument("--lr", type=float, default=None, help="adapt learning rate (default: AdaptOptions')")
    ap.add_argument("--w-photometric", type=float, default=None,
                    help="weight of the photometric loss (default: AdaptOptions'; 0 for the ablation)")
    ap.add_argument("--w-pseudo", type=float, default=None,
                    help="weight of the loss against the first densify's filtered maps (default: "
                         "AdaptOptions'; 0: without them, as before session 17)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--family", choices=("A", "B"), default="A")
    ap.add_argument("--oblique", action="store_true")
    ap.add_argument("--size", default="640x480", help="photo WxH (densify and adapt run at its long side)")
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))

    import torch

    from sdlmvs_colmap.adapt import AdaptOptions, adapt
    from sdlmvs_colmap.densify import DensifyOptions, densify
    from sdlmvs_colmap.synth import FlightOptions, RenderOptions, flight_town, render_view, write_flight

    torch.set_num_threads(args.threads)
    opts = FlightOptions(n_images=args.images, width=width, height=height, seed=SEED, family=args.family,
                         oblique=args.oblique)
    tag = "" if (args.family, args.oblique, width) == ("A", False, 640) else \
        f"_{args.family}{'_obl' if args.oblique else ''}_{width}"
    flight = args.work / f"adapt_flight_s{SEED}_{args.images}{tag}"
    if not (flight / "truth.json").exists():
        write_flight(flight, opts)
    truth = json.loads((flight / "truth.json").read_text())
    town = flight_town(opts)
    if args.family == "B":  # its renderer's depth is exact; the effects do not touch it
        from sdlmvs_colmap.synth import family_b

        def true_depth(K, T, w, h, i):
            return family_b.render_view(town, K, T, w, h, None, i)[1]
    else:
        quiet = RenderOptions(shadows=False, read_noise=0, shot_noise=0)

        def true_depth(K, T, w, h, i):
            return render_view(town, K, T, w, h, quiet, i)[1]
    gts = [true_depth(np.array(im["K"]), np.array(im["cam_from_world"]), im["width"], im["height"], i)
           for i, im in enumerate(truth["images"])]
    ws = args.work / f"adapt_ws{tag}"
    build_workspace(flight, ws, truth, gts, args.points, args.point_noise, SEED)
    by_name = {im["name"]: gt for im, gt in zip(truth["images"], gts)}

    size = max(width, height)
    dens = DensifyOptions(views=args.views, max_size=size, device="cpu")
    results = {"flight": {"images": args.images, "photo_size": [width, height], "views": args.views, "seed": SEED,
                          "family": args.family, "oblique": args.oblique,
                          "tie_points": args.points, "point_noise_m": args.point_noise}}
    t = time.perf_counter()
    densify(ws, dataclasses.replace(dens, weights=args.weights))
    results[args.weights] = {**score(ws, by_name), "densify_seconds": time.perf_counter() - t}
    adapted = args.work / f"adapt_weights{tag}" / "adapted.pt"
    a_opts = AdaptOptions(minutes=args.minutes, weights=args.weights, max_size=size, device="cpu")
    changed = {"lr": args.lr, "w_photometric": args.w_photometric, "w_pseudo": args.w_pseudo}
    a_opts = dataclasses.replace(a_opts, **{k: v for k, v in changed.items() if v is not None})
    res = adapt(ws, adapted, a_opts)
    t = time.perf_counter()
    densify(ws, dataclasses.replace(dens, weights=str(adapted)))
    results["adapted"] = {**score(ws, by_name), "densify_seconds": time.perf_counter() - t,
                          "adapt": {"steps": res.steps, "minutes": res.minutes, "lr": a_opts.lr,
                                    "w_photometric": a_opts.w_photometric, "w_pseudo": a_opts.w_pseudo,
                                    "held_loss": [res.loss_start, res.loss_end],
                                    "held_terms_start": res.terms_start, "held_terms_end": res.terms_end}}
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
