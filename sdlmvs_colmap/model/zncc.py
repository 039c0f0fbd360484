"""A classical matching score at the cascade's own hypotheses: window ZNCC of grey levels.

Not in the paper. The network is metres wrong on textures it never saw, where a plain ZNCC
plane sweep often is not, and the sweep fails where the texture is flat, where the network
guesses well from context (issue 12). :func:`zncc_volume` scores every reference pixel at
each of its per-pixel depth hypotheses, so a stage can add it to its regularised cost before
the softmax (``SDLMVSConfig.zncc_weight``): a sharp peak where the window is textured, a flat
offset where it is not. ZNCC is invariant to each window's gain and offset, the photometric
change (exposure, white balance, shading) a learned feature can trip on.

Conventions as :mod:`~sdlmvs_colmap.model.warping` (pixel-centre K, OpenCV axes, depth =
camera z).
"""
from __future__ import annotations

import functools

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .warping import pixel_grid, project_rays, rays, sample

# ITU-R BT.601 luma, the grey the classical floor (bench/classical_floor.py) matches on
GREY = (0.299, 0.587, 0.114)
# warped pixels per chunk of planes in zncc_volume
_CHUNK_PIXELS = 1 << 20


def grey_levels(images: torch.Tensor) -> torch.Tensor:
    """(B, N, 3, H, W) RGB in [0, 1] -> (B, N, H, W) float32 grey, centred on 0 (smaller sums,
    less float32 cancellation in the window variances)."""
    w = torch.tensor(GREY, dtype=torch.float32, device=images.device).view(1, 1, 3, 1, 1)
    return (images.float() * w).sum(2) - 0.5


def box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    """Window means of (M, H, W), the same size (the border averages what lies inside).
    Separable: a clipped window is still a rectangle, so row means of column means are exact.
    On a CPU, OpenCV's box sums over zero padding divided by the inside count: about 10x
    faster than torch's average pooling, which was most of the prior's time."""
    if x.device.type == "cpu":
        a = x.detach().float().contiguous().numpy()
        out = np.empty_like(a)
        k = np.ones(window, np.float32)
        for i in range(len(a)):
            cv2.sepFilter2D(a[i], -1, k, k, dst=out[i], borderType=cv2.BORDER_CONSTANT)
        return torch.from_numpy(out).mul_(_inverse_inside_count(*a.shape[1:], window))
    return _box_mean_pool(x, window)


def _box_mean_pool(x: torch.Tensor, window: int) -> torch.Tensor:
    """:func:`box_mean` by torch's average pooling (any device)."""
    r = window // 2
    x = F.avg_pool2d(x[:, None], (1, window), 1, (0, r), count_include_pad=False)
    return F.avg_pool2d(x, (window, 1), 1, (r, 0), count_include_pad=False)[:, 0]


@functools.lru_cache(maxsize=8)
def _inverse_inside_count(h: int, w: int, window: int) -> torch.Tensor:
    """(h, w) float32: 1 / how many pixels of each window lie inside an h x w map. Cached: the
    prior asks for the same map three times per source and chunk of planes (read-only)."""
    r = window // 2
    rows = (torch.arange(h).clamp(max=r) + (h - 1 - torch.arange(h)).clamp(max=r) + 1).float()
    cols = (torch.arange(w).clamp(max=r) + (w - 1 - torch.arange(w)).clamp(max=r) + 1).float()
    return (rows[:, None] * cols[None, :]).reciprocal_()


