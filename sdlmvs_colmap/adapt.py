"""Self-supervised adaptation of SDL-MVS to a workspace's own photos (no ground truth).

The network is fine-tuned on random crops of the dense workspace's undistorted images with
their COLMAP poses, fed as ``densify.infer_depth`` feeds it (each view resized so its long
side is ``max_size``, K following the resize, sources from the opposite flight line turned
by 180 degrees), with four losses:

* **photometric** (``w_photometric``): every source is warped into the reference with the
  predicted depth (``model.warping``); per pixel ``alpha (1 - SSIM) / 2 + (1 - alpha) L1``
  of the views divided by their mean colour (exposure and white balance vary),
  and the *minimum* over sources, so a pixel occluded in one source is judged by another
  (Monodepth2 / self-supervised MVS practice). Options for shadowed, specular flights:
  ``photometric="zncc"`` (7 x 7 grey-level ZNCC, blind to a local gain) and
  ``photometric_max_ratio`` (a source is left out where its local brightness departs from
  the usual ratio: a cloud shadow or a highlight in one photo only);
* **multi-view consistency** (``w_consistency``): each step is a batch of two, the
  reference and its best source each as the reference of its own sample; the depth of one,
  carried into the other's camera, must match the other's prediction there (relative error,
  truncated so occlusions cost a constant, not a gradient). Off by default: it makes wrong
  depths agree too, and then fusion's multi-view check lets them through;
* **sparse** (``w_sparse``): COLMAP's tie points seen by the reference supervise the depth
  of every cascade stage (L1 on log depth, weighted like the training loss);
* **pseudo** (``w_pseudo``): where the workspace was densified before, its filtered depth
  maps (``*.geometric.bin``: refined, confirmed by the multi-view check), away from depth
  edges and where DHD's sigma is small, supervise every stage like the tie points: a few
  thousand pixels a crop instead of a few dozen. Self-training on filtered depth as in
  KD-MVS / self-supervised CVP-MVSNet; ``reconstruct --adapt`` therefore densifies, adapts,
  then densifies again.

Batch-norm statistics stay frozen (a batch of two crops of one scene would overwrite them);
only the weights move, with Adam at a small learning rate, for a wall-clock budget. The
loss on a fixed set of held crops before and after (``adapt.json``) shows whether it helped
the objective; whether it helped the depth needs ground truth (``bench/adapt.py``).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from . import logger
from .atomic import atomic_path, write_json
from .densify import _read_rgb, _views_from_model, find_dense_workspace, network_size, resolve_device
from .errors import SdlmvsError
from .geometry import invert_rigid, project, rotate_180, scale_centre_K, slab_depth_range
from .io.colmap_bin import read_array
from .model.network import STAGE_SCALES
from .model.warping import pixel_grid, ref_to_src, sample
from .model.warping import project as project_h
from .model.weights import load_model, weights_checksum
from .train import autocast, finite_gradients, resolve_precision
from .views import ViewOptions, select_views


@dataclass
class AdaptOptions:
    """Options of :func:`adapt`.

    ``minutes``: wall-clock training budget (the held-crop evaluations come on top);
    ``max_steps`` stops earlier (tests). ``views``: per sample, reference included.
    ``crop``: (width, height) of the training crops (multiples of 16, as in training).
    ``max_size``: long side the images are resized to first: the size densify will use.
    ``held_crops``: fixed crops the loss is measured on before and after.
    """

    minutes: float = 10.0
    weights: str | None = "default"
    views: int = 3
    crop: tuple[int, int] = (256, 128)
    max_size: int = 1600
    lr: float = 3e-4
    max_steps: int | None = None
    w_photometric: float = 1.0
    # Off: it teaches the views to agree wherever they are, wrong pixels included, and fusion's
    # check relies on independent views. Family-A rig, pseudo labels on (bench/adapt_stored.py):
    # filled DSM 91.2 % at 0.5, 91.8 % at 0 (91.6 % unadapted)
    w_consistency: float = 0.0
    w_sparse: float = 0.1
    # 0 or no filtered maps in the workspace: off. Family-A rig, 5 min, every label and
    # w_consistency 0.5 (bench/adapt_stored.py): raw maps within 0.5 m 73.3 % unadapted ->
    # 74.2 (w_pseudo 1, lr 1e-4) / 75.0 (10, 3e-4) / 73.1 % (10, 1e-3)
    w_pseudo: float = 10.0
    pseudo_pixels: int = 4096  # filtered pixels a crop contributes to the pseudo term, at most
    # Pseudo labels only where the 3 x 3 neighbourhood is filtered too and spans at most
    # ``pseudo_max_step`` of the depth (depth edges of filtered maps are fattened), and where
    # DHD's sigma is at most ``pseudo_max_rel_sigma`` of it (None: off). A wrong label that the
    # views agree on teaches them to agree on it: on the family-A rig these keep 65 % of the
    # filtered pixels, 98.3 % of them within 0.5 m against 92.4 % of all (bench/pseudo_labels.py).
    pseudo_max_step: float | None = 0.01
    pseudo_max_rel_sigma: float | None = 0.003
    # "ssim_l1" or "zncc" (see photometric_loss), over photometric_window x photometric_window
    # for zncc and the brightness ratio; photometric_max_ratio None: every source is used.
    # Family-A rig, 5 min (bench/adapt_stored.py): filled DSM 91.44 % (these defaults),
    # 90.97 % (zncc), 90.97 % (max ratio 1.5), 90.98 % (both), so the defaults stay
    photometric: str = "ssim_l1"
    ssim_alpha: float = 0.85
    photometric_window: int = 7
    photometric_max_ratio: float | None = None
    consistency_cap: float = 0.05  # relative depth error above which a pixel counts as occluded
    max_point_error_px: float = 2.0  # tie points with a larger reprojection error are not used
    # every n-th tie point (by COLMAP point id) stays out of the sparse loss, so that
    # reconstruct's adapt check (tie_point_agreement) scores on points adapt never saw;
    # None: adapt uses them all
    held_out_points: int | None = 5
    held_crops: int = 4
    seed: int = 0
    threads: int | None = None  # torch CPU threads (None: torch's default)
    device: str = "auto"
    # network arithmetic: "auto" = bf16 autocast where it is fast (CPU AMX / AVX-512-BF16,
    # CUDA with bf16), else fp32; the losses are float32 either way (bench/adapt_speed.py)
    precision: str = "auto"
    view_options: ViewOptions = field(default_factory=ViewOptions)


@dataclass
class AdaptResult:
    weights: Path
    steps: int
    minutes: float
    loss_start: float  # held crops, before
    loss_end: float  # held crops, after
    terms_start: dict[str, float]
    terms_end: dict[str, float]


@dataclass
class _Frame:
    """One view as the network sees it: image (h, w, 3) uint8, pixel-centre K at h x w, 4x4 T,
    and the workspace's filtered depth (h, w) at that size (0 = none) where it has one."""

    name: str
    rgb: np.ndarray
    K: np.ndarray
    T: np.ndarray
    depth: np.ndarray | None = None


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM (B, C, H, W) of two images (B, C, H, W) of unit scale, 3 x 3 windows."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mx, my = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sxx = F.avg_pool2d(x * x, 3, 1) - mx ** 2
    syy = F.avg_pool2d(y * y, 3, 1) - my ** 2
    sxy = F.avg_pool2d(x * y, 3, 1) - mx * my
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx ** 2 + my ** 2 + c1) * (sxx + syy + c2))


