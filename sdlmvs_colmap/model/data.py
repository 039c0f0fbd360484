"""Torch dataset over WHU-MVS / LuoJia-MVS samples (read with :mod:`sdlmvs_colmap.io.whu`).

Each item is one reference view with its sources, in the package conventions (pixel-centre
K, OpenCV ``cam_from_world``), optionally randomly cropped and colour-jittered per view.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import SdlmvsError
from ..io import whu


@dataclass
class DataOptions:
    """How samples are read. crop: (width, height) or None for the full image; both must be
    multiples of the network stride (16). jitter: per-view brightness/contrast/colour change."""

    views: int = 3
    crop: tuple[int, int] | None = None
    random_crop: bool = False
    jitter: bool = False
    seed: int = 0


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

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        """Change the random crops/jitter (deterministic per epoch and index)."""
        self.epoch = epoch

    def __getitem__(self, index: int) -> dict:
        o = self.options
        s = self.samples[index]
        rng = np.random.default_rng([o.seed, self.epoch, index])
        cams = [whu.read_camera(p) for p in s.cams]
        images = [whu.read_image(p) for p in s.images]
        depth = whu.read_depth(s.depth)
        ref = cams[0]
        Ks = [c.K.copy() for c in cams]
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
            mid = (ref.depth_min + ref.depth_max) / 2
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
            for K, (x, y) in zip(Ks, windows):
                K[0, 2] -= x
                K[1, 2] -= y
        stack = np.stack(images).astype(np.float32) / 255.0  # (N, H, W, 3)
        if o.jitter:
            n = len(images)
            gain = rng.uniform(0.75, 1.25, (n, 1, 1, 1)) * rng.uniform(0.92, 1.08, (n, 1, 1, 3))
            contrast = rng.uniform(0.8, 1.2, (n, 1, 1, 1))
            mean = stack.mean(axis=(1, 2, 3), keepdims=True)
            stack = np.clip(((stack - mean) * contrast + mean) * gain, 0, 1).astype(np.float32)
        return {
            "images": torch.from_numpy(np.ascontiguousarray(stack.transpose(0, 3, 1, 2))),
            "intrinsics": torch.from_numpy(np.stack(Ks).astype(np.float32)),
            "cam_from_world": torch.from_numpy(np.stack([c.cam_from_world for c in cams]).astype(np.float32)),
            "depth": torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)),
            "depth_min": torch.tensor(ref.depth_min, dtype=torch.float32),
            "depth_max": torch.tensor(ref.depth_max, dtype=torch.float32),
            "depth_interval": torch.tensor(ref.depth_interval, dtype=torch.float32),
            "name": f"{s.scene}/{s.name}",
        }
