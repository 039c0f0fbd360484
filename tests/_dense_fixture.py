"""A tiny dense workspace with exact depth maps of an analytic scene, for fuse/mesh/dsm tests.

Scene (local metres, z up): the ground plane z = 0 with a checker texture and one box
building ``BOX`` = (x0, y0, x1, y1, height). Cameras look straight down from ``ALTITUDE``.
Depth maps are ray-cast exactly, so every consistency check should pass on them.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from sdlmvs_colmap.geometry import centre_to_colmap_K, scale_centre_K
from sdlmvs_colmap.io.colmap_bin import write_array

BOX = (-8.0, -6.0, 8.0, 6.0, 10.0)
ALTITUDE = 60.0
EPSG = 32633
OFFSET = (500000, 5000000, 100)


def gt_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Surface height (local z) of the scene at (x, y)."""
    x0, y0, x1, y1, h = BOX
    return np.where((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1), h, 0.0)


def nadir_pose(cx: float, cy: float, alt: float = ALTITUDE) -> np.ndarray:
    """cam_from_world of a camera at (cx, cy, alt) looking down, image top = north."""
    R = np.diag([1.0, -1.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.array([cx, cy, alt])
    return T


def raycast(K: np.ndarray, cam_from_world: np.ndarray, w: int, h: int):
    """Exact z-depth (h, w), world points (h, w, 3) and world normals (h, w, 3) of the scene."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    C = -R.T @ t
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R  # world rays, camera z = 1
    best = np.full((h, w), np.inf)
    normal = np.zeros((h, w, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = -C[2] / d[..., 2]
        hit = t_ground > 0
        best[hit] = t_ground[hit]
        normal[hit] = (0, 0, 1)
        x0, y0, x1, y1, hb = BOX
        lo, hi = np.array([x0, y0, 0.0]), np.array([x1, y1, hb])
        ta, tb = (lo - C) / d, (hi - C) / d
        tnear = np.minimum(ta, tb).max(-1)
        tfar = np.maximum(ta, tb).min(-1)
        box_hit = (tnear <= tfar) & (tnear > 0) & (tnear < best)
        axis = np.minimum(ta, tb).argmax(-1)
    best[box_hit] = tnear[box_hit]
    n_box = np.zeros((h, w, 3))
    np.put_along_axis(n_box, axis[..., None], -np.sign(np.take_along_axis(d, axis[..., None], -1)), -1)
    normal[box_hit] = n_box[box_hit]
    valid = np.isfinite(best)
    depth = np.where(valid, best, 0.0)  # the ray's camera z is 1 per unit t
    pts = C + d * depth[..., None]
    return depth.astype(np.float32), pts, normal


def texture(pts: np.ndarray) -> np.ndarray:
    """uint8 RGB colour of world points (..., 3): checker ground, red roof, grey walls."""
    checker = ((np.floor(pts[..., 0] / 2) + np.floor(pts[..., 1] / 2)) % 2).astype(np.float64)
    rgb = np.stack([60 + 120 * checker, 140 + 60 * checker, 60 + 0 * checker], -1)
    roof = pts[..., 2] > BOX[4] - 1e-6
    wall = (pts[..., 2] > 1e-6) & ~roof
    rgb[roof] = (200, 40, 40)
    rgb[wall] = (150, 150, 150)
    return rgb.astype(np.uint8)


def write_dense_workspace(root: Path, width: int = 160, height: int = 120, focal: float = 120.0,
                          depth_scale: float = 1.0, centres=None, noise: float = 0.0,
                          sigma: float = 0.05, crs: str | None = f"EPSG:{EPSG}", seed: int = 0,
                          hole: tuple[float, float, float] | None = None) -> Path:
    """Write ``root/dense/...`` and ``root/georef.json``; return ``root``.

    ``depth_scale`` < 1 writes maps smaller than the images (COLMAP's max_image_size case).
    ``noise``: std (metres) of Gaussian noise added to the depth maps.
    ``hole``: (x, y, radius) of a disk no map has depth on (water, say): a hole for the DSM's fill.
    """
    rng = np.random.default_rng(seed)
    centres = centres or [(x, y) for y in (-8.0, 8.0) for x in (-12.0, 0.0, 12.0)]
    dense = root / "dense"
    for sub in ("images", "sparse", "stereo/depth_maps", "stereo/normal_maps",
                "stereo/confidence_maps", "stereo/sigma_maps"):
        (dense / sub).mkdir(parents=True, exist_ok=True)
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    rec = pycolmap.Reconstruction()
    Kc = centre_to_colmap_K(K)
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        model="PINHOLE", width=width, height=height,
        params=[Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]], camera_id=1))
    dw, dh = round(width * depth_scale), round(height * depth_scale)
    Kd = scale_centre_K(K, dw / width, dh / height)
    for i, (cx, cy) in enumerate(centres):
        name = f"img_{i:02d}.png"
        T = nadir_pose(cx, cy)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1),
                                         pycolmap.Rigid3d(T[:3]))
        _, pts_full, _ = raycast(K, T, width, height)
        cv2.imwrite(str(dense / "images" / name), texture(pts_full)[..., ::-1])
        depth, pts, n_world = raycast(Kd, T, dw, dh)
        if hole is not None:
            depth[np.hypot(pts[..., 0] - hole[0], pts[..., 1] - hole[1]) < hole[2]] = 0.0
        if noise > 0:
            depth = np.where(depth > 0, depth + rng.normal(0, noise, depth.shape), 0).astype(np.float32)
        n_cam = n_world @ T[:3, :3].T
        stereo = dense / "stereo"
        write_array(stereo / "depth_maps" / f"{name}.geometric.bin", depth)
        write_array(stereo / "normal_maps" / f"{name}.geometric.bin", n_cam.astype(np.float32))
        write_array(stereo / "confidence_maps" / f"{name}.bin", np.full((dh, dw), 0.9, np.float32))
        write_array(stereo / "sigma_maps" / f"{name}.bin", np.full((dh, dw), sigma, np.float32))
    rec.write(str(dense / "sparse"))
    (root / "georef.json").write_text(json.dumps(
        {"crs": crs, "offset": list(OFFSET) if crs else [0, 0, 0], "method": "test", "residual_m": 0.0}))
    return root