def warp_to_ref(src: torch.Tensor, depth: torch.Tensor, H: torch.Tensor):
    """Source image (B, C, h, w) sampled at the reference pixels' projections.

    depth: (B, H, W) reference depth; H: (B, 4, 4) from ``ref_to_src``. Returns the warped
    image (B, C, H, W) and a mask (B, H, W) of projections inside the source.
    """
    h, w = src.shape[-2:]
    u, v = pixel_grid(*depth.shape[-2:], depth.device)
    x, y = project_h(H, u, v, depth)
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    return sample(src, x, y), inside


def _local_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    r = window // 2
    return F.avg_pool2d(F.pad(x, (r, r, r, r), mode="reflect"), window, 1)


def zncc(x: torch.Tensor, y: torch.Tensor, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel zero-mean normalised cross-correlation (B, H, W) of the grey levels (mean over
    channels) of two images (B, C, H, W) over ``window`` x ``window`` windows, and the
    reference's local standard deviation (B, H, W). 1 where y is an affine change of
    brightness of x; undefined (near 0) where a window is flat."""
    x, y = x.mean(1, keepdim=True), y.mean(1, keepdim=True)
    mx, my = _local_mean(x, window), _local_mean(y, window)
    sxx = (_local_mean(x * x, window) - mx ** 2).clamp(min=0)
    syy = (_local_mean(y * y, window) - my ** 2).clamp(min=0)
    sxy = _local_mean(x * y, window) - mx * my
    return (sxy / torch.sqrt(sxx * syy + 1e-8))[:, 0], sxx.sqrt()[:, 0]


def brightness_outliers(x: torch.Tensor, y: torch.Tensor, inside: torch.Tensor, window: int,
                        max_ratio: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixels (B, H, W) where the local mean brightness of y (B, C, H, W; mean over channels,
    ``window`` x ``window``) departs from x's by more than ``max_ratio`` beyond their usual
    ratio, and that ratio (B,): the median over ``inside`` (B, H, W). The outliers are a
    shadow or a highlight one view has and the other has not; the usual ratio is the gain
    between the photos, which a shadow covering much of one would throw a global mean off."""
    mx = _local_mean(x.mean(1, keepdim=True), window)[:, 0].clamp(min=1e-3)
    my = _local_mean(y.mean(1, keepdim=True), window)[:, 0].clamp(min=1e-3)
    log_ratio = torch.log(my / mx)
    usual = torch.stack([r[m].median() if m.any() else r.new_zeros(()) for r, m in zip(log_ratio, inside)])
    return (log_ratio - usual.view(-1, 1, 1)).abs() > float(np.log(max_ratio)), usual.exp()


ZNCC_MIN_STD = 0.02  # of the view's mean brightness: 5 grey levels of 255 in a mid-grey photo


def photometric_loss(images: torch.Tensor, depth: torch.Tensor, Hs: list[torch.Tensor], kind: str = "ssim_l1",
                     alpha: float = 0.85, window: int = 7, max_ratio: float | None = None) -> torch.Tensor:
    """Mean over reference pixels of the per-pixel minimum over sources of a matching error.

    images: (B, N, 3, H, W), view 0 the reference; depth: (B, H, W); Hs: N - 1 (B, 4, 4).
    ``kind`` "ssim_l1": ``alpha (1 - SSIM) / 2 + (1 - alpha) |I_ref - I_src->ref|`` (3 x 3
    SSIM); "zncc": ``(1 - ZNCC) / 2`` of the grey levels over ``window`` x ``window``, blind
    to a brightness change that is affine within the window (a cloud shadow's interior,
    per-photo gain), and only where the reference window is textured (grey-level standard
    deviation at least ``ZNCC_MIN_STD`` of the mean): a flat window's ZNCC is noise.
    ``max_ratio``: a source is not used at pixels where its local mean brightness departs from
    the reference's by more than this factor beyond the two views' median ratio (a shadow or
    highlight in one view only), so the minimum is taken over the others, and the source is
    divided by that median ratio first. Pixels no source sees are left out. Each view is first
    divided by its mean per channel: photos of one flight differ in exposure and white balance.
    """
    if kind not in ("ssim_l1", "zncc"):
        raise SdlmvsError(f"photometric loss must be ssim_l1 or zncc, got {kind!r}")
    images = images / images.mean((-2, -1), keepdim=True).clamp(min=1e-3)
    ref = images[:, 0]
    errors = []
    for i, H in enumerate(Hs, start=1):
        warped, inside = warp_to_ref(images[:, i], depth, H)
        if max_ratio is not None:
            outliers, gain = brightness_outliers(ref, warped.detach(), inside, window, max_ratio)
            warped, inside = warped / gain.view(-1, 1, 1, 1), inside & ~outliers
        if kind == "zncc":
            c, std = zncc(ref, warped, window)
            e, inside = (1 - c).clamp(0, 2) / 2, inside & (std >= ZNCC_MIN_STD)
        else:
            e = (alpha * (1 - ssim(ref, warped)).clamp(0, 2) / 2 + (1 - alpha) * (ref - warped).abs()).mean(1)
        errors.append(torch.where(inside, e, torch.full_like(depth, float("inf"))))
    best = torch.stack(errors).min(0).values
    seen = torch.isfinite(best)
    return best[seen].mean() if seen.any() else depth.sum() * 0


def consistency_loss(depth_a: torch.Tensor, depth_b: torch.Tensor, H_ab: torch.Tensor,
                     cap: float) -> torch.Tensor:
    """Truncated relative disagreement of two depth maps (B, H, W) of views a and b.

    Points of a (depth ``depth_a``) go to b with ``H_ab`` (B, 4, 4, from ``ref_to_src``);
    their camera-z there is compared with ``depth_b`` sampled at their projection:
    ``min(|z - D_b| / z, cap)``, averaged over points landing inside b.
    """
    B = H_ab.shape[0]
    u, v = pixel_grid(*depth_a.shape[-2:], depth_a.device)
    x, y = project_h(H_ab, u, v, depth_a)
    Hb = H_ab.view(B, 4, 4, 1, 1)
    z = depth_a * (Hb[:, 2, 0] * u + Hb[:, 2, 1] * v + Hb[:, 2, 2]) + Hb[:, 2, 3]
    h, w = depth_b.shape[-2:]
    d_b = sample(depth_b[:, None], x, y)[:, 0]
    ok = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1) & (z > 0) & (d_b > 0)
    rel = ((z - d_b).abs() / z.clamp(min=1e-6)).clamp(max=cap)
    return rel[ok].mean() if ok.any() else depth_a.sum() * 0


