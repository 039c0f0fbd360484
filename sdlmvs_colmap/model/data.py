"""Torch dataset over WHU-MVS / LuoJia-MVS samples (read with :mod:`sdlmvs_colmap.io.whu`).

Each item is one reference view with its sources, in the package conventions (pixel-centre
K, OpenCV ``cam_from_world``), optionally randomly cropped and colour-jittered per view.

Three augmentations close the gap between WHU-style training sets and drone flights
(our choice; the paper trains and tests on WHU conditions only):

* ``min_views``: a random number of views per sample, so one network serves 3 and 5 views;
* ``scale_range``: a random resize of all views before cropping (other GSDs, disparities);
* ``colmap_range_prob``: with this probability the depth range handed to the network is
  built the way :mod:`sdlmvs_colmap.views` builds it from COLMAP's sparse points (1st-99th
  percentile of the reference depth, widened by random factors up to x0.75 / x1.25)
  instead of the camera file's tight WHU range.

* ``slab_range_prob``: with this probability the range becomes per pixel, the way densify's
  scene slab makes it (:func:`~sdlmvs_colmap.geometry.slab_depth_range`): heights of the
  reference's true surface along a near-vertical normal (tilted by up to ``slab_tilt_deg``,
  as a PCA of tie points is off), spread into a slab with random margins up to
  ``slab_margin`` (:func:`~sdlmvs_colmap.views.slab_heights`). Without it an oblique
  training reference sweeps camera-facing planes while densify sweeps ground-parallel ones.

A fifth, ``randomize``, draws per-view radiometric and optical effects (shadows, glints,
blur, noise, JPEG, vignetting, white balance; :mod:`sdlmvs_colmap.model.augment`).
A sixth, ``retexture``, replaces part of the scene's texture with a random solid texture,
placed on every view through its own depth map (:func:`~.augment.retexture_views`): the
towns' textures are the generator's, and held-out scenes are textured otherwise.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ..errors import SdlmvsError
from ..geometry import backproject, camera_centre, scale_centre_K, slab_depth_range
from ..io import whu
from ..views import slab_heights
from .augment import randomize_views, retexture_views


@dataclass
class DataOptions:
    """How samples are read. crop: (width, height) or None for the full image; both must be
    multiples of the network stride (16). jitter: per-view brightness/contrast/colour change.
    views: views per item (the first of each sample's views); with ``min_views`` a random
    count in [min_views, views]. scale_range: (lo, hi) random resize factor, or None.
    colmap_range_prob / colmap_widen: see the module docstring; the widening factors are
    drawn from [colmap_widen[0], 1] for the near end and [1, colmap_widen[1]] for the far end.
    randomize: probability of each per-view effect of :func:`~.augment.randomize_views`
    (0 = off), applied after the jitter. retexture: probability that a sample's views are
    retextured (:func:`~.augment.retexture_views`, before the jitter; it reads every view's
    depth and carries it through the resize and crop). cache_mb: decoded files kept in memory (PNG
    decoding is most of an item's cost); first come, first kept. With ``slab_range_prob`` > 0
    every item's ``depth_min`` / ``depth_max`` are (H, W) maps (constant without a slab), so
    items still batch."""

    views: int = 3
    crop: tuple[int, int] | None = None
    random_crop: bool = False
    jitter: bool = False
    seed: int = 0
    min_views: int | None = None
    scale_range: tuple[float, float] | None = None
    colmap_range_prob: float = 0.0
    colmap_widen: tuple[float, float] = (0.75, 1.25)
    randomize: float = 0.0
    slab_range_prob: float = 0.0
    slab_margin: tuple[float, float] = (0.1, 0.4)  # margins drawn from [0, lo] and [0, hi]
    slab_tilt_deg: float = 2.0
    retexture: float = 0.0
    texture_photos: tuple[np.ndarray, ...] = ()  # the retexture's photos (augment.load_texture_photos); () = procedural
    cache_mb: float = 0.0    # keep decoded images and depths in memory up to this size


class WhuDataset(torch.utils.data.Dataset):
    """Items: ``images`` (N, 3, H, W) float32 in [0, 1], ``intrinsics`` (N, 3, 3) pixel-centre,
    ``cam_from_world`` (N, 4, 4), ``depth`` (H, W) metres (0 = invalid), ``depth_min``,
    ``depth_max``, ``depth_interval`` (scalars, the reference camera's), ``name`` (str).

    Crops: the reference window is random (or centred); each source window is centred on
    where the reference window's centre projects at mid-range depth, so the views keep
    overlapping. Cropping shifts the principal point by the window origin.
    """

    def __init__(self, root: str | os.PathLike, options: DataOptions | None = None,
                 samples: list[whu.WhuSample] | None = None):
        self.root = Path(root)
        self.options = options or DataOptions()
        self.samples = samples if samples is not None else whu.list_samples(self.root, self.options.views)
        if not self.samples:
            raise SdlmvsError(f"{self.root}: no samples with {self.options.views} views")
        self.epoch = 0
        self._cache: dict[Path, np.ndarray] = {}
        self._cache_bytes = 0

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        """Change the random crops/jitter (deterministic per epoch and index)."""
        self.epoch = epoch

    def __getitem__(self, index: int) -> dict:
        o = self.options
        s = self.samples[index]
        rng = np.random.default_rng([o.seed, self.epoch, index])
        n = min(o.views, len(s.images))
        if o.min_views is not None and o.min_views < n:
            n = int(rng.integers(o.min_views, n + 1))
        cams = [whu.read_camera(p) for p in s.cams[:n]]
        images = [self._read(whu.read_image, p) for p in s.images[:n]]
        depth = self._read(whu.read_depth, s.depth)
        ref = cams[0]
        trng = None  # retexture: its own stream, as randomize's below
        if o.retexture > 0:
            trng = np.random.default_rng([o.seed, self.epoch, index, 0x7E47])
            # views of one size only (they are stacked); uncropped views may differ
            trng = trng if trng.random() < o.retexture and len({img.shape for img in images}) == 1 else None
        # every view's depth, resized and cropped with its view, for the retexture
        view_depths = [self._read(whu.read_depth, p) for p in s.depths[1:n]] if trng is not None else None
        Ks = [c.K.copy() for c in cams]
        depth_min, depth_max = ref.depth_min, ref.depth_max
        if o.colmap_range_prob > 0 and rng.random() < o.colmap_range_prob:
            depth_min, depth_max = colmap_like_range(depth, rng, o.colmap_widen, (depth_min, depth_max))
        slab = None
        if o.slab_range_prob > 0:  # its own stream, as randomize's below
            srng = np.random.default_rng([o.seed, self.epoch, index, 0x51AB])
            if srng.random() < o.slab_range_prob:
                slab = slab_like(depth, ref.K, ref.cam_from_world, srng, o.slab_margin, o.slab_tilt_deg)
        if o.scale_range is not None:
            scale = float(rng.uniform(*o.scale_range))
            if o.crop is not None:  # never below the crop
                h, w = images[0].shape[:2]
                scale = max(scale, o.crop[0] / w, o.crop[1] / h)
            images, depth, Ks = _resize(images, depth, Ks, scale)
            if view_depths is not None:
                view_depths = [_resize_depth(d, img.shape[1], img.shape[0]) for d, img in zip(view_depths, images[1:])]
        if o.crop is not None:
            cw, ch = o.crop
            for img in images:
                if img.shape[1] < cw or img.shape[0] < ch:
                    raise SdlmvsError(f"{s.scene}/{s.name}: image {img.shape[1]}x{img.shape[0]} smaller "
                                      f"than the crop {cw}x{ch}")
            h, w = images[0].shape[:2]
            if o.random_crop:
                x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
            else:
                x0, y0 = (w - cw) // 2, (h - ch) // 2
            windows = [(x0, y0)]
            centre = np.array([x0 + (cw - 1) / 2, y0 + (ch - 1) / 2, 1.0])
            mid = (depth_min + depth_max) / 2
            world_from_ref = np.linalg.inv(ref.cam_from_world)
            point = world_from_ref @ np.append(np.linalg.solve(ref.K, centre) * mid, 1.0)
            for c, img in zip(cams[1:], images[1:]):
                p = c.K @ (c.cam_from_world @ point)[:3]
                u, v = p[:2] / p[2] if p[2] > 0 else (img.shape[1] / 2, img.shape[0] / 2)
                sx = int(np.clip(round(u - (cw - 1) / 2), 0, img.shape[1] - cw))
                sy = int(np.clip(round(v - (ch - 1) / 2), 0, img.shape[0] - ch))
                windows.append((sx, sy))
            images = [img[y:y + ch, x:x + cw] for img, (x, y) in zip(images, windows)]
            depth = depth[y0:y0 + ch, x0:x0 + cw]
            if view_depths is not None:
                view_depths = [d[y:y + ch, x:x + cw] for d, (x, y) in zip(view_depths, windows[1:])]
            for K, (x, y) in zip(Ks, windows):
                K[0, 2] -= x
                K[1, 2] -= y
        range_min, range_max = torch.tensor(depth_min), torch.tensor(depth_max)
        if o.slab_range_prob > 0:
            h, w = depth.shape
            near, far = slab_depth_range(Ks[0], ref.cam_from_world, slab, (w, h), (depth_min, depth_max))
            range_min, range_max = torch.from_numpy(near), torch.from_numpy(far)
        stack = np.stack(images).astype(np.float32) / 255.0  # (N, H, W, 3)
        if view_depths is not None:
            points = np.stack([backproject(d.astype(np.float64), K, c.cam_from_world)
                               for d, K, c in zip([depth, *view_depths], Ks, cams)])
            stack = retexture_views(stack, points, trng, o.texture_photos or None)
        if o.jitter:
            gain = rng.uniform(0.75, 1.25, (n, 1, 1, 1)) * rng.uniform(0.92, 1.08, (n, 1, 1, 3))
            contrast = rng.uniform(0.8, 1.2, (n, 1, 1, 1))
            mean = stack.mean(axis=(1, 2, 3), keepdims=True)
            stack = np.clip(((stack - mean) * contrast + mean) * gain, 0, 1).astype(np.float32)
        if o.randomize > 0:
            # its own stream, so switching it on leaves the crops and jitter of a seed unchanged
            stack = randomize_views(stack, np.random.default_rng([o.seed, self.epoch, index, 0xA06]), o.randomize)
        return {
            "images": torch.from_numpy(np.ascontiguousarray(stack.transpose(0, 3, 1, 2))),
            "intrinsics": torch.from_numpy(np.stack(Ks).astype(np.float32)),
            "cam_from_world": torch.from_numpy(np.stack([c.cam_from_world for c in cams]).astype(np.float32)),
            "depth": torch.from_numpy(np.array(depth, dtype=np.float32)),  # a copy: cached arrays are read-only
            "depth_min": range_min.float(),  # () or (H, W), see DataOptions
            "depth_max": range_max.float(),
            "depth_interval": torch.tensor(ref.depth_interval, dtype=torch.float32),
            "name": f"{s.scene}/{s.name}",
        }


    def _read(self, reader, path) -> np.ndarray:
        """``reader(path)``, from the cache when it holds it (callers never write to the array)."""
        arr = self._cache.get(path)
        if arr is None:
            arr = reader(path)
            if self._cache_bytes + arr.nbytes <= self.options.cache_mb * 2 ** 20:
                arr.setflags(write=False)
                self._cache[path] = arr
                self._cache_bytes += arr.nbytes
        return arr


def colmap_like_range(depth: np.ndarray, rng: np.random.Generator, widen: tuple[float, float],
                      fallback: tuple[float, float]) -> tuple[float, float]:
    """A depth range drawn like COLMAP's from a reference depth map (H, W), 0 = invalid:
    ``(p1 * a, p99 * b)`` with ``a ~ U(widen[0], 1)``, ``b ~ U(1, widen[1])``."""
    z = depth[depth > 0]
    if z.size < 100:
        return fallback
    lo, hi = np.percentile(z, (1.0, 99.0))
    lo *= rng.uniform(widen[0], 1.0)
    hi *= rng.uniform(1.0, widen[1])
    return float(lo), float(max(hi, lo * 1.01))


def slab_like(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, rng: np.random.Generator,
              margin: tuple[float, float], tilt_deg: float) -> tuple | None:
    """A scene slab ``(n_x, n_y, n_z, h_min, h_max)`` drawn from a reference depth map (H, W),
    0 = invalid, with its pixel-centre K and 4x4 cam_from_world; None with too few pixels.

    The normal is the world's z axis (WHU and LuoJia frames are projected coordinates with
    z up) tilted by U(0, ``tilt_deg``) in a random direction; the margins are U(0, margin[i]).
    """
    X = backproject(depth.astype(np.float64), K, cam_from_world).reshape(-1, 3)
    X = X[np.isfinite(X[:, 0])]
    if len(X) < 100:
        return None
    X = X[rng.choice(len(X), min(len(X), 20000), replace=False)]
    tilt, azimuth = np.radians(rng.uniform(0.0, tilt_deg)), rng.uniform(0.0, 2 * np.pi)
    n = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    lo, hi = slab_heights(X @ n, float(n @ camera_centre(cam_from_world)),
                          (rng.uniform(0.0, margin[0]), rng.uniform(0.0, margin[1])))
    return (*n.tolist(), lo, hi)


def _resize(images: list[np.ndarray], depth: np.ndarray, Ks: list[np.ndarray], scale: float):
    """All views and the reference depth resized by ``scale`` (area for images, nearest for
    depth so no invalid/valid mixing); pixel-centre K follows ``c' = (c + 0.5) s - 0.5``."""
    out_images, out_K = [], []
    for img, K in zip(images, Ks):
        h, w = img.shape[:2]
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        out_images.append(cv2.resize(img, size, interpolation=cv2.INTER_AREA))
        out_K.append(scale_centre_K(K, size[0] / w, size[1] / h))
    h, w = depth.shape
    return out_images, _resize_depth(depth, max(1, round(w * scale)), max(1, round(h * scale))), out_K


def _resize_depth(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize, so no invalid/valid mixing."""
    return cv2.resize(depth.astype(np.float32), (width, height), interpolation=cv2.INTER_NEAREST_EXACT)
