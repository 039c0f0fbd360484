"""Depth-map evaluation with the paper's four metrics (Section IV-B), as the reference
evaluation code computes them:

* valid pixels: ground truth > 0 and inside [depth_min, depth_max] of the reference camera;
* MAE: mean |pred - gt| over valid pixels whose error is below 100 depth intervals
  (outliers are excluded, not clipped);
* <0.6 m and <3-interval: fraction of valid pixels with |err| below 0.6 m / 3 intervals;
* completeness: fraction of valid pixels with an estimate (finite, > 0);

each per image, then averaged over images. :func:`evaluate` also reports them under
``"seen"`` with no estimate where no source sees the pixel at its estimated depth (the
network's ``"sources"`` output is 0): the rule a plane sweep's winner-take-all obeys by
construction (``bench/classical_floor.py``), so the two compare like for like. It adds
``"sigma_auc"``: how well a low DHD sigma picks the valid pixels within 0.6 m (ROC AUC per
image, averaged; 0.5 = no better than chance), since fusion and the DSM weigh points by it.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from . import logger
from .errors import SdlmvsError
from .refine import RefineOptions, refine_with_images

METRICS = ("mae", "acc_0.6m", "acc_3interval", "completeness")


def _valid(gt: np.ndarray, depth_min: float, depth_max: float) -> np.ndarray:
    """The pixels the metrics count: ground truth > 0 and inside [depth_min, depth_max]."""
    return (gt > 0) & (gt >= depth_min) & (gt <= depth_max)


def depth_metrics(pred: np.ndarray, gt: np.ndarray, depth_min: float, depth_max: float,
                  interval: float) -> dict:
    """The four metrics of one depth map. pred, gt: (H, W) metres; pred <= 0 / NaN = no estimate.

    An image without valid ground truth gives NaN metrics (skipped by :func:`average`).
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise SdlmvsError(f"prediction {pred.shape} and ground truth {gt.shape} differ in size")
    valid = _valid(gt, depth_min, depth_max)
    n = int(valid.sum())
    if n == 0:
        return {k: float("nan") for k in METRICS}
    estimated = np.isfinite(pred) & (pred > 0)
    err = np.where(estimated, np.abs(pred - gt), np.inf)[valid]
    inlier = err < 100 * interval
    return {
        "mae": float(err[inlier].mean()) if inlier.any() else float("nan"),
        "acc_0.6m": float((err < 0.6).mean()),
        "acc_3interval": float((err < 3 * interval).mean()),
        "completeness": float(estimated[valid].mean()),
    }