def sparse_loss(stages: list[dict], points: list[torch.Tensor], weights: tuple[float, ...]) -> torch.Tensor:
    """sum_k lambda_k mean |log D_k - log z| at the tie points, over sum_k lambda_k.

    points: per batch item (m, 3) of (u, v, z): pixel-centre coordinates at full crop
    resolution and camera depth. Each stage samples its own map (B, h, w) at (u, v) scaled.
    """
    total, count = 0.0, 0
    for b, pts in enumerate(points):
        if not len(pts):
            continue
        for lam, scale, stage in zip(weights, STAGE_SCALES, stages):
            d = stage["depth"][b:b + 1]
            uv = (pts[:, :2] + 0.5) * scale - 0.5  # pixel-centre coordinates at the stage's size
            pred = sample(d[:, None], uv[None, :, 0], uv[None, :, 1])[0, 0]
            total = total + lam * (pred.clamp(min=1e-3).log() - pts[:, 2].log()).abs().mean()
        count += 1
    if not count:
        return stages[-1]["depth"].sum() * 0
    return total / (count * sum(weights))


def held_out_point(point_id: int, every: int | None) -> bool:
    """Whether tie point ``point_id`` is one of every ``every``-th that adapt leaves out
    (:attr:`AdaptOptions.held_out_points`; None or 0: none is)."""
    return bool(every) and point_id % every == 0


