"""The network's raw depth per photo with and without the scene slab, against ray-cast truth.

    nice -n 5 .venv/bin/python bench/slab_depth.py --work /tmp/e2e/A_obl --images IMG_0005.JPG IMG_0010.JPG \
        --margins 0.15 0.25 0.5

WORK is an ``end_to_end.py --work`` folder (``flight/dsm_gt.tif``, ``out/dense`` with the
registered model and ``out/georef.json``). For each photo the network runs with the sources
and depth range ``densify`` would use (``views.select_views``), once with one depth range per
photo (``--no-slab``) and once per upper slab margin (``ViewOptions.slab_margin[1]``). Truth:
each pixel's ray marched through the true DSM (a height field: facades are walls, no
overhangs) in 0.1 m steps. Prints, per setting and photo and pooled: median and mean |error|,
the fractions within 0.5 m and 2 m, and the fraction of true depths outside the range the
network was given, and the fraction within 0.5 m by how many of the photo's sources see the
pixel (its true surface point inside the source's frame; occlusions not counted).
``--visibility`` switches the visibility-aware cost on in weights trained without it
(``SDLMVSConfig.visibility``), to show what training with it has to undo. No geometric
filter: this is what the cost volume sees.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def dsm_raycast(K, T, size, dsm, transform, offset, near: float, far: float, step: float = 0.1):
    """z-depth (h, w) where each pixel's ray first goes below the DSM (0: no hit in [near, far])."""
    w, h = size
    inv = ~transform
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    R = T[:3, :3]
    C = -R.T @ T[:3, 3]
    rays = (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R).reshape(-1, 3)
    out = np.zeros(len(rays))
    todo = np.arange(len(rays))
    for d in np.arange(near, far, step):
        X = C + rays[todo] * d
        c, r = inv * (X[:, 0] + offset[0], X[:, 1] + offset[1])
        r = np.clip(np.round(r).astype(int), 0, dsm.shape[0] - 1)
        c = np.clip(np.round(c).astype(int), 0, dsm.shape[1] - 1)
        hit = X[:, 2] + offset[2] <= dsm[r, c]
        out[todo[hit]] = d
        todo = todo[~hit]
        if not todo.size:
            break
    return out.reshape(h, w)


def errors(pred, gt, lo, hi, conf, min_conf: float) -> dict:
    """Error statistics over pixels with truth; ``confident_*``: those fusion would lift
    (confidence >= ``min_conf``, FusionOptions.min_confidence)."""
    m = gt > 0
    e = np.abs(pred - gt)[m]
    keep = conf[m] >= min_conf
    return {"n": int(m.sum()), "median": float(np.median(e)), "mae": float(e.mean()),
            "within_0.5m": float((e < 0.5).mean()), "within_2m": float((e < 2).mean()),
            "outside_range": float(((gt < lo) | (gt > hi))[m].mean()),
            "confident": float(keep.mean()),
            "confident_within_0.5m": float((e[keep] < 0.5).mean()) if keep.any() else None,
            "within_0.5m_and_confident": float(((e < 0.5) & keep).mean())}


def sources_seeing(K, T, depth_gt, sources) -> np.ndarray:
    """Per pixel (h, w), how many of ``sources`` ((K, cam_from_world, (w, h)) each) have the
    pixel's true surface point (depth ``depth_gt`` > 0) inside their frame."""
    from sdlmvs_colmap.geometry import backproject

    X = backproject(depth_gt, K, T)
    count = np.zeros(depth_gt.shape, np.int32)
    for Ks, Ts, (ws, hs) in sources:
        p = (X @ Ts[:3, :3].T + Ts[:3, 3]) @ Ks.T
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
            count += (p[..., 2] > 0) & (x >= -0.5) & (y >= -0.5) & (x < ws - 0.5) & (y < hs - 0.5)
    return np.where(depth_gt > 0, count, -1)