def reference_stats(ref: torch.Tensor, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Window means and variances (B, H, W) of the reference grey, the ZNCC's fixed half."""
    mu = box_mean(ref, window)
    return mu, (box_mean(ref * ref, window) - mu * mu).clamp_min(0)


def zncc_volume(ref: torch.Tensor, sources: list[torch.Tensor], Hs: list[torch.Tensor],
                hyps: torch.Tensor, window: int = 7, eps: float = 1e-2) -> torch.Tensor:
    """Mean ZNCC over the sources of each reference pixel at each of its hypotheses.

    ref: (B, H, W) grey (:func:`grey_levels`) of the reference rows scored; sources: per
    source (B, Hs, Ws) grey; Hs: per source (B, 4, 4) :func:`~.warping.ref_to_src` at the
    grey images' resolution (row-shifted like the reference crop); hyps: (B, D, h, w) depths
    with ``H = f h`` and ``W = f w`` for an integer f >= 1. Each hypothesis is a fronto-
    parallel plane over the f x f pixels of its cell; the score of a cell is the mean of
    theirs. A source counts where the warp lands inside it; where none does the score is 0.
    eps: floor of the ZNCC denominator's standard deviations (grey levels in [-0.5, 0.5]):
    flat windows score near 0, not noise. Returns (B, D, h, w) float32 in [-1, 1].
    On a CPU one compiled pass (:mod:`.zncc_cpu`; the prior about 4x cheaper), elsewhere torch.
    """
    B, H, W = ref.shape
    D, h, w = hyps.shape[-3:]
    f = H // h
    if f < 1 or (H, W) != (f * h, f * w):
        raise ValueError(f"grey size {(H, W)} is not an integer multiple of the hypotheses' {(h, w)}")
    mu, var = reference_stats(ref, window)
    if ref.device.type == "cpu" and len({tuple(s.shape) for s in sources}) == 1:
        from .zncc_cpu import zncc_volume_cpu  # numba: compiled once, cached on disk
        return zncc_volume_cpu(ref, mu, var, _inverse_inside_count(H, W, window), sources, Hs,
                               hyps, window, eps)
    return _zncc_volume_torch(ref, mu[:, None], var[:, None], sources, Hs, hyps, window, eps)


def _zncc_volume_torch(ref, mu_r, var_r, sources, Hs, hyps, window, eps):
    """:func:`zncc_volume` in torch (any device); mu_r, var_r: (B, 1, H, W) the reference's
    window means and variances."""
    B, H, W = ref.shape
    D, h, w = hyps.shape[-3:]
    f = H // h
    u, v = pixel_grid(H, W, ref.device)
    src_rays = [rays(H_src, u[:, None], v[:, None]) for H_src in Hs]  # (B, 1, H, W) each, reused per chunk
    out = torch.empty(B, D, h, w, device=ref.device)
    # a few planes at a time: the full-resolution warps and window sums stay in cache (1.4x
    # faster than all planes at once on a 2-core EPYC, and no (B, D, H, W) buffers)
    step = max(1, _CHUNK_PIXELS // (B * H * W))
    for d0 in range(0, D, step):
        planes = hyps[:, d0:d0 + step].float()
        if f > 1:
            planes = planes.repeat_interleave(f, -2).repeat_interleave(f, -1)
        total = torch.zeros_like(planes)
        count = torch.zeros_like(planes)
        for grey, H_src, r_src in zip(sources, Hs, src_rays):
            x, y = project_rays(H_src, r_src, planes)
            src = sample(grey[:, None], x, y)[:, 0]  # (B, n, H, W), 0 outside
            inside = (x >= 0) & (x <= grey.shape[-1] - 1) & (y >= 0) & (y <= grey.shape[-2] - 1)
            s = src.flatten(0, 1)
            mu_s = box_mean(s, window).view_as(src)
            var_s = (box_mean(s * s, window).view_as(src) - mu_s * mu_s).clamp_min(0)
            cross = box_mean((src * ref[:, None]).flatten(0, 1), window).view_as(src)  # no n copies of ref
            score = (cross - mu_r * mu_s) / torch.sqrt((var_r + eps ** 2) * (var_s + eps ** 2))
            total += torch.where(inside, score, 0)
            count += inside
        mean = torch.where(count > 0, total / count.clamp_min(1), 0)
        out[:, d0:d0 + planes.shape[1]] = F.avg_pool2d(mean, f) if f > 1 else mean
    return out
