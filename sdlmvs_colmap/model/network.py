"""The SDL-MVS cascade: feature pyramid -> (DHD hypotheses, PSS cost volume, 3D U-Net,
softmax, expected depth) at 1/4, 1/2 and full resolution."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import SdlmvsError
from .config import SDLMVSConfig
from .dhd import DHD, depth_statistics
from .layers import CostRegularization, FeaturePyramid
from .pss import PSS
from .warping import ref_to_src

STAGE_SCALES = (0.25, 0.5, 1.0)


def scale_intrinsics(K: torch.Tensor, s: float) -> torch.Tensor:
    """Pixel-centre K (..., 3, 3) of an image resized by ``s``: ``c' = (c + 0.5) s - 0.5``."""
    K = K.clone()
    K[..., :2, :] *= s
    K[..., 0, 2] += 0.5 * s - 0.5
    K[..., 1, 2] += 0.5 * s - 0.5
    return K


def photometric_confidence(prob: torch.Tensor) -> torch.Tensor:
    """Probability mass of the 4 planes around the expected plane index (Cas-MVSNet).

    prob: (B, D, h, w) -> (B, h, w) in [0, 1].
    """
    D = prob.shape[1]
    mass4 = 4 * F.avg_pool3d(F.pad(prob[:, None], (0, 0, 0, 0, 1, 2)), (4, 1, 1), stride=1)[:, 0]
    idx = (prob * torch.arange(D, device=prob.device, dtype=prob.dtype)[None, :, None, None]).sum(1)
    idx = idx.long().clamp(0, D - 1)
    return mass4.gather(1, idx[:, None])[:, 0].clamp(0, 1)


class SDLMVS(nn.Module):
    """Three-stage SDL-MVS network.

    ``forward(images, intrinsics, cam_from_world, depth_min, depth_max)``:

    * images: (B, N, 3, H, W) RGB in [0, 1]; view 0 is the reference, N >= 2;
      H and W multiples of :attr:`stride`.
    * intrinsics: (B, N, 3, 3) pixel-centre K at H x W; cam_from_world: (B, N, 4, 4),
      OpenCV axes, world -> camera.
    * depth_min, depth_max: (B,) metres, the reference camera's z range.

    Returns ``{"depth", "confidence", "sigma"}`` each (B, H, W) (metres, [0, 1], metres)
    and ``"stages"``: per stage ``{"depth", "confidence", "sigma", "hypotheses"}`` with
    maps (B, h, w) and hypotheses (B, D, h, w).
    """

    stride = 16

    def __init__(self, config: SDLMVSConfig | None = None):
        super().__init__()
        self.config = config = config or SDLMVSConfig()
        self.features = FeaturePyramid(config.feature_channels)
        self.pss = nn.ModuleList(
            PSS(c, config.pss if k + 1 in config.pss_stages else "off", config.pss_points,
                config.pss_max_shift_px, config.pss_max_shift_planes, config.pss_max_offset_px,
                config.pss_point_init_px, seed=config.seed + k)
            for k, c in enumerate(config.feature_channels))
        self.regularization = nn.ModuleList(
            CostRegularization(c, r) for c, r in zip(config.feature_channels, config.reg_channels))
        self.dhd = DHD(config)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_from_world: torch.Tensor,
                depth_min: torch.Tensor, depth_max: torch.Tensor) -> dict:
        self._check_inputs(images, intrinsics, cam_from_world, depth_min, depth_max)
        B, N, _, H, W = images.shape
        feats = self.features(images.flatten(0, 1))
        intrinsics = intrinsics.float()
        cam_from_world = cam_from_world.float()
        depth_min = depth_min.float()
        depth_max = depth_max.float()
        stages = []
        depth = sigma = None
        for k, scale in enumerate(STAGE_SCALES):
            f = feats[k].unflatten(0, (B, N))
            h, w = f.shape[-2:]
            K = scale_intrinsics(intrinsics, scale)
            Hs = [ref_to_src(K[:, 0], cam_from_world[:, 0], K[:, i], cam_from_world[:, i])
                  for i in range(1, N)]
            with torch.autocast(images.device.type, enabled=False):
                hyps, centre = self.dhd(k, depth_min, depth_max, (h, w), depth, sigma)
            volume = self.pss[k](f[:, 0], [f[:, i] for i in range(1, N)], Hs, hyps, centre)
            logits = self.regularization[k](volume)
            prob = torch.softmax(logits.float(), 1)
            depth, sigma = depth_statistics(prob, hyps)
            stages.append({"depth": depth, "sigma": sigma, "confidence": photometric_confidence(prob),
                           "hypotheses": hyps})
        last = stages[-1]
        return {"depth": last["depth"], "confidence": last["confidence"], "sigma": last["sigma"],
                "stages": stages}

    def _check_inputs(self, images, intrinsics, cam_from_world, depth_min, depth_max):
        if images.dim() != 5 or images.shape[2] != 3:
            raise SdlmvsError(f"images must be (B, N, 3, H, W), got {tuple(images.shape)}")
        B, N, _, H, W = images.shape
        if N < 2:
            raise SdlmvsError(f"SDL-MVS needs a reference and at least one source view, got N={N}")
        if H % self.stride or W % self.stride:
            raise SdlmvsError(f"image size {W}x{H} must be a multiple of {self.stride} in both sides")
        if tuple(intrinsics.shape) != (B, N, 3, 3) or tuple(cam_from_world.shape) != (B, N, 4, 4):
            raise SdlmvsError(f"intrinsics must be (B, N, 3, 3) and cam_from_world (B, N, 4, 4), got "
                              f"{tuple(intrinsics.shape)} and {tuple(cam_from_world.shape)}")
        if depth_min.shape != (B,) or depth_max.shape != (B,):
            raise SdlmvsError("depth_min and depth_max must be (B,) tensors")
        if not bool(((depth_min > 0) & (depth_max > depth_min)).all()):
            raise SdlmvsError("depth range must satisfy 0 < depth_min < depth_max")
