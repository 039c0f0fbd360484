"""Test-time flips: the same views seen turned or mirrored, the depths kept where DHD's sigma is lowest.

Not in the paper. The CNN features are neither mirror- nor rotation-equivariant, so a view
set mirrored (or turned by 180 degrees) is a second, different opinion of the same depths.
Each pass flips every view's image and camera alike; the depth map is flipped back, and
each pixel takes the pass whose sigma (the spread of its last stage's depth distribution) is
lowest. Held-out family-B crops, 3 views, session 29's weights: MAE 1.231 m in one pass,
1.155 m in two, 1.122 m in four (``bench/zncc_prior.py --passes 1 2 4``). On a flight's DSM
two passes lose: fewer gross errors, but fewer depths within 0.1 m (docs/MODEL_CARD.md,
"Session 31").

Conventions as :class:`~sdlmvs_colmap.model.network.SDLMVS`: pixel-centre intrinsics,
OpenCV camera axes, world -> camera transforms.
"""
from __future__ import annotations

import torch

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


def lowest_sigma(passes: list[dict]) -> dict:
    """Per pixel, the maps of the pass with the lowest sigma (ties: the earliest pass)."""
    best = dict(passes[0])
    for out in passes[1:]:
        pick = out["sigma"] < best["sigma"]
        for k in ("depth", "confidence", "sigma", "sources"):
            best[k] = torch.where(pick, out[k], best[k])
    return best
