"""Test-time flips and scales: the same views seen turned, mirrored or resized, the depths kept
where DHD's sigma is lowest.

Not in the paper. The CNN features are neither mirror- nor rotation-equivariant, so a view
set mirrored (or turned by 180 degrees) is a second, different opinion of the same depths;
the same views resized are another (a wider context per feature at a smaller size, finer
texture at a larger one). Each pass flips or resizes every view's image and camera alike; the
depth map is brought back to the views as given, and each pixel takes the pass whose sigma
(the spread of its last stage's depth distribution, in metres at any scale) is lowest.
Held-out family-B crops, 3 views, session 29's weights: MAE 1.231 m in one pass, 1.155 m in
two flips, 1.122 m in four (``bench/zncc_prior.py --passes 1 2 4``). On a flight's DSM two
flips lose: fewer gross errors, but fewer depths within 0.1 m (docs/MODEL_CARD.md, "Session
31"). Scales 1, 0.75 and 1.5 with session 34's weights: 1.221 -> 1.131 m at 3 views and 1.118
-> 1.002 m at 5 (``bench/zncc_prior.py --scales``; "Session 35").

Conventions as :class:`~sdlmvs_colmap.model.network.SDLMVS`: pixel-centre intrinsics,
OpenCV camera axes, world -> camera transforms.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .warping import scale_intrinsics

# (flip x, flip y) per pass: as shot, mirrored left-right (a mirror world: cam_from_world
# gains a reflection, which the plane-sweep homographies take as they are), turned by 180
# degrees about the optical axis, mirrored up-down. The left-right mirror comes first since it
# keeps an oblique photo's far field at the top, where training put it.
FLIPS = ((False, False), (True, False), (True, True), (False, True))


def _dims(flip_x: bool, flip_y: bool) -> list[int]:
    return [d for d, f in ((-1, flip_x), (-2, flip_y)) if f]


def flip_views(images: torch.Tensor, intrinsics: torch.Tensor, cam_from_world: torch.Tensor,
               depth_min: torch.Tensor, depth_max: torch.Tensor, flip_x: bool, flip_y: bool):
    """Every view's image and camera flipped: pixel-centre (u, v) -> (W - 1 - u, v) with
    ``flip_x``, (u, H - 1 - v) with ``flip_y``, depths unchanged.

    images (B, N, 3, H, W); intrinsics (B, N, 3, 3); cam_from_world (B, N, 4, 4); depth_min
    and depth_max (B,) or (B, H, W) (per-pixel maps flip with the reference). Returns the
    five, flipped; the camera's x (y) axis flips with the image's.
    """
    dims = _dims(flip_x, flip_y)
    if not dims:
        return images, intrinsics, cam_from_world, depth_min, depth_max
    H, W = images.shape[-2:]
    K = intrinsics.clone()
    sign = torch.ones(4, dtype=cam_from_world.dtype, device=cam_from_world.device)
    if flip_x:
        K[..., 0, 2] = W - 1 - intrinsics[..., 0, 2]
        sign[0] = -1
    if flip_y:
        K[..., 1, 2] = H - 1 - intrinsics[..., 1, 2]
        sign[1] = -1
    T = sign[:, None] * cam_from_world  # diag(sign) @ T
    if depth_min.dim() == 3:
        depth_min, depth_max = depth_min.flip(dims), depth_max.flip(dims)
    return images.flip(dims), K, T, depth_min, depth_max


def unflip_maps(out: dict, flip_x: bool, flip_y: bool) -> dict:
    """A pass's full-resolution maps ("depth", "confidence", "sigma", "sources"; (B, H, W))
    flipped back to the views as shot ("stages" is left out: its maps are the pass's own)."""
    dims = _dims(flip_x, flip_y)
    return {k: out[k].flip(dims) if dims else out[k] for k in ("depth", "confidence", "sigma", "sources")}


def scaled_size(H: int, W: int, scale: float, stride: int) -> tuple[int, int]:
    """(h, w) of an (H, W) view resized by ``scale``, each side rounded to a multiple of
    ``stride`` (at least one stride)."""
    return (max(stride, round(H * scale / stride) * stride), max(stride, round(W * scale / stride) * stride))


def scale_views(images: torch.Tensor, intrinsics: torch.Tensor, depth_min: torch.Tensor,
                depth_max: torch.Tensor, size: tuple[int, int]):
    """Every view resized to ``size`` = (h, w): the images area-weighted (bilinear with
    antialiasing), the intrinsics by w / W and h / H, per-pixel depth ranges (B, H, W) by
    nearest neighbour; cameras' poses and scalar ranges are unchanged.

    images (B, N, 3, H, W); intrinsics (B, N, 3, 3). Returns (images, intrinsics, depth_min,
    depth_max) at the new size.
    """
    H, W = images.shape[-2:]
    h, w = size
    if (h, w) == (H, W):
        return images, intrinsics, depth_min, depth_max
    B, N = images.shape[:2]
    images = F.interpolate(images.flatten(0, 1), size=size, mode="bilinear", align_corners=False,
                           antialias=True).unflatten(0, (B, N))
    K = scale_intrinsics(intrinsics, w / W, h / H)
    if depth_min.dim() == 3:
        depth_min, depth_max = (F.interpolate(d[:, None], size=size, mode="nearest")[:, 0] for d in (depth_min, depth_max))
    return images, K, depth_min, depth_max


def unscale_maps(out: dict, size: tuple[int, int]) -> dict:
    """A pass's maps ("depth", "confidence", "sigma", "sources"; (B, h, w)) brought to the
    views' own ``size`` = (H, W) by nearest neighbour, so every value is one the pass made."""
    maps = {k: out[k] for k in ("depth", "confidence", "sigma", "sources")}
    if tuple(out["depth"].shape[-2:]) == tuple(size):
        return maps
    return {k: F.interpolate(v[:, None].to(out["depth"].dtype), size=size, mode="nearest")[:, 0].to(v.dtype)
            for k, v in maps.items()}


def lowest_sigma(passes: list[dict]) -> dict:
    """Per pixel, the maps of the pass with the lowest sigma (ties: the earliest pass)."""
    best = dict(passes[0])
    for out in passes[1:]:
        pick = out["sigma"] < best["sigma"]
        for k in ("depth", "confidence", "sigma", "sources"):
            best[k] = torch.where(pick, out[k], best[k])
    return best
