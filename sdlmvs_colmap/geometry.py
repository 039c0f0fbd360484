"""Camera conventions and small numpy geometry helpers shared by every stage.

Conventions (see the package docstring):

* ``K`` in the pixel-centre convention: pixel (col, row) has its centre at (col, row).
* COLMAP's ``K``: pixel (col, row) has its centre at (col + 0.5, row + 0.5).
* ``cam_from_world``: 4x4, OpenCV axes (x right, y down, z forward), depth = z.
"""
from __future__ import annotations

import numpy as np


def colmap_to_centre_K(K: np.ndarray) -> np.ndarray:
    """COLMAP (corner-origin) intrinsics -> pixel-centre intrinsics: cx - 0.5, cy - 0.5."""
    K = np.array(K, dtype=np.float64, copy=True)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def centre_to_colmap_K(K: np.ndarray) -> np.ndarray:
    """Pixel-centre intrinsics -> COLMAP (corner-origin) intrinsics: cx + 0.5, cy + 0.5."""
    K = np.array(K, dtype=np.float64, copy=True)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


def scale_centre_K(K: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy), in the pixel-centre convention.

    Resizing maps pixel edges to edges, so a centre-convention coordinate u becomes
    (u + 0.5) * s - 0.5; the focal length scales by s.
    """
    sy = sx if sy is None else sy
    K = np.array(K, dtype=np.float64, copy=True)
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def rotate_180(K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int):
    """Camera of an image turned by 180 degrees (``img[::-1, ::-1]``): pixel-centre (u, v)
    -> (W - 1 - u, H - 1 - v). The camera turns about its optical axis: x and y flip.
    Returns (K', cam_from_world')."""
    K = np.array(K, dtype=np.float64)
    K2 = K.copy()
    K2[0, 2] = width - 1 - K[0, 2]
    K2[1, 2] = height - 1 - K[1, 2]
    T2 = np.diag([-1.0, -1.0, 1.0, 1.0]) @ np.asarray(cam_from_world, dtype=np.float64)
    return K2, T2


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4, dtype=T.dtype)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def camera_centre(cam_from_world: np.ndarray) -> np.ndarray:
    """World position of the camera centre."""
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return -R.T @ t


def backproject(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """World points (H, W, 3) of a depth map (H, W); pixel-centre ``K``; depth <= 0 gives NaN."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    Kinv = np.linalg.inv(K)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ Kinv.T
    pts_cam = rays * depth[..., None]
    world_from_cam = invert_rigid(cam_from_world)
    pts = pts_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    pts[depth <= 0] = np.nan
    return pts


def project(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray):
    """Project world points (..., 3): returns pixel-centre (u, v) arrays and depth z."""
    pc = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (K[0, 0] * pc[..., 0] + K[0, 1] * pc[..., 1]) / z + K[0, 2]
        v = K[1, 1] * pc[..., 1] / z + K[1, 2]
    return u, v, z


def slab_depth_range(K: np.ndarray, cam_from_world: np.ndarray, slab: tuple | None, size: tuple[int, int],
                     depth_range: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel z-depth range (near, far), each (h, w) float32, of the scene slab.

    slab: ``(n_x, n_y, n_z, h_min, h_max)``, the scene lies where ``h_min <= n . X <= h_max``
    (unit ``n``, world frame), or None (every pixel gets ``depth_range``); size: (w, h) of
    the map ``K`` (pixel-centre) belongs to;
    depth_range: (min, max) z of the whole image. Each pixel's ray enters and leaves the slab
    at two depths; the range is that interval clipped to ``depth_range``. Rays that miss the
    slab within ``depth_range`` (above the horizon, or parallel to it) keep ``depth_range``, so
    the slab only ever narrows it.
    """
    w, h = size
    dmin, dmax = depth_range
    if slab is None:
        return np.full((h, w), dmin, np.float32), np.full((h, w), dmax, np.float32)
    n = np.asarray(slab[:3], dtype=np.float64)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ cam_from_world[:3, :3]  # per unit z
    denom = rays @ n
    c = float(n @ camera_centre(cam_from_world))
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (slab[3] - c) / denom, (slab[4] - c) / denom
    near = np.maximum(np.minimum(t0, t1), dmin)
    far = np.minimum(np.maximum(t0, t1), dmax)
    ok = np.isfinite(near) & np.isfinite(far) & (np.abs(denom) > 1e-9) & (far > near * (1 + 1e-3))
    return (np.where(ok, near, dmin).astype(np.float32), np.where(ok, far, dmax).astype(np.float32))