def by_sources(pred, gt, seen) -> dict:
    """Fraction within 0.5 m and pixel share per number of sources that see the pixel."""
    m = gt > 0
    out = {}
    for k in range(int(seen.max()) + 1):
        sel = m & (seen == k)
        if sel.any():
            out[str(k)] = {"share": float(sel.sum() / m.sum()), "within_0.5m": float((np.abs(pred - gt)[sel] < 0.5).mean())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--images", nargs="+", required=True)
    ap.add_argument("--margins", type=float, nargs="+", default=[0.25], help="upper slab margins to run")
    ap.add_argument("--weights", default="default")
    ap.add_argument("--size", type=int, nargs=2, default=(784, 592), metavar=("W", "H"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--visibility", action="store_true", help="force the visibility-aware cost on")
    ap.add_argument("--min-confidence", type=float, default=None,
                    help="confidence fusion keeps (default: FusionOptions.min_confidence)")
    args = ap.parse_args()

    import pycolmap
    import rasterio
    import torch

    from sdlmvs_colmap.densify import _read_rgb, _views_from_model, infer_depth
    from sdlmvs_colmap.fusion import FusionOptions
    from sdlmvs_colmap.geometry import scale_centre_K, slab_depth_range
    from sdlmvs_colmap.model.weights import load_model
    from sdlmvs_colmap.views import ViewOptions, select_views

    torch.set_num_threads(args.threads)
    dense = args.work / "out" / "dense"
    offset = np.array(json.loads((args.work / "out" / "georef.json").read_text())["offset"], float)
    with rasterio.open(args.work / "flight" / "dsm_gt.tif") as ds:
        dsm, transform = ds.read(1).astype(np.float64), ds.transform
    rec = pycolmap.Reconstruction(dense / "sparse")
    views = _views_from_model(rec)
    model = load_model(args.weights)
    if args.visibility:
        for pss in model.pss:
            pss.visibility = True
    min_conf = FusionOptions.min_confidence if args.min_confidence is None else args.min_confidence
    w, h = args.size
    settings = [("no_slab", ViewOptions(slab=False))]
    settings += [(f"slab_{m:g}", ViewOptions(slab_margin=(ViewOptions.slab_margin[0], m))) for m in args.margins]
    truth, results = {}, {"work": str(args.work), "weights": args.weights, "size": [w, h],
                          "visibility": bool(model.pss[0].visibility), "min_confidence": min_conf,
                          "settings": {}}
    for key, vopts in settings:
        sel = select_views(rec, vopts)
        rows, pooled, t0 = {}, [], time.perf_counter()
        for name in args.images:
            s = sel[name]
            group = [name] + s.sources
            K = scale_centre_K(views[name].K, w / views[name].width, h / views[name].height)
            T = views[name].cam_from_world
            if name not in truth:
                truth[name] = dsm_raycast(K, T, (w, h), dsm, transform, offset, 0.5 * s.depth_min, 2 * s.depth_max)
            depth, conf, _ = infer_depth(model, "cpu", [_read_rgb(dense / "images" / g) for g in group],
                                      [views[g].K for g in group], [views[g].cam_from_world for g in group],
                                      (w, h), (s.depth_min, s.depth_max), slab=s.slab)
            lo, hi = slab_depth_range(K, T, s.slab, (w, h), (s.depth_min, s.depth_max))
            rows[name] = errors(depth, truth[name], lo, hi, conf, min_conf)
            seen = sources_seeing(K, T, truth[name], [
                (scale_centre_K(views[g].K, w / views[g].width, h / views[g].height), views[g].cam_from_world, (w, h))
                for g in s.sources])
            pooled.append((depth, truth[name], lo, hi, conf, seen))
        cat = [np.concatenate([p[i].ravel() for p in pooled]) for i in range(6)]
        results["settings"][key] = {
            "per_image": rows, "seconds_per_image": (time.perf_counter() - t0) / len(args.images),
            "pooled": errors(*cat[:5], min_conf), "pooled_by_sources": by_sources(cat[0], cat[1], cat[5])}
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
