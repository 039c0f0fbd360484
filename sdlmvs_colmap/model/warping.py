"""Plane-sweep geometry: the reference-to-source transform and bilinear feature sampling.

Conventions: pixel-centre intrinsics (integer index = pixel centre), OpenCV camera axes,
``cam_from_world`` 4x4 world->camera, depth = camera z in metres.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def intrinsics_4x4(K: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 4, 4) with K in the top-left block."""
    out = torch.zeros(*K.shape[:-2], 4, 4, dtype=K.dtype, device=K.device)
    out[..., :3, :3] = K
    out[..., 3, 3] = 1
    return out


def ref_to_src(K_ref: torch.Tensor, T_ref: torch.Tensor, K_src: torch.Tensor,
               T_src: torch.Tensor) -> torch.Tensor:
    """The paper's ``H_i = K_i T_i T_1^-1 K_1^-1`` (4x4), mapping ``(u d, v d, d, 1)`` of the
    reference to ``(x z, y z, z, 1)`` of the source. Inputs (B, 3, 3) / (B, 4, 4) -> (B, 4, 4)."""
    K1 = intrinsics_4x4(K_ref.double())
    Ki = intrinsics_4x4(K_src.double())
    H = Ki @ T_src.double() @ torch.linalg.inv(T_ref.double()) @ torch.linalg.inv(K1)
    return H.float()


def project(H: torch.Tensor, u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor):
    """Source pixel coordinates of reference points ``(u, v, depth)``.

    H: (B, 4, 4). u, v, depth: tensors broadcastable to (B, ...). Returns (x, y) of that
    shape; points behind or on the source camera get coordinates far outside the image.
    """
    n = max(u.dim(), v.dim(), depth.dim())  # u and v broadcast against depth from the right
    u, v = (t.reshape(*([1] * (n - t.dim())), *t.shape) for t in (u, v))
    return project_rays(H, rays(H, u, v), depth)


def rays(H: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> list[torch.Tensor]:
    """The per-pixel part of :func:`project`: the rows of ``H[:3, :3] (u, v, 1)``, each of u
    and v's broadcast shape (B, ...); u and v carry the batch dim first (e.g. (1, 1, 1, w))."""
    B = H.shape[0]
    Hb = H.view(B, 4, 4, *([1] * (max(u.dim(), v.dim()) - 1)))
    return [Hb[:, j, 0] * u + Hb[:, j, 1] * v + Hb[:, j, 2] for j in range(3)]


def project_rays(H: torch.Tensor, r: list[torch.Tensor], depth: torch.Tensor):
    """:func:`project` from the :func:`rays` ``r`` of the same H: reuse them across chunks
    of planes. depth broadcastable with them to (B, ...)."""
    B = H.shape[0]
    t = H[:, :3, 3].reshape(B, 3, *([1] * (max(r[0].dim(), depth.dim()) - 1)))
    # H (u d, v d, d, 1) = d * H[:3, :3] (u, v, 1) + H[:3, 3]: the ray is per pixel, only the
    # last multiply-add is per plane (3 full-size ops instead of 12)
    x, y, z = (torch.addcmul(t[:, j], r[j], depth) for j in range(3))
    valid = z > 1e-6
    z = torch.where(valid, z, torch.ones_like(z))
    far = torch.tensor(-1e4, dtype=z.dtype, device=z.device)
    return torch.where(valid, x / z, far), torch.where(valid, y / z, far)


def sample(feat: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``feat`` (B, C, h, w) at pixel-centre coordinates x, y (B, *S).

    Returns (B, C, *S); samples outside the image are zero.
    """
    B, C, h, w = feat.shape
    S = x.shape[1:]
    # float32 features and grid even under AMP: fp16 coordinates are off by up to 0.25 px at 768 px
    grid = torch.stack([x.reshape(B, 1, -1), y.reshape(B, 1, -1)], -1).float()  # (B, 1, n, 2)
    scale = torch.tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)], device=grid.device)
    grid = grid.mul_(scale).sub_(1)  # pixel centres -> [-1, 1] with align_corners=True
    out = F.grid_sample(feat.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.reshape(B, C, *S)


def pixel_grid(h: int, w: int, device, dtype=torch.float32):
    """Pixel-centre coordinates u (1, 1, w) and v (1, h, 1) of an h x w map."""
    u = torch.arange(w, device=device, dtype=dtype).view(1, 1, w)
    v = torch.arange(h, device=device, dtype=dtype).view(1, h, 1)
    return u, v


def scale_intrinsics(K: torch.Tensor, s: float, s_y: float | None = None) -> torch.Tensor:
    """Pixel-centre K (..., 3, 3) of an image resized by ``s`` (``s_y`` down the rows, if
    other): ``c' = (c + 0.5) s - 0.5``."""
    s_y = s if s_y is None else s_y
    K = K.clone()
    K[..., 0, :] *= s
    K[..., 1, :] *= s_y
    K[..., 0, 2] += 0.5 * s - 0.5
    K[..., 1, 2] += 0.5 * s_y - 0.5
    return K


def sources_seeing(Hs: list[torch.Tensor], depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """How many sources see each reference pixel at its depth: the point lands inside the
    source's ``size`` = (h, w) frame (no occlusion test, as the cost volume's visibility).

    Hs: per source (B, 4, 4) from :func:`ref_to_src` at the depth map's resolution;
    depth: (B, h', w'). Returns (B, h', w') int64.
    """
    h, w = size
    u, v = pixel_grid(*depth.shape[-2:], depth.device)
    count = torch.zeros(depth.shape, dtype=torch.int64, device=depth.device)
    for H in Hs:
        x, y = project(H, u, v, depth.float())
        count += (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    return count


def homography_warp(src_feat: torch.Tensor, H: torch.Tensor, hyps: torch.Tensor) -> torch.Tensor:
    """Plain plane-sweep warping: source features at every reference pixel and depth plane.

    src_feat: (B, C, h, w); H: (B, 4, 4) from :func:`ref_to_src`; hyps: (B, D, h, w).
    Returns (B, C, D, h, w).
    """
    u, v = pixel_grid(*hyps.shape[-2:], hyps.device)
    return warp_points(src_feat, H, u, v, hyps)


def warp_points(feat: torch.Tensor, H: torch.Tensor, u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor,
                off: torch.Tensor | None = None, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Source features at reference points ``(u, v, depth)``, each sampled at P 2D offsets in
    the source and mixed with per-pixel weights: ``sum_p weights_p sample(feat, project(H, u,
    v, depth) + off_p)`` (PSS's ``Y_i``; without ``off``, plain warping).

    feat: (B, C, hs, ws); H: (B, 4, 4); u, v: reference pixel coordinates broadcastable to
    (B, h, w) (e.g. :func:`pixel_grid`'s); depth: (B, D, h, w); off: (B, P, 2, h, w) source
    pixels; weights: (B, P, h, w). Returns (B, C, D, h, w) float32, zero outside the source.
    Without autograd on a CPU, one compiled pass (:mod:`.warping_cpu`).
    """
    if feat.device.type == "cpu" and not torch.is_grad_enabled():
        from .warping_cpu import warp_points_cpu  # numba compiles on first use

        return warp_points_cpu(feat, H, u, v, depth, off, weights)
    x, y = project(H, u[:, None], v[:, None], depth.float())
    if off is None:
        return sample(feat, x, y)
    # one 2D point at a time: their stack would be the largest tensor here
    vol = None
    for p in range(off.shape[1]):
        s = sample(feat, x + off[:, p, 0, None], y + off[:, p, 1, None]) * weights[:, p, None, None]
        vol = s if vol is None else vol + s
    return vol
