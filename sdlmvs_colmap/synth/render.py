"""Ray-cast rendering of a town: RGB with the paper's photometric problems, plus z-depth.

Pixel convention (the package's): ``K`` is pixel-centre, so the ray of pixel (col, row) goes
through ``K^-1 [col, row, 1]`` -- integer indices are pixel centres, one ray per pixel.
Ray directions are ``R^T K^-1 [col, row, 1]`` (camera z component 1), so Open3D's ``t_hit``
is directly the camera z-depth.

Uneven brightness: Lambertian sun shading with cast shadows (a second ray per hit towards
the sun) plus sky light, then a per-view camera: exposure and per-channel gain changes,
vignetting, shot and read noise, gamma. Occlusion: whatever the mesh hides.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .texture import shade_albedo
from .town import MARKER, Town


@dataclass
class RenderOptions:
    """Per-view camera and lighting effects (set a field to 0 to switch an effect off)."""

    shadows: bool = True
    sun: float = 1.0                   # irradiance of direct sun (relative)
    sky: float = 0.32                  # irradiance of sky light on a horizontal surface
    exposure: float = 1.0              # mean exposure multiplier
    exposure_sigma: float = 0.25       # log-normal per-view exposure change
    gain_sigma: float = 0.04           # per-view, per-channel gain (white balance) change
    vignetting: float = 0.35           # relative falloff at the image corner
    read_noise: float = 1.2            # sensor read noise, 8-bit levels
    shot_noise: float = 0.5            # shot noise scale: sigma = shot_noise * sqrt(level)
    gamma: float = 2.2
    sky_rgb: tuple = (0.55, 0.7, 0.9)  # colour of rays that hit nothing


def camera_rays(K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int) -> np.ndarray:
    """Rays (H*W, 6) float32: origin then direction ``R^T K^-1 [col, row, 1]`` (pixel centres)."""
    R = cam_from_world[:3, :3]
    M = R.T @ np.linalg.inv(K)  # pixel (col, row, 1) -> world direction
    cols = np.arange(width, dtype=np.float64)[None, :, None] * M[:, 0]
    rows = np.arange(height, dtype=np.float64)[:, None, None] * M[:, 1]
    rays = np.empty((height, width, 6), np.float32)
    rays[..., :3] = -R.T @ cam_from_world[:3, 3]
    rays[..., 3:] = cols + rows + M[:, 2]
    return rays.reshape(-1, 6)


def render_view(town: Town, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int,
                options: RenderOptions | None = None, seed: int = 0):
    """Render one view of ``town``.

    Args:
        K: (3, 3) intrinsics, pixel-centre convention.
        cam_from_world: (4, 4) world->camera, OpenCV axes (x right, y down, z forward).
        width, height: image size in pixels.
        seed: seeds this view's exposure, gains and noise (the scene itself is fixed).

    Returns:
        rgb: (H, W, 3) uint8. depth: (H, W) float32 camera z-depth in metres, 0 where no hit.
    """
    import open3d as o3d

    o = options or RenderOptions()
    K = np.asarray(K, np.float64)
    cam_from_world = np.asarray(cam_from_world, np.float64)
    rays = camera_rays(K, cam_from_world, width, height)
    hit = town.scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    depth = np.where(ok, t, 0).astype(np.float32).reshape(height, width)

    idx = np.flatnonzero(ok)
    dirs = rays[idx, 3:]
    tt = t[idx]
    # Hit points in float64: texture coordinates need millimetres at hundreds of metres.
    points = rays[0, :3].astype(np.float64) + dirs * tt[:, None].astype(np.float64)
    prim = hit["primitive_ids"].numpy()[idx].astype(np.int64)
    normals = hit["primitive_normals"].numpy()[idx]
    ray_len = np.sqrt(np.einsum("ij,ij->i", dirs, dirs))
    cos_view = np.einsum("ij,ij->i", normals, dirs) / ray_len
    normals[cos_view > 0] *= -1  # face the camera, whatever the triangle winding
    cos_view = np.abs(cos_view)
    # Pixel footprint on the surface: (range / f) grown by the obliquity, capped at 8x.
    footprint = tt * ray_len / np.float32(K[0, 0]) / np.maximum(cos_view, 0.125)
    albedo = shade_albedo(town, points, prim, footprint)

    sun = town.sun_dir.astype(np.float32)
    n_dot_s = normals @ sun
    lit = n_dot_s > 0
    if o.shadows and lit.any():
        li = np.flatnonzero(lit)
        shadow = np.empty((len(li), 6), np.float32)
        shadow[:, :3] = points[li] + normals[li] * 0.02
        shadow[:, 3:] = sun
        occluded = town.scene.test_occlusions(o3d.core.Tensor(shadow), tnear=0.01).numpy()
        lit[li[occluded]] = False
    sky = np.float32(o.sky) * (0.6 + 0.4 * normals[:, 2])  # hemisphere light: less on walls
    irradiance = np.float32(o.sun) * np.where(lit, n_dot_s, 0) + sky
    radiance = albedo * irradiance[:, None]
    marker = town.material[prim] == MARKER
    radiance[marker] = 1.0  # unshaded, so a marker is the brightest thing in the image

    img = np.empty((height * width, 3), np.float32)
    img[:] = np.asarray(o.sky_rgb, np.float32) * 0.8
    img[idx] = radiance

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    exposure = o.exposure * np.exp(o.exposure_sigma * rng.standard_normal())
    gains = 1 + o.gain_sigma * rng.standard_normal(3)
    img = img.reshape(height, width, 3) * (exposure * gains).astype(np.float32)
    if o.vignetting:
        u = (np.arange(width, dtype=np.float32) - (width - 1) / 2) ** 2
        v = (np.arange(height, dtype=np.float32) - (height - 1) / 2) ** 2
        r2 = (v[:, None] + u[None, :]) / np.float32((width - 1) ** 2 / 4 + (height - 1) ** 2 / 4)
        img *= (1 - np.float32(o.vignetting) * r2)[..., None]
    # Radiance -> 8-bit levels through a gamma curve; sunlit grass (~0.2) lands near 140 and
    # bright roofs only clip at the high end of the exposure spread.
    level = 255.0 * np.clip(1.3 * img, 0, 1) ** (1 / o.gamma)
    if o.read_noise or o.shot_noise:
        sigma = np.sqrt(o.read_noise ** 2 + o.shot_noise ** 2 * level)
        level = level + sigma * rng.standard_normal(level.shape, dtype=np.float32)
    rgb = np.clip(np.rint(level), 0, 255).astype(np.uint8)
    if marker.any():  # keep the marker free of noise and vignetting for exact tests
        flat = rgb.reshape(-1, 3)
        flat[idx[marker]] = 255
    return rgb, depth
