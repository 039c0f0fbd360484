"""The network's depth on a drone flight, against ray-cast ground truth (no SfM in the loop).

    nice -n 10 .venv/bin/python bench/flight_depth.py --work /tmp/sdlmvs_bench --weights default baseline

Renders a synthetic flight (``write_flight``, seed 777, disjoint from the training seeds;
800 x 600 photos, the depth-map size ``reconstruct`` uses on a CPU) and, with the *true*
cameras, runs the network on every image with its nearest ``views - 1`` neighbours as
sources and the depth range COLMAP's sparse points would give: the 1st-99th percentile of
the true depth widened x0.75 / x1.25 (``views.py``); ``infer_depth`` turns sources from the
opposite flight line to the reference's heading, as ``densify`` does. This isolates the network's
accuracy on flight geometry from SfM and fusion. Per weights it prints, over pixels with
true depth inside the range: MAE, median and the fraction within 0.6 m (``raw``), and the
same after the multi-view geometric filter of ``densify`` (``filtered``, with the kept
fraction) — what fusion and the DSM get to work with.

``--volume-mb 0 32 16`` repeats each run with the network's cost volumes built in bands of
that many MiB (0: whole maps) and reports, per budget, |depth - whole-map depth| (``vs_whole``).
"""
from __future__ import annotations

import argparse
import json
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


def main() -> None:
    from sdlmvs_colmap.densify import DensifyOptions, geometric_filter, infer_depth

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--weights", nargs="+", default=["default", "baseline"])
    ap.add_argument("--images", type=int, default=8)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--size", type=int, nargs=2, default=(800, 592), metavar=("W", "H"),
                    help="network input, multiples of 16")
    ap.add_argument("--widen", type=float, nargs=2, default=(0.75, 1.25))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--volume-mb", type=float, nargs="+", default=[DensifyOptions.volume_mb or 0],
                    help="band budgets of the network (0: whole maps)")
    args = ap.parse_args()

    import cv2
    import torch

    from sdlmvs_colmap.geometry import scale_centre_K
    from sdlmvs_colmap.model.weights import load_model
    from sdlmvs_colmap.synth import FlightOptions, RenderOptions, flight_town, render_view, write_flight

    torch.set_num_threads(args.threads)
    opts = FlightOptions(n_images=args.images, width=800, height=600, seed=SEED)
    flight = args.work / f"flight_depth_s{SEED}_{args.images}"
    if not (flight / "truth.json").exists():
        write_flight(flight, opts)
    truth = json.loads((flight / "truth.json").read_text())
    town = flight_town(opts)
    w, h = args.size
    quiet = RenderOptions(shadows=False, read_noise=0, shot_noise=0)
    cams, rgbs, gts = [], [], []
    for i, im in enumerate(truth["images"]):
        K, T = np.array(im["K"]), np.array(im["cam_from_world"])
        cams.append((K, T))
        rgbs.append(cv2.cvtColor(cv2.imread(str(flight / "images" / im["name"])), cv2.COLOR_BGR2RGB))
        Kn = scale_centre_K(K, w / im["width"], h / im["height"])
        gts.append((render_view(town, Kn, T, w, h, quiet, i)[1], Kn, T))
    centres = np.array([-(T[:3, :3].T @ T[:3, 3]) for _, T in cams])
    dens = DensifyOptions()
    results = {"flight": {"images": len(cams), "photo_size": [800, 600], "network_size": [w, h],
                          "views": args.views, "widen": list(args.widen), "seed": SEED}}
    runs = [(name, vmb) for name in args.weights for vmb in args.volume_mb]
    whole = {}
    for name, vmb in runs:
        model = load_model(name)
        preds, ranges, t0 = [], [], time.perf_counter()
        for i in range(len(cams)):
            order = np.argsort(np.linalg.norm(centres - centres[i], axis=1))[: args.views]
            gt = gts[i][0]
            p1, p99 = np.percentile(gt[gt > 0], (1, 99))
            rng = (p1 * args.widen[0], p99 * args.widen[1])
            depth, _, _ = infer_depth(model, "cpu", [rgbs[j] for j in order], [cams[j][0] for j in order],
                                      [cams[j][1] for j in order], (w, h), rng, volume_mb=vmb or None)
            preds.append((depth, order))
            ranges.append(rng)
        seconds = (time.perf_counter() - t0) / len(cams)
        raw, filt, kept = [], [], []
        for i, (depth, order) in enumerate(preds):
            gt, K, T = gts[i]
            inside = (gt >= ranges[i][0]) & (gt <= ranges[i][1])
            raw.append((depth, gt, inside))
            srcs = [(preds[j][0], gts[j][1], gts[j][2]) for j in order[1:]]
            ok = geometric_filter(depth, K, T, srcs, dens.min_consistent, dens.max_reproj_px, dens.max_rel_depth,
                                  dens.filter_seeing)
            filt.append((depth, gt, inside & ok))
            kept.append(float((inside & ok).sum() / max(inside.sum(), 1)))

        def pooled(rows):
            return depth_errors(np.concatenate([r[0].ravel() for r in rows]),
                                np.concatenate([r[1].ravel() for r in rows]),
                                np.concatenate([r[2].ravel() for r in rows]))

        key = name if len(args.volume_mb) == 1 else f"{name}@{vmb:g}MB"
        results[key] = {"volume_mb": vmb or None, "raw": pooled(raw),
                        "filtered": {**pooled(filt), "kept": float(np.mean(kept))},
                        "range_ratio": float(np.mean([b / a for a, b in ranges])),
                        "seconds_per_image": seconds}
        if not vmb:
            whole[name] = [d for d, _ in preds]
        elif name in whole:
            diff = np.concatenate([np.abs(d - d0).ravel() for (d, _), d0 in zip(preds, whole[name])])
            results[key]["vs_whole"] = {"median_m": float(np.median(diff)), "p99_m": float(np.percentile(diff, 99)),
                                        "max_m": float(diff.max()), "over_1cm": float((diff > 0.01).mean())}
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