def tie_points(rec, max_error_px: float, held_out: int | None = None) -> dict[str, np.ndarray]:
    """World points (m, 3) each registered image observes, reprojection error <= max_error_px;
    with ``held_out``, without the points whose id is a multiple of it (see
    :func:`tie_point_agreement`)."""
    out = {}
    for img_id in rec.reg_image_ids():
        im = rec.image(img_id)
        ids = {p.point3D_id for p in im.points2D if p.has_point3D()}
        ids = {i for i in ids if not held_out_point(i, held_out)}
        pts = [rec.point3D(i) for i in ids]
        out[im.name] = np.array([p.xyz for p in pts if p.error <= max_error_px]).reshape(-1, 3)
    return out


def tie_point_agreement(dense: Path, kind: str = "photometric", tolerance: float = 0.003,
                        max_error_px: float = 2.0, held_out: int | None = None) -> dict:
    """How well the stored depth maps (``stereo/depth_maps/*.{kind}.bin``) of the dense
    workspace ``dense`` agree with COLMAP's tie points (``dense/sparse``, reprojection error
    <= ``max_error_px``): each observation's camera depth against the map's at the keypoint's
    pixel. Returns ``observations``, ``covered`` (the map has a depth there) and, among the
    covered, ``median_rel_error``, ``within`` (relative error <= ``tolerance``) and
    ``within_1pct``. Needs no ground truth. Adapt trains on tie points (``w_sparse``); with
    ``held_out`` only the points whose id is a multiple of it count, those adapt leaves out
    (:attr:`AdaptOptions.held_out_points`), so the score stays independent of it."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(dense / "sparse"))
    maps = dense / "stereo" / "depth_maps"
    rel, observations = [], 0
    for img_id in rec.reg_image_ids():
        im = rec.image(img_id)
        path = maps / f"{im.name}.{kind}.bin"
        obs = [(p.xy, rec.point3D(p.point3D_id)) for p in im.points2D
               if p.has_point3D() and (not held_out or held_out_point(p.point3D_id, held_out))]
        obs = [(xy, pt.xyz) for xy, pt in obs if pt.error <= max_error_px]
        if not path.exists() or not obs:
            continue
        depth = read_array(path)
        xy = np.array([o[0] for o in obs]) * (depth.shape[1] / rec.camera(im.camera_id).width)
        _, _, z = project(np.array([o[1] for o in obs]), np.eye(3), im.cam_from_world().matrix())
        u, v = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)  # COLMAP: corner origin
        inside = (u >= 0) & (v >= 0) & (u < depth.shape[1]) & (v < depth.shape[0]) & (z > 0)
        observations += int(inside.sum())
        d, z = depth[v[inside], u[inside]], z[inside]
        rel.append(np.abs(d[d > 0] - z[d > 0]) / z[d > 0])
    r = np.concatenate(rel) if rel else np.zeros(0)
    stat = (lambda f: float(f(r))) if len(r) else (lambda f: None)
    return {"observations": observations, "covered": len(r) / max(observations, 1),
            "median_rel_error": stat(np.median), "within": stat(lambda x: np.mean(x <= tolerance)),
            "within_1pct": stat(lambda x: np.mean(x <= 0.01)), "tolerance": tolerance, "held_out": held_out}


def smooth_interior(depth: np.ndarray, max_step: float) -> np.ndarray:
    """(H, W) bool: pixels of ``depth`` (0 = none) whose 3 x 3 neighbourhood all has a depth
    spanning at most ``max_step`` x their own (no depth edge, no map border next to them)."""
    from scipy import ndimage

    valid = depth > 0
    hi = ndimage.maximum_filter(np.where(valid, depth, np.inf), 3, mode="constant", cval=np.inf)
    lo = ndimage.minimum_filter(np.where(valid, depth, 0), 3, mode="constant", cval=0)
    return valid & (lo > 0) & np.isfinite(hi) & (hi - lo <= max_step * depth)


def pseudo_labels(depth: np.ndarray, sigma: np.ndarray | None, max_step: float | None,
                  max_rel_sigma: float | None) -> np.ndarray:
    """(H, W) float32: a filtered depth map (0 = none) with 0 where it makes no pseudo label:
    next to depth edges (:func:`smooth_interior` with ``max_step``) and where DHD's ``sigma``
    (same shape, or None: no gate) exceeds ``max_rel_sigma`` of the depth. None: that gate off."""
    keep = depth > 0
    if max_step is not None:
        keep &= smooth_interior(depth, max_step)
    if max_rel_sigma is not None and sigma is not None:
        keep &= sigma <= max_rel_sigma * depth
    return np.where(keep, depth, 0).astype(np.float32)


def orient(frames: list[_Frame]) -> list[_Frame]:
    """Sources whose image x axis opposes the reference's turned by 180 degrees (as
    ``densify.infer_depth`` does: the CNN features are not rotation-equivariant)."""
    out = [frames[0]]
    for f in frames[1:]:
        if float(np.dot(f.T[0, :3], frames[0].T[0, :3])) < 0:
            h, w = f.rgb.shape[:2]
            K, T = rotate_180(f.K, f.T, w, h)
            depth = None if f.depth is None else np.ascontiguousarray(f.depth[::-1, ::-1])
            f = _Frame(f.name, np.ascontiguousarray(f.rgb[::-1, ::-1]), K, T, depth)
        out.append(f)
    return out


def crop_around(frames: list[_Frame], point: np.ndarray, crop: tuple[int, int]) -> list[_Frame]:
    """Every view cropped to ``crop`` (w, h) around the projection of a world point (3,)
    (clamped to the image); K's principal point shifts by the window origin."""
    cw, ch = crop
    out = []
    for f in frames:
        h, w = f.rgb.shape[:2]
        u, v, z = project(point[None], f.K, f.T)
        u, v = (u[0], v[0]) if z[0] > 0 else ((w - 1) / 2, (h - 1) / 2)
        x0 = int(np.clip(round(u - (cw - 1) / 2), 0, w - cw))
        y0 = int(np.clip(round(v - (ch - 1) / 2), 0, h - ch))
        K = f.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        depth = None if f.depth is None else f.depth[y0:y0 + ch, x0:x0 + cw]
        out.append(_Frame(f.name, f.rgb[y0:y0 + ch, x0:x0 + cw], K, f.T, depth))
    return out