def ranking_auc(positive: np.ndarray, score: np.ndarray) -> float | None:
    """ROC AUC of ``score`` for the boolean labels ``positive`` (Mann-Whitney, ties averaged);
    None when either class is empty."""
    from scipy.stats import rankdata

    positive = np.asarray(positive, bool)
    n1, n0 = int(positive.sum()), int((~positive).sum())
    if n1 == 0 or n0 == 0:
        return None
    r = rankdata(score)
    return float((r[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def sigma_auc(pred: np.ndarray, sigma: np.ndarray, gt: np.ndarray, depth_min: float, depth_max: float) -> float:
    """ROC AUC of -sigma for the valid pixels (as :func:`depth_metrics`) within 0.6 m; NaN
    when all or none are."""
    valid = _valid(gt, depth_min, depth_max) & np.isfinite(pred) & (pred > 0)
    auc = ranking_auc(np.abs(pred - gt)[valid] < 0.6, -np.asarray(sigma, np.float64)[valid])
    return float("nan") if auc is None else auc


def average(rows: list[dict], keys: tuple[str, ...] = METRICS) -> dict:
    """Per-image metrics averaged over images (NaN entries ignored)."""
    out = {}
    for k in keys:
        vals = [r[k] for r in rows if np.isfinite(r[k])]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def sample_indices(n: int, limit: int) -> np.ndarray:
    """The samples an evaluation with ``limit`` > 0 uses: ``limit`` of ``n``, spread evenly
    (every bench that compares with :func:`evaluate` picks the same ones)."""
    if 0 < limit < n:
        return np.linspace(0, n - 1, limit).round().astype(int)
    return np.arange(n)


@dataclass
class EvalOptions:
    """views: 3 or 5 (reference + sources); limit: evaluate only the first N samples
    (spread evenly over the set) when > 0; device: "cpu" or "cuda" (AMP on CUDA); refine:
    score the depth after densify's photometric refinement (:mod:`sdlmvs_colmap.refine`)
    instead of the network's own; test_passes: the network's test-time flips
    (``SDLMVSConfig.test_passes``, :mod:`sdlmvs_colmap.model.tta`), test_scales: its view scales
    (``SDLMVSConfig.test_scales``); None: the weights' own."""

    views: int = 3
    weights: str | None = "default"
    limit: int = 0
    device: str = "cpu"
    threads: int | None = None
    refine: RefineOptions | None = None
    test_passes: int | None = None
    test_scales: tuple[float, ...] | None = None


def evaluate(data: str | os.PathLike, options: EvalOptions | None = None, model=None,
             data_format: str = "whu") -> dict:
    """Evaluate a network on every sample of a WHU/LuoJia root at full resolution.

    Returns {"mae", "acc_0.6m", "acc_3interval", "completeness", "sigma_auc", "n_images",
    "seconds_per_image", "seen"}, ``"seen"`` the four metrics without the depths no source
    sees (module docstring); ``model`` overrides ``options.weights``.
    """
    from tqdm import tqdm

    from .model.data import DataOptions, WhuDataset
    from .model.weights import load_model, with_config

    o = options or EvalOptions()
    if data_format not in ("whu", "luojia"):
        raise SdlmvsError(f"unknown data format {data_format!r} (use whu or luojia)")
    if o.threads:
        torch.set_num_threads(o.threads)
    device = torch.device(o.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SdlmvsError("--device cuda requested but CUDA is not available")
    model = (model or load_model(o.weights, device=device)).to(device).eval()
    overrides = {k: v for k, v in (("test_passes", o.test_passes), ("test_scales", o.test_scales)) if v is not None}
    if overrides:
        model = with_config(model, **overrides)
    dataset = WhuDataset(data, DataOptions(views=o.views))
    indices = sample_indices(len(dataset), o.limit)
    rows, seen_rows, seconds = [], [], 0.0
    for i in tqdm(indices, desc="evaluate", unit="image", dynamic_ncols=True):
        item = dataset[int(i)]
        H, W = item["depth"].shape
        if H % model.stride or W % model.stride:
            raise SdlmvsError(f"{item['name']}: image size {W}x{H} is not a multiple of {model.stride}")
        b = {k: v[None].to(device) for k, v in item.items() if torch.is_tensor(v)}
        t0 = time.perf_counter()
        with torch.inference_mode(), torch.autocast(device.type, enabled=device.type == "cuda"):
            out = model(b["images"], b["intrinsics"], b["cam_from_world"], b["depth_min"], b["depth_max"])
        depth = out["depth"][0].float().cpu().numpy()
        sigma = out["sigma"][0].float().cpu().numpy()
        if o.refine is not None:
            rgbs = (item["images"].permute(0, 2, 3, 1) * 255).round().clamp(0, 255).to(torch.uint8).numpy()
            depth, _ = refine_with_images(depth, sigma, list(rgbs),
                                          list(item["intrinsics"].double().numpy()),
                                          list(item["cam_from_world"].double().numpy()), o.refine)
        seconds += time.perf_counter() - t0
        truth = (item["depth"].numpy(), float(item["depth_min"]), float(item["depth_max"]),
                 float(item["depth_interval"]))
        rows.append({**depth_metrics(depth, *truth), "sigma_auc": sigma_auc(depth, sigma, *truth[:3])})
        seen_rows.append(depth_metrics(np.where(out["sources"][0].cpu().numpy() > 0, depth, 0), *truth))
    result = {**average(rows, METRICS + ("sigma_auc",)), "n_images": len(rows),
              "seconds_per_image": seconds / max(len(rows), 1), "seen": average(seen_rows)}
    logger.info("evaluated %d images: MAE %.3f m", len(rows), result["mae"])
    return result


def format_table(results: dict[str, dict]) -> str:
    """A plain-text table, one row per named result."""
    head = f"{'':<12}{'MAE (m)':>9}{'<0.6 m':>9}{'<3-int':>9}{'compl.':>9}{'images':>8}{'s/img':>8}"
    lines = [head]
    for name, r in results.items():
        lines.append(f"{name:<12}{r['mae']:>9.3f}{100 * r['acc_0.6m']:>8.1f}%{100 * r['acc_3interval']:>8.1f}%"
                     f"{100 * r['completeness']:>8.1f}%{r['n_images']:>8d}{r['seconds_per_image']:>8.2f}")
    return "\n".join(lines)

