"""Family-B ray-cast renderer: photo/procedural albedo, warm sun with drifting cloud shadows,
sky dome and ground bounce, view-dependent specular highlights and sky reflections, then a
camera with per-photo gain and white balance, cos^4 vignetting, lens blur, Poisson-Gaussian
noise, a filmic + sRGB tone curve and JPEG compression.

Pixel and depth conventions are the package's (as family A's renderer): pixel-centre ``K``,
one ray per pixel through ``K^-1 [col, row, 1]``, depth = camera z.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..render import camera_rays
from ..texture import remap_points
from . import textures as tx
from .scene import GROUND, TREE, UV_WALL, Scene


@dataclass
class RenderOptions:
    """Effects of the family-B renderer (switch one off for tests) and the camera's ranges."""

    shadows: bool = True
    clouds: bool = True
    specular: bool = True
    camera: bool = True                       # gain, white balance, blur, noise, JPEG
    gain: tuple[float, float] = (0.7, 1.3)    # per-photo exposure gain
    white_balance: tuple[float, float] = (0.85, 1.18)   # per-photo red and blue gains
    blur_px: tuple[float, float] = (0.35, 0.9)
    jpeg_quality: tuple[int, int] = (80, 95)


def _ground_lookup(sc: Scene, raster: np.ndarray, x, y):
    import cv2

    cell = sc.options.ground_raster_cell
    gx = ((x + sc.half) / cell - 0.5).astype(np.float32)
    gy = ((y + sc.half) / cell - 0.5).astype(np.float32)
    return remap_points(raster, gx, gy, cv2.BORDER_REPLICATE)