class _Scene:
    """The workspace's views at network scale, their sources, depth ranges and tie points."""

    def __init__(self, dense: Path, opts: AdaptOptions):
        import pycolmap

        rec = pycolmap.Reconstruction(dense / "sparse")
        self.dense = dense
        self.views = _views_from_model(rec)
        self.selections = select_views(rec, dataclasses.replace(opts.view_options, num_views=opts.views))
        self.names = sorted(n for n, s in self.selections.items() if s.sources)
        if not self.names:
            raise SdlmvsError("no image has a source view with enough parallax; nothing to adapt on")
        self.points = tie_points(rec, opts.max_point_error_px, opts.held_out_points)
        maps = dense / "stereo" / "depth_maps"
        self.pseudo = {n: maps / f"{n}.geometric.bin" for n in self.views
                       if opts.w_pseudo > 0 and (maps / f"{n}.geometric.bin").exists()}
        self.pseudo_pixels = opts.pseudo_pixels
        self.pseudo_max_step, self.pseudo_max_rel_sigma = opts.pseudo_max_step, opts.pseudo_max_rel_sigma
        self.max_size = opts.max_size
        sizes = [network_size(v.width, v.height, opts.max_size, 16) for v in self.views.values()]
        # the crop fits every view; multiples of the network stride
        self.crop = (min(opts.crop[0], min(s[0] for s in sizes)), min(opts.crop[1], min(s[1] for s in sizes)))
        self._cache: dict[str, _Frame] = {}

    def frame(self, name: str) -> _Frame:
        if name not in self._cache:
            v = self.views[name]
            w, h = network_size(v.width, v.height, self.max_size, 16)
            rgb = cv2.resize(_read_rgb(self.dense / "images" / name), (w, h), interpolation=cv2.INTER_AREA)
            depth = None
            if name in self.pseudo:  # depth is metric z: a nearest resize keeps its values
                depth = cv2.resize(self._labels(name), (w, h), interpolation=cv2.INTER_NEAREST)
            self._cache[name] = _Frame(name, rgb, scale_centre_K(v.K, w / v.width, h / v.height),
                                       v.cam_from_world, depth)
        return self._cache[name]

    def _labels(self, name: str) -> np.ndarray:
        """The image's filtered depth map, 0 where it makes no pseudo label (AdaptOptions)."""
        depth = read_array(self.pseudo[name])
        sigma_path = self.dense / "stereo" / "sigma_maps" / f"{name}.bin"
        sigma = read_array(sigma_path) if self.pseudo_max_rel_sigma is not None and sigma_path.exists() else None
        if sigma is not None and sigma.shape != depth.shape:
            sigma = None
        return pseudo_labels(depth, sigma, self.pseudo_max_step, self.pseudo_max_rel_sigma)

    def draw(self, rng: np.random.Generator, views: int) -> list[tuple[list[_Frame], np.ndarray, np.ndarray]]:
        """Two samples around one random world point: a random reference with its sources, and
        its best source as the reference of the others. Each: (frames, per-pixel depth range
        (2, h, w) of the crop as densify hands it to the network, (m, 3) tie points as (u, v, z)
        in the crop)."""
        ref = self.names[int(rng.integers(len(self.names)))]
        sel = self.selections[ref]
        f = self.frame(ref)
        h, w = f.rgb.shape[:2]
        mid = (sel.depth_min + sel.depth_max) / 2
        ray = np.linalg.solve(f.K, [rng.uniform(0, w - 1), rng.uniform(0, h - 1), 1.0]) * mid
        point = (invert_rigid(f.T) @ np.append(ray, 1.0))[:3]
        group = [ref] + sel.sources[: views - 1]
        out = []
        for order in (group, [group[1], group[0]] + group[2:]):
            frames = crop_around(orient([self.frame(n) for n in order]), point, self.crop)
            # its own stream: how many labels a crop has must not change the crops drawn after it
            pick = np.random.default_rng(rng.integers(2 ** 63))
            out.append((frames, self._depth_range(frames[0]), self._crop_points(frames[0]),
                        self._pseudo_points(frames[0], pick)))
        return out

    def _depth_range(self, f: _Frame) -> np.ndarray:
        s = self.selections[f.name]
        h, w = f.rgb.shape[:2]
        return np.array(slab_depth_range(f.K, f.T, s.slab, (w, h), (s.depth_min, s.depth_max)))

    def _crop_points(self, f: _Frame) -> np.ndarray:
        """Tie points the reference observes, as (u, v, z) inside its crop."""
        u, v, z = project(self.points[f.name], f.K, f.T)
        h, w = f.rgb.shape[:2]
        keep = (z > 0) & (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
        return np.stack([u[keep], v[keep], z[keep]], 1)

    def _pseudo_points(self, f: _Frame, rng: np.random.Generator) -> np.ndarray:
        """Up to ``pseudo_pixels`` of the crop's filtered depth as (u, v, z), drawn at random."""
        if f.depth is None:
            return np.zeros((0, 3))
        v, u = np.nonzero(f.depth > 0)
        if len(u) > self.pseudo_pixels:
            pick = rng.choice(len(u), self.pseudo_pixels, replace=False)
            u, v = u[pick], v[pick]
        return np.stack([u, v, f.depth[v, u]], 1).astype(np.float64)


def _batch(samples, device) -> dict:
    """Network inputs (B = len(samples)), tie points and pseudo labels of the drawn samples."""
    images = np.stack([np.stack([f.rgb for f in s[0]]) for s in samples])  # (B, N, h, w, 3)
    return {
        "images": torch.from_numpy(images).permute(0, 1, 4, 2, 3).float().div(255.0).to(device),
        "intrinsics": torch.from_numpy(np.stack([[f.K for f in s[0]] for s in samples])).float().to(device),
        "cam_from_world": torch.from_numpy(np.stack([[f.T for f in s[0]] for s in samples])).float().to(device),
        "depth_min": torch.from_numpy(np.stack([s[1][0] for s in samples])).to(device),
        "depth_max": torch.from_numpy(np.stack([s[1][1] for s in samples])).to(device),
        "points": [torch.from_numpy(s[2]).float().to(device) for s in samples],
        "pseudo": [torch.from_numpy(s[3]).float().to(device) for s in samples],
    }


def adapt_loss(model, batch: dict, opts: AdaptOptions, precision: str = "fp32") -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted self-supervised loss of one batch of two samples (see the module
    docstring) and its terms. The network runs under ``precision``'s autocast (resolved:
    "fp32" or "bf16"), the losses in float32."""
    with autocast(batch["images"].device, precision):
        out = model(batch["images"], batch["intrinsics"], batch["cam_from_world"], batch["depth_min"],
                    batch["depth_max"])
    K, T, depth = batch["intrinsics"], batch["cam_from_world"], out["depth"]
    N = K.shape[1]
    Hs = [ref_to_src(K[:, 0], T[:, 0], K[:, i], T[:, i]) for i in range(1, N)]
    terms = {"photometric": photometric_loss(batch["images"], depth, Hs, opts.photometric, opts.ssim_alpha,
                                             opts.photometric_window, opts.photometric_max_ratio),
             "sparse": sparse_loss(out["stages"], batch["points"], model.config.loss_weights),
             "pseudo": sparse_loss(out["stages"], batch["pseudo"], model.config.loss_weights)}
    # sample 1's reference is sample 0's first source: carry each depth map into the other
    H01 = ref_to_src(K[:1, 0], T[:1, 0], K[1:, 0], T[1:, 0])
    H10 = ref_to_src(K[1:, 0], T[1:, 0], K[:1, 0], T[:1, 0])
    terms["consistency"] = (consistency_loss(depth[:1], depth[1:], H01, opts.consistency_cap)
                            + consistency_loss(depth[1:], depth[:1], H10, opts.consistency_cap)) / 2
    loss = (opts.w_photometric * terms["photometric"] + opts.w_consistency * terms["consistency"]
            + opts.w_sparse * terms["sparse"] + opts.w_pseudo * terms["pseudo"])
    return loss, {k: float(v.detach()) for k, v in terms.items()}


def _freeze_batchnorm(model) -> None:
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


def adapt_precision(precision: str, device: torch.device) -> str:
    """``AdaptOptions.precision`` resolved to "fp32" or "bf16" (no fp16: adapt has no loss scaler)."""
    if precision not in ("auto", "fp32", "bf16"):
        raise SdlmvsError(f"adapt precision must be auto, fp32 or bf16, got {precision!r}")
    resolved = resolve_precision(precision, device)
    return "bf16" if resolved == "bf16" else "fp32"


@torch.no_grad()
def _held_loss(model, held: list[dict], opts: AdaptOptions, precision: str) -> tuple[float, dict[str, float]]:
    rows = [adapt_loss(model, b, opts, precision) for b in held]
    return (float(np.mean([float(r[0]) for r in rows])),
            {k: float(np.mean([r[1][k] for r in rows])) for k in rows[0][1]})


def adapt(ws: Path, out: Path, opts: AdaptOptions | None = None) -> AdaptResult:
    """Fine-tune ``opts.weights`` on the dense workspace at ``ws`` (or ``ws/dense``); write
    the weights file ``out`` (loadable by ``load_model`` / ``densify --weights``) and
    ``adapt.json`` beside it. Raises SdlmvsError on a missing workspace or bad options."""
    o = opts or AdaptOptions()
    if o.views < 2:
        raise SdlmvsError(f"adapt needs at least 2 views per sample, got {o.views}")
    if o.minutes <= 0:
        raise SdlmvsError(f"--minutes must be positive, got {o.minutes}")
    if any(c % 16 for c in o.crop):
        raise SdlmvsError(f"crop {o.crop} must be multiples of 16")
    if o.photometric not in ("ssim_l1", "zncc"):
        raise SdlmvsError(f"photometric loss must be ssim_l1 or zncc, got {o.photometric!r}")
    if o.photometric_window < 3 or o.photometric_window % 2 == 0:
        raise SdlmvsError(f"photometric window must be odd and at least 3, got {o.photometric_window}")
    if o.photometric_max_ratio is not None and o.photometric_max_ratio <= 1:
        raise SdlmvsError(f"photometric max ratio must be above 1, got {o.photometric_max_ratio}")
    t0 = time.monotonic()
    if o.threads:
        torch.set_num_threads(o.threads)
    dense = find_dense_workspace(ws)
    out = Path(out)
    device = resolve_device(o.device)
    precision = adapt_precision(o.precision, torch.device(device))
    scene = _Scene(dense, o)
    torch.manual_seed(o.seed)
    model = load_model(o.weights, device=device)
    held_rng = np.random.default_rng([o.seed, 1])
    held = [_batch(scene.draw(held_rng, o.views), device) for _ in range(o.held_crops)]
    model.train()
    _freeze_batchnorm(model)
    loss_start, terms_start = _held_loss(model, held, o, precision)
    logger.info("adapting %s on %d images of %s for %.1f min (%s, %s, crop %dx%d, %d filtered depth maps); "
                "held loss %.4f", o.weights, len(scene.names), dense, o.minutes, device, precision, *scene.crop,
                len(scene.pseudo), loss_start)

    optimizer = torch.optim.Adam(model.parameters(), lr=o.lr)
    rng = np.random.default_rng([o.seed, 0])
    curve, step, skipped, t_train = [], 0, 0, time.monotonic()
    while time.monotonic() - t_train < 60 * o.minutes and (o.max_steps is None or step < o.max_steps):
        loss, terms = adapt_loss(model, _batch(scene.draw(rng, o.views), device), o, precision)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        step += 1
        if not finite_gradients(model, loss):  # skip, as train does: NaN weights would densify nothing
            skipped += 1
            logger.warning("adapt step %d: non-finite loss or gradient, update skipped", step)
            continue
        optimizer.step()
        curve.append(float(loss.detach()))
        logger.debug("adapt step %d: loss %.4f %s", step, curve[-1], terms)
    loss_end, terms_end = _held_loss(model, held, o, precision)
    logger.info("adapted for %d steps; held loss %.4f -> %.4f", step, loss_start, loss_end)

    model.eval()
    base = model.config.to_dict()
    record = {"weights": None if o.weights is None else str(o.weights), "weights_sha256": weights_checksum(o.weights),
              "workspace": str(dense), "steps": step, "skipped_steps": skipped, "minutes": (time.monotonic() - t0) / 60,
              "train_minutes": (time.monotonic() - t_train) / 60, "crop": list(scene.crop), "precision": precision,
              "pseudo_maps": len(scene.pseudo),
              "held_loss": {"start": loss_start, "end": loss_end},
              "held_terms": {"start": terms_start, "end": terms_end},
              # first / last tenth of the steps: the noisy per-crop training loss, smoothed
              "train_loss": {"start": float(np.mean(curve[: max(1, len(curve) // 10)])) if curve else None,
                             "end": float(np.mean(curve[-max(1, len(curve) // 10):])) if curve else None},
              "options": {k: v for k, v in dataclasses.asdict(o).items() if k != "view_options"}}
    with atomic_path(out) as tmp:
        torch.save({"config": base, "model": {k: v.cpu() for k, v in model.state_dict().items()},
                    "step": step, "adapt": record}, tmp)
    write_json(out.parent / "adapt.json", record)
    return AdaptResult(weights=out, steps=step, minutes=record["minutes"], loss_start=loss_start,
                       loss_end=loss_end, terms_start=terms_start, terms_end=terms_end)
