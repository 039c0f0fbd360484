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

import torch
import torch.nn.functional as F

from .warping import pixel_grid, project, sample

# ITU-R BT.601 luma, the grey the classical floor (bench/classical_floor.py) matches on
GREY = (0.299, 0.587, 0.114)


def grey_levels(images: torch.Tensor) -> torch.Tensor:
    """(B, N, 3, H, W) RGB in [0, 1] -> (B, N, H, W) float32 grey, centred on 0 (smaller sums,
    less float32 cancellation in the window variances)."""
    w = torch.tensor(GREY, dtype=torch.float32, device=images.device).view(1, 1, 3, 1, 1)
    return (images.float() * w).sum(2) - 0.5


def box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    """Window means of (M, H, W), the same size (the border averages what lies inside).
    Separable: a clipped window is still a rectangle, so row means of column means are exact."""
    r = window // 2
    x = F.avg_pool2d(x[:, None], (1, window), 1, (0, r), count_include_pad=False)
    return F.avg_pool2d(x, (window, 1), 1, (r, 0), count_include_pad=False)[:, 0]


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
    """
    B, H, W = ref.shape
    f = H // hyps.shape[-2]
    if f < 1 or (H, W) != (f * hyps.shape[-2], f * hyps.shape[-1]):
        raise ValueError(f"grey size {(H, W)} is not an integer multiple of the hypotheses' {tuple(hyps.shape[-2:])}")
    planes = F.interpolate(hyps.float(), scale_factor=f, mode="nearest") if f > 1 else hyps.float()
    mu = box_mean(ref, window)
    mu_r = mu[:, None]
    var_r = (box_mean(ref * ref, window) - mu * mu).clamp_min(0)[:, None]
    total = torch.zeros_like(planes)
    count = torch.zeros_like(planes)
    u, v = pixel_grid(H, W, ref.device)
    for grey, H_src in zip(sources, Hs):
        x, y = project(H_src, u[:, None], v[:, None], planes)
        src = sample(grey[:, None], x, y)[:, 0]  # (B, D, H, W), 0 outside
        inside = (x >= 0) & (x <= grey.shape[-1] - 1) & (y >= 0) & (y <= grey.shape[-2] - 1)
        s = src.flatten(0, 1)
        mu_s = box_mean(s, window).view_as(src)
        var_s = (box_mean(s * s, window).view_as(src) - mu_s * mu_s).clamp_min(0)
        cross = box_mean((src * ref[:, None]).flatten(0, 1), window).view_as(src)  # no D copies of ref
        score = (cross - mu_r * mu_s) / torch.sqrt((var_r + eps ** 2) * (var_s + eps ** 2))
        total += torch.where(inside, score, 0)
        count += inside
    mean = torch.where(count > 0, total / count.clamp_min(1), 0)
    return F.avg_pool2d(mean, f) if f > 1 else mean