def shade_albedo(sc: Scene, points: np.ndarray, prim: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Linear albedo (P, 3) at hit points (P, 3) on triangles ``prim`` (P,), footprint (P,) metres."""
    tiles = sc.tiles
    x, y, z = (points[:, k].astype(np.float64) for k in range(3))
    out = np.empty((len(points), 3), np.float32)
    mat = sc.material[prim]
    g = np.flatnonzero(mat == GROUND)
    if len(g):
        gx, gy, fp = x[g], y[g], footprint[g]
        road = _ground_lookup(sc, sc.road_cover, gx, gy)[:, None]
        soil = _ground_lookup(sc, sc.soil_mix, gx, gy)[:, None]
        grass = tiles.sample(tx.PHOTO_GREEN, gx, gy, fp) * sc.ground_tint[0]
        # Rotated coordinates so the soil and asphalt tiles do not align with the grass tile.
        dirt = tiles.sample(tx.SOIL, 0.8 * gx + 0.6 * gy, -0.6 * gx + 0.8 * gy, fp) * sc.ground_tint[1]
        tar = 0.5 * (tiles.sample(tx.ASPHALT, gy, -gx, fp) + tiles.sample(tx.PHOTO_GREY, gx, gy, fp))
        out[g] = (grass * (1 - soil) + dirt * soil) * (1 - road) + tar * sc.ground_tint[2] * road
    rest = np.flatnonzero(mat != GROUND)
    tile = sc.tile[prim[rest]]
    for k in np.unique(tile):
        sel = rest[tile == k]
        p = prim[sel]
        wall = sc.uv_mode[p] == UV_WALL
        a = sc.angle[p].astype(np.float64)
        u = np.where(wall, x[sel] * sc.u_axis[p, 0] + y[sel] * sc.u_axis[p, 1], x[sel] * np.cos(a) + y[sel] * np.sin(a))
        v = np.where(wall, z[sel], -x[sel] * np.sin(a) + y[sel] * np.cos(a))
        tree = mat[sel] == TREE
        u = u + np.where(tree, 0.6 * z[sel], 0.0)  # crowns: no vertical smearing of the planar map
        out[sel] = tiles.sample(int(k), u, v, footprint[sel]) * sc.tint[p]
    return out


def cloud_transmittance(sc: Scene, points: np.ndarray, time_s: float) -> np.ndarray:
    """Fraction (P,) of direct sun reaching ``points`` (P, 3) through the drifting cloud layer."""
    import cv2

    c = sc.cloud
    if c["cover"] <= 0:
        return np.ones(len(points), np.float32)
    s = sc.sun_dir
    reach = (c["height"] - points[:, 2]) / s[2]       # along the sun ray up to the cloud layer
    qx = points[:, 0] + s[0] * reach - c["wind"][0] * time_s
    qy = points[:, 1] + s[1] * reach - c["wind"][1] * time_s
    noise = c["noise"]
    texel = c["scale"] / 64.0  # 4 coarse cells of ``scale`` metres per 256-texel tile
    val = remap_points(noise, np.mod(qx / texel, 256).astype(np.float32), np.mod(qy / texel, 256).astype(np.float32),
                       cv2.BORDER_WRAP)
    thr = float(np.quantile(noise, 1 - c["cover"]))
    t = np.clip((val - thr) / 0.6 + 0.5, 0, 1)
    return (1 - c["density"] * t * t * (3 - 2 * t)).astype(np.float32)


def _srgb(x):
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


def render_view(scene: Scene, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int,
                options: RenderOptions | None = None, seed: int = 0, time_s: float = 0.0):
    """Render one photo of a family-B ``scene``.

    Args:
        K: (3, 3) pixel-centre intrinsics. cam_from_world: (4, 4) world->camera, OpenCV axes.
        seed: this photo's camera effects (gain, white balance, noise, JPEG quality).
        time_s: shooting time in seconds (moves the cloud shadows with the wind).

    Returns:
        rgb (H, W, 3) uint8, depth (H, W) float32 camera z in metres, 0 where no hit.
    """
    import cv2
    import open3d as o3d

    o = options or RenderOptions()
    K = np.asarray(K, np.float64)
    T = np.asarray(cam_from_world, np.float64)
    rays = camera_rays(K, T, width, height)
    hit = scene.scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    depth = np.where(ok, t, 0).astype(np.float32).reshape(height, width)
    idx = np.flatnonzero(ok)
    dirs = rays[idx, 3:].astype(np.float64)
    tt = t[idx].astype(np.float64)
    points = rays[0, :3].astype(np.float64) + dirs * tt[:, None]
    prim = hit["primitive_ids"].numpy()[idx].astype(np.int64)
    normals = hit["primitive_normals"].numpy()[idx].astype(np.float64)
    view = -dirs / np.linalg.norm(dirs, axis=1, keepdims=True)   # towards the camera
    cos_view = np.einsum("ij,ij->i", normals, view)
    normals[cos_view < 0] *= -1
    cos_view = np.abs(cos_view)
    footprint = tt * np.linalg.norm(dirs, axis=1) / K[0, 0] / np.maximum(cos_view, 0.125)
    albedo = shade_albedo(scene, points, prim, footprint)

    sun = scene.sun_dir
    n_dot_s = normals @ sun
    lit = (n_dot_s > 0).astype(np.float32)
    if o.shadows and lit.any():
        li = np.flatnonzero(lit)
        ray = np.empty((len(li), 6), np.float32)
        ray[:, :3] = points[li] + normals[li] * 0.02
        ray[:, 3:] = sun
        lit[li[scene.scene.test_occlusions(o3d.core.Tensor(ray), tnear=0.01).numpy()]] = 0
    if o.clouds:
        lit *= cloud_transmittance(scene, points, time_s)
    cover = scene.cloud["cover"]
    sky_rgb = (1 - cover) * np.array([0.42, 0.55, 0.85]) + cover * np.array([0.75, 0.78, 0.82])
    sky = 0.38 * sky_rgb * (0.5 + 0.5 * normals[:, 2:3])            # sky dome seen by the surface
    bounce = 0.06 * sun[2] * np.array([0.9, 1.0, 0.7]) * (0.5 - 0.5 * normals[:, 2:3])  # lit ground
    direct = (np.maximum(n_dot_s, 0) * lit)[:, None] * scene.sun_rgb
    radiance = albedo * (direct + sky + bounce)
    if o.specular:
        ks, shin = scene.specular[prim, 0].astype(np.float64), scene.specular[prim, 1].astype(np.float64)
        glossy = np.flatnonzero(ks > 0)
        if len(glossy):
            n, v = normals[glossy], view[glossy]
            h = sun + v
            h /= np.linalg.norm(h, axis=1, keepdims=True)
            n_dot_h = np.clip(np.einsum("ij,ij->i", n, h), 0, 1)
            peak = np.minimum((shin[glossy] + 8) / (8 * np.pi), 4.0)
            hl = ks[glossy] * peak * n_dot_h ** shin[glossy] * lit[glossy]
            # Fresnel-weighted reflection of the sky, brighter towards the horizon.
            r_z = np.abs(2 * cos_view[glossy] * n[:, 2] - v[:, 2])
            fresnel = ks[glossy] * (0.05 + 0.95 * (1 - cos_view[glossy]) ** 5)
            env = fresnel[:, None] * sky_rgb * (1.6 - 0.8 * r_z)[:, None]
            radiance[glossy] += hl[:, None] * scene.sun_rgb + env
    img = np.empty((height * width, 3), np.float64)
    img[:] = sky_rgb
    img[idx] = radiance
    img = img.reshape(height, width, 3)

    # Natural cos^4 falloff of the lens.
    u = np.arange(width) - K[0, 2]
    v = np.arange(height) - K[1, 2]
    cos2 = K[0, 0] ** 2 / (K[0, 0] ** 2 + u[None, :] ** 2 + v[:, None] ** 2)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB0B]))
    if o.camera:
        gain = rng.uniform(*o.gain)
        wb = np.array([rng.uniform(*o.white_balance), 1.0, rng.uniform(*o.white_balance)])
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), float(rng.uniform(*o.blur_px))).astype(np.float64)
        img = img * (gain * wb) * (1 - rng.uniform(0.5, 1.5) * (1 - cos2 ** 2))[..., None]
    x = 1.6 * np.maximum(img, 0)
    level = 255 * _srgb(np.clip(x * (1 + x / 9) / (1 + x), 0, 1))   # extended Reinhard, white 3
    if o.camera:
        a, b = rng.uniform(0.1, 0.6), rng.uniform(0.5, 2.0)
        level = level + np.sqrt(a * level + b * b) * rng.standard_normal(level.shape)
    rgb = np.clip(np.rint(level), 0, 255).astype(np.uint8)
    if o.camera:
        q = int(rng.integers(o.jpeg_quality[0], o.jpeg_quality[1] + 1))
        _, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
        rgb = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    return rgb, depth
