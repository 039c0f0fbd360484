"""WHU-format crops: how many sources see each pixel at its true depth, and the network's
accuracy by that count.

    nice -n 5 .venv/bin/python bench/whu_visibility.py [--data data/whu_test_b] [--views 3]
        [--limit 16] [--weights default] [--threads 2]

The same samples ``sdlmvs evaluate`` / ``bench/ablation.py`` pick (``--limit`` spread over the
set). For every valid pixel (the paper's rule: ground truth inside the camera file's range) the
sources whose frame its true surface point lands in (``model/warping.sources_seeing``; no
occlusion test), and the network's error there. Prints JSON: per count of sources, the fraction
of pixels, within 0.6 m, median error, and the share of the MAE (errors over 100 intervals left
out, as the metric does) those pixels carry; then all pixels' within 0.6 m, and its ceiling
were every pixel that some source frame holds within 0.6 m (no matching can do better there,
though an occluded pixel can still count as held, so the true ceiling is lower).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/whu_test_b"))
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--limit", type=int, default=16)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()

    import torch

    from sdlmvs_colmap.evaluate import sample_indices
    from sdlmvs_colmap.model import load_model
    from sdlmvs_colmap.model.data import DataOptions, WhuDataset
    from sdlmvs_colmap.model.warping import ref_to_src, sources_seeing

    torch.set_num_threads(a.threads)
    model = load_model(a.weights).eval()
    dataset = WhuDataset(a.data, DataOptions(views=a.views))
    indices = sample_indices(len(dataset), a.limit)
    counts, errors, inlier_sums = [], [], []
    for i in indices:
        item = dataset[int(i)]
        b = {k: v[None] for k, v in item.items() if torch.is_tensor(v)}
        with torch.inference_mode():
            depth = model(b["images"], b["intrinsics"], b["cam_from_world"], b["depth_min"], b["depth_max"])["depth"][0]
        gt = item["depth"]
        K, T = item["intrinsics"], item["cam_from_world"]
        Hs = [ref_to_src(K[:1], T[:1], K[s:s + 1], T[s:s + 1]) for s in range(1, K.shape[0])]
        seen = sources_seeing(Hs, gt[None], tuple(gt.shape))[0]
        valid = (gt > 0) & (gt >= item["depth_min"]) & (gt <= item["depth_max"])
        err = (depth - gt).abs()[valid].numpy()
        n = seen[valid].numpy()
        inlier = err < 100 * float(item["depth_interval"])
        counts.append(n)
        errors.append(err)
        # the image's MAE is the mean over its inliers: each pixel's share of it
        inlier_sums.append(np.where(inlier, err, 0.0) / max(int(inlier.sum()), 1))
    n, err, share = (np.concatenate(x) for x in (counts, errors, inlier_sums))
    rows = {}
    for k in range(a.views):
        s = n == k
        if s.any():
            rows[str(k)] = {"fraction": float(s.mean()), "within_0.6m": float((err[s] < 0.6).mean()),
                            "median_error_m": float(np.median(err[s])),
                            "share_of_mae": float(share[s].sum() / share.sum())}
    unseen_right = (n == 0) & (err < 0.6)
    print(json.dumps({"data": str(a.data), "views": a.views, "limit": a.limit, "weights": a.weights,
                      "by_sources_seeing": rows, "within_0.6m": float((err < 0.6).mean()),
                      "within_0.6m_ceiling": float(((n > 0) | unseen_right).mean())}, indent=1))


if __name__ == "__main__":
    main()
