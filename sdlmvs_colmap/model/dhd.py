"""Depth Hypothesis deformable Discretization (DHD), paper Section III-C.

Stage 1 samples ``[depth_min, depth_max]`` uniformly: one range per image as in the paper, or
one per pixel (densify's scene slab, ``views.py``: then the planes sweep heights). Stages 2
and 3 centre their hypotheses on the previous stage's expected depth ``D`` (upsampled x2) and
choose

* the **range**: deformable ``D +- eta * sigma`` with ``sigma = sqrt(sum_i P_i (R_i - D)^2)``,
  the standard deviation of the previous stage's depth distribution (the paper's equation
  omits the square; the true variance is used here), floored at a fraction of the depth
  range so it cannot collapse; or fixed (Cas-MVSNet: a constant fraction of the range);
* the **interval**: uniform (UD), spacing-increasing in log depth (SID, as in DORN) or the
  paper's centred linear-increasing discretisation (CLID).

All hypothesis tensors are ``(B, D, h, w)`` metres, sorted along ``D`` (near to far).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import SDLMVSConfig


def uniform_hypotheses(centre: torch.Tensor, half: torch.Tensor, planes: int) -> torch.Tensor:
    """UD: ``planes`` equally spaced depths from ``centre - half`` to ``centre + half``.

    centre, half: (B, h, w) -> (B, planes, h, w).
    """
    t = torch.linspace(-1.0, 1.0, planes, device=centre.device, dtype=centre.dtype)
    return centre[:, None] + half[:, None] * t[None, :, None, None]


def sid_hypotheses(centre: torch.Tensor, half: torch.Tensor, planes: int) -> torch.Tensor:
    """SID: log-uniform depths over ``[centre - half, centre + half]`` (spacing grows with depth).

    The lower end is kept positive. centre, half: (B, h, w) -> (B, planes, h, w).
    """
    lo = (centre - half).clamp(min=1e-3)
    hi = torch.maximum(centre + half, lo * (1 + 1e-4))
    t = torch.linspace(0.0, 1.0, planes, device=centre.device, dtype=centre.dtype)
    return torch.exp(torch.log(lo)[:, None] + torch.log(hi / lo)[:, None] * t[None, :, None, None])


def clid_hypotheses(centre: torch.Tensor, half: torch.Tensor, planes: int) -> torch.Tensor:
    """CLID: ``R = D +- half * i (i + 1) / (m (m + 1))`` for ``i = 1..m``, ``m = planes / 2``.

    Symmetric about the centre, endpoints exactly at ``+-half``, and the gap between
    neighbouring planes grows linearly away from the centre (``2 half (i + 1) / (m (m + 1))``),
    so hypotheses are dense near the previous estimate. ``planes`` must be even; no plane
    sits exactly on the centre (the paper's indices start at 1).
    centre, half: (B, h, w) -> (B, planes, h, w).
    """
    if planes % 2:
        raise ValueError(f"CLID needs an even number of planes, got {planes}")
    m = planes // 2
    i = torch.arange(1, m + 1, device=centre.device, dtype=centre.dtype)
    steps = i * (i + 1) / (m * (m + 1))
    t = torch.cat([-steps.flip(0), steps])
    return centre[:, None] + half[:, None] * t[None, :, None, None]


_INTERVALS = {"uniform": uniform_hypotheses, "sid": sid_hypotheses, "clid": clid_hypotheses}


def depth_statistics(prob: torch.Tensor, hyps: torch.Tensor):
    """Expected depth and standard deviation of a per-pixel depth distribution.

    prob, hyps: (B, D, h, w) -> depth (B, h, w), sigma (B, h, w), both metres.
    """
    depth = (prob * hyps).sum(1)
    var = (prob * (hyps - depth[:, None]) ** 2).sum(1)
    return depth, var.clamp(min=0).sqrt()


class DHD:
    """Builds the depth hypotheses of each stage from the previous stage's estimate."""

    def __init__(self, config: SDLMVSConfig):
        self.config = config

    def __call__(self, stage: int, depth_min: torch.Tensor, depth_max: torch.Tensor,
                 size: tuple[int, int], prev_depth: torch.Tensor | None = None,
                 prev_sigma: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Hypotheses (B, planes[stage], h, w) for stage 0, 1 or 2 and their centre (B, h, w).

        depth_min, depth_max: (B,) metres, or (B, H, W) per-pixel ranges at the input
        resolution (pooled to each stage's size so that a cell's range covers its pixels').
        prev_depth, prev_sigma: (B, h/2, w/2) of the previous stage (ignored for stage 0);
        they are treated as constants (no gradient).
        """
        cfg = self.config
        planes = cfg.planes[stage]
        lo, hi = range_maps(depth_min, depth_max, size)
        span = hi - lo
        if stage == 0:
            centre = (lo + hi) / 2
            return uniform_hypotheses(centre, span / 2, planes), centre
        centre = _upsample(prev_depth.detach(), size)
        centre = torch.maximum(torch.minimum(centre, hi), lo)
        if cfg.dhd_range:
            sigma = _upsample(prev_sigma.detach(), size)
            half = torch.maximum(cfg.eta * sigma, span * cfg.range_floor[stage - 1])
        else:
            half = span * cfg.fixed_range[stage - 1]
        hyps = _INTERVALS[cfg.interval](centre, half, planes)
        # keep every hypothesis in front of the camera (projection divides by depth)
        return hyps.clamp(min=1e-3), centre


def range_maps(depth_min: torch.Tensor, depth_max: torch.Tensor, size: tuple[int, int]):
    """Depth range (lo, hi), each (B, h, w), of a stage of size ``size`` from (B,) ranges or
    (B, H, W) per-pixel ones (H, W multiples of h, w): min- and max-pooled over each cell."""
    h, w = size
    if depth_min.dim() == 1:
        return depth_min[:, None, None].expand(-1, h, w), depth_max[:, None, None].expand(-1, h, w)
    k = (depth_min.shape[1] // h, depth_min.shape[2] // w)
    return -F.max_pool2d(-depth_min[:, None], k)[:, 0], F.max_pool2d(depth_max[:, None], k)[:, 0]


def _upsample(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x[:, None], size=size, mode="bilinear", align_corners=False)[:, 0]
