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
from .tta import FLIPS, flip_views, lowest_sigma, scale_views, scaled_size, unflip_maps, unscale_maps
from .warping import ref_to_src, scale_intrinsics, sources_seeing
from .zncc import grey_levels, zncc_volume

STAGE_SCALES = (0.25, 0.5, 1.0)
# Context rows added above and below each band of a banded forward pass (multiple of 4, the
# 3D U-Net's pooling): the U-Net's receptive field is about +-15 rows, the PSS head's +-2.
BAND_HALO = 16


def photometric_confidence(prob: torch.Tensor) -> torch.Tensor:
    """Probability mass of the 4 planes around the expected plane index (Cas-MVSNet).

    prob: (B, D, h, w) -> (B, h, w) in [0, 1].
    """
    D = prob.shape[1]
    mass4 = 4 * F.avg_pool3d(F.pad(prob[:, None], (0, 0, 0, 0, 1, 2)), (4, 1, 1), stride=1)[:, 0]
    idx = (prob * torch.arange(D, device=prob.device, dtype=prob.dtype)[None, :, None, None]).sum(1)
    idx = idx.long().clamp(0, D - 1)
    return mass4.gather(1, idx[:, None])[:, 0].clamp(0, 1)


def band_rows(channels: int, planes: int, width: int, volume_mb: float | None) -> int | None:
    """Rows per band so that one (channels, planes, rows, width) float32 feature volume stays
    within ``volume_mb`` MiB: a multiple of 4, at least 4; None for no budget."""
    if volume_mb is None:
        return None
    rows = int(volume_mb * 2**20 / (4 * channels * planes * width))
    return max(4, rows // 4 * 4)


def bands(h: int, rows: int | None, halo: int = BAND_HALO):
    """Row ranges ``(start, stop, core_start, core_stop)`` covering ``[0, h)``: cores of ``rows``
    rows, each read with ``halo`` rows of context on both sides (clipped to the map). With h,
    rows and halo multiples of 4 every band is too, and its pooling cells are the whole map's."""
    if rows is None or rows >= h:
        yield 0, h, 0, h
        return
    for c0 in range(0, h, rows):
        c1 = min(h, c0 + rows)
        yield max(0, c0 - halo), min(h, c1 + halo), c0, c1


def shift_rows(H: torch.Tensor, rows: int) -> torch.Tensor:
    """``H`` (B, 4, 4) of :func:`ref_to_src` for a crop whose row 0 is row ``rows`` of the map:
    ``(u d, (v + rows) d, d, 1) = S (u d, v d, d, 1)`` with ``S[1, 2] = rows``, so ``H S`` is
    ``H`` with column 2 plus ``rows`` times column 1. Written out, not as a matmul: under
    bf16 autocast a matmul rounds ``H`` to 8 mantissa bits, metres of error in every band
    but the first (tests/test_bands.py)."""
    out = H.clone()
    out[..., 2] = H[..., 2] + rows * H[..., 1]
    return out


class SDLMVS(nn.Module):
    """Three-stage SDL-MVS network.

    ``forward(images, intrinsics, cam_from_world, depth_min, depth_max, volume_mb=None)``:

    * images: (B, N, 3, H, W) RGB in [0, 1]; view 0 is the reference, N >= 2;
      H and W multiples of :attr:`stride`.
    * intrinsics: (B, N, 3, 3) pixel-centre K at H x W; cam_from_world: (B, N, 4, 4),
      OpenCV axes, world -> camera.
    * depth_min, depth_max: (B,) metres, the reference camera's z range; or (B, H, W), one
      range per pixel (densify's scene slab, :func:`~sdlmvs_colmap.geometry.slab_depth_range`).
    * volume_mb: inference memory bound. Each stage builds, regularises and reduces its cost
      volume in horizontal bands whose (C, D, rows, w) feature volume is at most this many
      MiB (plus :data:`BAND_HALO` context rows on each side, so a band sees what the whole
      map would; ``bench/flight_depth.py --volume-mb 0 32``: median difference from one pass
      8 um, 99th percentile 2.5 mm, ``tests/test_bands.py``).
      In eval mode the feature pyramid also runs one view at a time. None: one band.

    With ``config.zncc_weight`` > 0 the stages in ``config.zncc_stages`` add a classical ZNCC
    score to their regularised cost before the softmax (:mod:`.zncc`; not in the paper).
    In eval mode with ``config.test_passes`` > 1 the views are also run mirrored and turned,
    with ``config.test_scales`` other than (1,) resized too, and each pixel keeps its
    lowest-sigma pass (:mod:`.tta`; not in the paper).

    Returns ``{"depth", "confidence", "sigma"}`` each (B, H, W) (metres, [0, 1], metres),
    ``"sources"`` (B, H, W) int64, how many sources see each pixel at its depth (0: the depth is
    a guess from context; the ZNCC floor and densify's geometric filter give no depth there),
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
                config.pss_point_init_px, seed=config.seed + k, visibility=config.visibility,
                groups=config.correlation_groups(k))
            for k, c in enumerate(config.feature_channels))
        self.regularization = nn.ModuleList(
            CostRegularization(config.cost_channels(k), r) for k, r in enumerate(config.reg_channels))
        self.dhd = DHD(config)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_from_world: torch.Tensor,
                depth_min: torch.Tensor, depth_max: torch.Tensor, volume_mb: float | None = None) -> dict:
        self._check_inputs(images, intrinsics, cam_from_world, depth_min, depth_max)
        passes, scales = (1, (1.0,)) if self.training else (self.config.test_passes, self.config.test_scales)
        if passes == 1 and scales == (1.0,):
            return self._forward(images, intrinsics, cam_from_world, depth_min, depth_max, volume_mb)
        size = tuple(images.shape[-2:])
        maps, stages = [], None
        for scale in scales:
            im, K, dmin, dmax = scale_views(images, intrinsics, depth_min, depth_max,
                                            scaled_size(*size, scale, self.stride))
            for fx, fy in FLIPS[:passes]:
                out = self._forward(*flip_views(im, K, cam_from_world, dmin, dmax, fx, fy), volume_mb)
                stages = stages or out["stages"]  # stage maps: the first pass's, as it saw the views
                maps.append(unscale_maps(unflip_maps(out, fx, fy), size))
        return {**lowest_sigma(maps), "stages": stages}

    def _forward(self, images, intrinsics, cam_from_world, depth_min, depth_max, volume_mb):
        """One pass of :meth:`forward` over the views as given."""
        B, N, _, H, W = images.shape
        if self.training:  # batch norm statistics over all views at once
            feats = self.features(images.flatten(0, 1))
        else:  # the same outputs, with one view's full-resolution activations alive at a time
            per_view = [self.features(images[:, i]) for i in range(N)]
            feats = [torch.stack([f[k] for f in per_view], 1).flatten(0, 1) for k in range(3)]
            del per_view
        intrinsics = intrinsics.float()
        cam_from_world = cam_from_world.float()
        depth_min = depth_min.float()
        depth_max = depth_max.float()
        stages = []
        depth = sigma = None
        grey = grey_levels(images) if self.config.zncc_weight > 0 else None
        for k, scale in enumerate(STAGE_SCALES):
            f = feats[k].unflatten(0, (B, N))
            h, w = f.shape[-2:]
            K = scale_intrinsics(intrinsics, scale)
            Hs = [ref_to_src(K[:, 0], cam_from_world[:, 0], K[:, i], cam_from_world[:, i])
                  for i in range(1, N)]
            with torch.autocast(images.device.type, enabled=False):
                hyps, centre = self.dhd(k, depth_min, depth_max, (h, w), depth, sigma)
            # the correlation cost holds every source's volume at once (pss.py), variance one
            held = f.shape[2] * (N - 1 if self.config.cost == "gwc" else 1)
            rows = band_rows(held, hyps.shape[1], w, volume_mb)
            prior = self._zncc_inputs(k, grey, intrinsics, cam_from_world) if grey is not None else None
            parts = [self._stage_band(k, f, Hs, hyps, centre, s0, s1, c0, c1, prior)
                     for s0, s1, c0, c1 in bands(h, rows)]
            depth, sigma, conf = (torch.cat(maps, 1) for maps in zip(*parts))
            stages.append({"depth": depth, "sigma": sigma, "confidence": conf, "hypotheses": hyps})
        last = stages[-1]
        with torch.no_grad():  # Hs: the last stage's, at full resolution
            seeing = sources_seeing(Hs, last["depth"].detach(), (H, W))
        return {"depth": last["depth"], "confidence": last["confidence"], "sigma": last["sigma"],
                "sources": seeing, "stages": stages}

    def _zncc_inputs(self, k: int, grey: torch.Tensor, intrinsics: torch.Tensor, cam_from_world: torch.Tensor):
        """Stage ``k``'s ZNCC inputs: grey (B, N, H', W') at ``zncc_upsample`` x the stage's
        resolution (at most full), the reference-to-source transforms there, and the factor
        f = H' / h; None when the stage takes no ZNCC."""
        cfg = self.config
        if k + 1 not in cfg.zncc_stages:
            return None
        f = max(1, min(cfg.zncc_upsample, round(1 / STAGE_SCALES[k])))
        s = STAGE_SCALES[k] * f
        H, W = grey.shape[-2:]
        g = grey if s == 1 else F.interpolate(grey, size=(round(H * s), round(W * s)), mode="area")
        K = scale_intrinsics(intrinsics, s)
        Hz = [ref_to_src(K[:, 0], cam_from_world[:, 0], K[:, i], cam_from_world[:, i]) for i in range(1, grey.shape[1])]
        return g, Hz, f

    def _stage_band(self, k: int, f: torch.Tensor, Hs: list[torch.Tensor], hyps: torch.Tensor,
                    centre: torch.Tensor, s0: int, s1: int, c0: int, c1: int, prior=None):
        """Depth, sigma and confidence (B, c1 - c0, w) of stage ``k`` for rows [c0, c1), from
        the band of rows [s0, s1) of the reference (the sources stay whole); ``prior``: the
        stage's :meth:`_zncc_inputs` or None."""
        N = f.shape[1]
        Hb = [shift_rows(H, s0) for H in Hs] if s0 else Hs
        hb = hyps[:, :, s0:s1]
        volume = self.pss[k](f[:, 0, :, s0:s1], [f[:, i] for i in range(1, N)], Hb, hb, centre[:, s0:s1])
        logits = self.regularization[k](volume).float()
        del volume
        if prior is not None:
            grey, Hz, up = prior
            with torch.autocast(hb.device.type, enabled=False):
                Hzb = [shift_rows(H, s0 * up) for H in Hz] if s0 else Hz
                score = zncc_volume(grey[:, 0, s0 * up:s1 * up], [grey[:, i] for i in range(1, N)], Hzb,
                                    hb.detach().float(), self.config.zncc_window)
            logits = logits + self.config.zncc_weight * score
        prob = torch.softmax(logits, 1)
        depth, sigma = depth_statistics(prob, hb)
        core = slice(c0 - s0, c1 - s0)
        return depth[:, core], sigma[:, core], photometric_confidence(prob)[:, core]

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
        if depth_min.shape != depth_max.shape or tuple(depth_min.shape) not in ((B,), (B, H, W)):
            raise SdlmvsError(f"depth_min and depth_max must be (B,) or (B, H, W) tensors, got "
                              f"{tuple(depth_min.shape)} and {tuple(depth_max.shape)}")
        if not bool(((depth_min > 0) & (depth_max > depth_min)).all()):
            raise SdlmvsError("depth range must satisfy 0 < depth_min < depth_max")
