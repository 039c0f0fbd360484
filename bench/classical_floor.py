"""Classical floor: a 7x7 ZNCC plane sweep, winner-take-all, on WHU-format samples.

    nice -n 10 .venv/bin/python bench/classical_floor.py --data data/whu_test [--views 3 5]
        [--limit 16] [--threads 2]

Same inputs as ``sdlmvs evaluate``: the same samples (``--limit`` spreads them over the set
the same way), the same views at full resolution and the reference camera file's depth
range. Planes are fronto-parallel to the reference and spaced by the camera's depth interval
across that range (at most ``--max-planes``; spaced wider if the range needs more). Each
pixel takes the plane with the highest ZNCC averaged over the sources that see its whole
window; no sub-plane refinement, no smoothing, no occlusion handling -- what a learned
method must beat. Prints one JSON object with the four paper metrics of
:mod:`sdlmvs_colmap.evaluate`.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sdlmvs_colmap.evaluate import average, depth_metrics, sample_indices
from sdlmvs_colmap.refine import source_rays

_GREY = (0.299, 0.587, 0.114)


@dataclass
class ZnccOptions:
    """window: ZNCC window side (odd); max_planes: cap on the number of depth planes;
    eps: floor of the ZNCC denominator (grey levels in [0, 1]) so untextured windows do not
    give arbitrary scores."""

    window: int = 7
    max_planes: int = 384
    eps: float = 1e-5


def depth_planes(depth_min: float, depth_max: float, interval: float, max_planes: int) -> np.ndarray:
    """Plane depths (D,) from depth_min to depth_max, ``interval`` apart unless that needs
    more than ``max_planes``."""
    n = int(np.floor((depth_max - depth_min) / interval + 1e-6)) + 1
    return np.linspace(depth_min, depth_max, int(np.clip(n, 2, max_planes)))


def plane_sweep_zncc(images, intrinsics, cam_from_world, planes, options: ZnccOptions | None = None,
                     source_counts: tuple[int, ...] | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Winner-take-all ZNCC plane sweep (numpy + OpenCV: per-plane remap and box filters are
    ~10x faster on CPU than batched torch ops).

    Args:
        images: (N, 3, H, W) float in [0, 1], the reference first (numpy or CPU tensor).
        intrinsics: (N, 3, 3) pixel-centre K. cam_from_world: (N, 4, 4), OpenCV axes.
        planes: (D,) depths of fronto-parallel planes in the reference camera, metres.
        source_counts: results for the first k sources, for each k (one sweep serves 3 and
            5 views); default (N - 1,).

    Returns:
        per source count: depth (H, W) float32 (0 where no plane had a valid source window)
        and its mean ZNCC score (H, W) float32 (-inf there).
    """
    import cv2

    o = options or ZnccOptions()
    images = np.asarray(images, np.float32)
    n, _, h, w = images.shape
    counts = tuple(source_counts or (n - 1,))
    # Centred grey levels: smaller sums, less float32 cancellation in the variances.
    grey = np.einsum("nchw,c->nhw", images, np.float32(_GREY)) - np.float32(0.5)
    win, pad = (o.window, o.window), o.window // 2

    def box(x):  # window means; the border reflects (BORDER_REFLECT_101)
        return cv2.blur(x, win)

    ref = grey[0]
    mu_r = box(ref)
    var_r = np.maximum(box(ref * ref) - mu_r * mu_r, 0)
    Ks, Ts = np.asarray(intrinsics, np.float64), np.asarray(cam_from_world, np.float64)
    # source pixel ~ d * A p + b for reference pixel p on the plane at depth d
    maps = [source_rays(Ks[0], Ts[0], Ks[s], Ts[s], (h, w)) for s in range(1, max(counts) + 1)]
    best = {c: np.full((h, w), -np.inf, np.float32) for c in counts}
    best_d = {c: np.zeros((h, w), np.float32) for c in counts}
    eps2 = np.float32(o.eps ** 2)
    for d in np.asarray(planes, np.float32):
        total = np.zeros((h, w), np.float32)
        valid = np.zeros((h, w), np.float32)
        for s, (Ap, b) in enumerate(maps, 1):
            z = d * Ap[2] + b[2]
            x = (d * Ap[0] + b[0]) / z
            y = (d * Ap[1] + b[1]) / z
            src = cv2.remap(grey[s], x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            mu_s = box(src)
            var_s = np.maximum(box(src * src) - mu_s * mu_s, 0)
            zncc = (box(ref * src) - mu_r * mu_s) / np.sqrt(var_r * var_s + eps2)
            # Valid: the window's centre at least half a window inside the source, so the
            # whole window is (up to the warp's small scale change).
            ok = (z > 0) & (x >= pad) & (x <= w - 1 - pad) & (y >= pad) & (y <= h - 1 - pad)
            total += np.where(ok, zncc, 0)
            valid += ok
            if s in counts:
                score = np.where(valid > 0, total / np.maximum(valid, 1), -np.inf)
                better = score > best[s]
                best[s][better] = score[better]
                best_d[s][better] = d
    return [(best_d[c], best[c]) for c in counts]


def evaluate_floor(data: Path, views: tuple[int, ...] = (3,), limit: int = 0,
                   options: ZnccOptions | None = None) -> dict[int, dict]:
    """The ZNCC floor on a WHU/LuoJia root for each view count, {views: metrics} as
    :func:`sdlmvs_colmap.evaluate.evaluate` returns them. One sweep per sample serves every
    view count: the 3-view sources are the first two of the 5-view ones."""
    from sdlmvs_colmap.model.data import DataOptions, WhuDataset

    o = options or ZnccOptions()
    dataset = WhuDataset(data, DataOptions(views=max(views)))
    indices = sample_indices(len(dataset), limit)  # the same samples evaluate() picks
    rows, seconds = {v: [] for v in views}, 0.0
    for i in indices:
        item = dataset[int(i)]
        dmin, dmax, step = (float(item[k]) for k in ("depth_min", "depth_max", "depth_interval"))
        t0 = time.perf_counter()
        out = plane_sweep_zncc(item["images"], item["intrinsics"], item["cam_from_world"],
                               depth_planes(dmin, dmax, step, o.max_planes), o, tuple(v - 1 for v in views))
        seconds += time.perf_counter() - t0
        for v, (depth, _) in zip(views, out):
            rows[v].append(depth_metrics(depth, item["depth"].numpy(), dmin, dmax, step))
    method = f"zncc {o.window}x{o.window} wta, <= {o.max_planes} planes, one sweep for views {list(views)}"
    return {v: {**average(rows[v]), "n_images": len(rows[v]),
                "seconds_per_image": seconds / max(len(rows[v]), 1), "method": method} for v in views}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="WHU-format root")
    ap.add_argument("--views", type=int, nargs="+", default=[3, 5])
    ap.add_argument("--limit", type=int, default=16, help="samples evaluated (0 = all)")
    ap.add_argument("--max-planes", type=int, default=ZnccOptions.max_planes)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    import cv2

    cv2.setNumThreads(a.threads)
    torch.set_num_threads(a.threads)
    r = evaluate_floor(a.data, tuple(a.views), a.limit, ZnccOptions(max_planes=a.max_planes))
    print(json.dumps({"data": str(a.data), "limit": a.limit,
                      "results": {f"{v}_views": m for v, m in r.items()}}, indent=2))


if __name__ == "__main__":
    main()
