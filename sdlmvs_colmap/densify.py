"""SDL-MVS depth maps for every image of a COLMAP dense workspace, in COLMAP's own format.

``densify`` leaves exactly what COLMAP's PatchMatch would have left (so ``colmap
stereo_fusion`` and ``pycolmap.stereo_fusion`` read it unchanged), plus our extras::

    stereo/depth_maps/<name>.photometric.bin   raw network depth (camera z, metres, 0 = none)
    stereo/depth_maps/<name>.geometric.bin     after the multi-view geometric-consistency filter
    stereo/normal_maps/<name>.{photometric,geometric}.bin   from depth gradients, camera frame,
                                                             unit, facing the camera
    stereo/confidence_maps/<name>.bin          network confidence in [0, 1]
    stereo/sigma_maps/<name>.bin               DHD standard deviation of the last stage, metres
    stereo/patch-match.cfg  stereo/fusion.cfg  stereo/densify.json

Memory is bounded by ``max_size``: every view is resized so its long side is at most that
many pixels (and both sides are multiples of the network stride) before it enters the
network, so the cost per image does not depend on the photo's resolution. Depth maps are
therefore usually smaller than the undistorted images; COLMAP scales K by the size ratio.

Pixel conventions: COLMAP's PINHOLE K has (0, 0) at the top-left pixel corner; everything
here uses the pixel-centre K (``geometry.colmap_to_centre_K`` at the boundary).
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from . import logger
from .atomic import sweep_temporaries, write_json, write_text
from .errors import SdlmvsError
from .geometry import (backproject, colmap_to_centre_K, invert_rigid, project, rotate_180, scale_centre_K,
                       slab_depth_range)
from .io.colmap_bin import read_array, write_array
from .refine import RefineOptions, refine_with_images
from .views import ViewOptions, ViewSelection, select_views


@dataclass
class DensifyOptions:
    """Options of :func:`densify`.

    ``views``: views per network call including the reference (3 or 5 in the paper).
    ``max_size``: long side of the network input in pixels (the memory bound).
    ``weights``: "default", "baseline", a file, or None (random init; tests only).
    ``device``: "auto" (CUDA when present), "cpu" or "cuda".
    ``min_consistent``: sources that must agree for a pixel to survive the geometric filter
    (capped at the number of sources); agreement = reprojection error below
    ``max_reproj_px`` (depth-map pixels) and relative depth difference below ``max_rel_depth``.
    ``ray``: run on a Ray cluster, see :mod:`sdlmvs_colmap.distributed` (workspace on a
    filesystem every node sees). ``workers``: processes on this machine otherwise
    (:mod:`sdlmvs_colmap.pool`), the cores split between them; None picks one per core, at
    most 4, on a CPU with four images a worker to do (each holds its own network and bands).
    ``refine``: the photometric refinement of each network map (:mod:`sdlmvs_colmap.refine`);
    None keeps the network's depth as it is.
    ``precision``: "fp32", "bf16" (the network under bfloat16 autocast: depths within
    millimetres of fp32, ``tests/test_bf16.py``) or "auto": bf16 on CPUs with AMX or
    AVX-512-BF16 (1.1x faster there, ``bench/infer_speed.py``), fp32 elsewhere, CUDA included.
    ``volume_mb``: the memory bound of one network call: each stage's cost volume is built
    in horizontal bands of at most this many MiB (``SDLMVS.forward``); peak memory grows
    with it, not with ``max_size``. None: whole maps (the most memory, no band overlap).
    Each band recomputes 16 context rows on both sides, so small bands are slow: 128 MiB
    holds an 800-px map's volumes whole or in two bands (``bench/infer_speed.py --volume-mb``,
    5 views: 6.5 s and 1.55 GB at 784 x 592, 35 s and 2.5 GB at 1568 x 1184, against 11.0 s /
    0.77 GB and 64 s / 1.66 GB with 24 MiB).
    """

    views: int = 5
    max_size: int = 1600
    weights: str | None = "default"
    device: str = "auto"
    force: bool = False
    min_consistent: int = 2
    max_reproj_px: float = 1.0
    max_rel_depth: float = 0.01
    # with fewer than min_consistent sources able to see a pixel, all of those (geometric_filter;
    # as FusionOptions.seeing): family-A oblique geometric maps fused, grid90 25.6 -> 31.2 %,
    # median 0.050 -> 0.054 m (bench/completeness.py --filter-seeing)
    filter_seeing: bool = True
    refine: RefineOptions | None = field(default_factory=RefineOptions)
    # The classical ZNCC prior in stages 1-2 at this weight (SDLMVSConfig.zncc_weight,
    # model/zncc.py); None: the weights' own (the shipped default's: 10, stage 1's at half
    # resolution, since session 28); 0: off. Held-out family-B crops MAE 1.377 -> 1.241 m at 3
    # views, 1.497 -> 1.231 m at 5 (bench/zncc_prior.py); densify of the B rig flight's 40 photos
    # 1.2-1.3x longer with it (bench/densify_speed.py --workspace: 72-87 s -> 94-103 s)
    zncc_weight: float | None = None
    # Network passes over each view set: as shot, mirrored left-right, turned by 180 degrees,
    # mirrored up-down (1-4), each pixel's lowest-sigma depth kept (SDLMVSConfig.test_passes, model/tta.py); None: the
    # weights' own (1 for the shipped default). Densify's network time grows with the passes.
    test_passes: int | None = None
    # Each pass also at these view scales, e.g. (1, 0.75, 1.5) (SDLMVSConfig.test_scales); None:
    # the weights' own ((1,) for the shipped default). The network time grows with the pixels.
    # Off: (1, 0.75, 1.5) took the held-out B crops 1.221 -> 1.131 m at 3 views, but on the
    # steep A rig twin the filled DSM 89.41 -> 87.18 % (grid90 62.83 -> 63.31 %) with densify
    # 2.7x longer (bench/zncc_prior.py --scales, end_to_end_A_rig_steep_{,scales_}s35.json)
    test_scales: tuple[float, ...] | None = None
    precision: str = "auto"
    volume_mb: float | None = 128.0
    view_options: ViewOptions = field(default_factory=ViewOptions)
    # "local" (a Ray instance for this run) or a running cluster's "host:port": the network
    # and the filter run as Ray work (distributed.py); None runs here, in this process.
    ray: str | None = None
    ray_workers: int | None = None  # None: one per ``ray_threads`` CPUs of the cluster
    # torch threads per worker; maps equal a serial run's made with as many torch threads
    ray_threads: int = 1
    # processes on this machine (pool.py), each with cores / workers torch threads; None: one
    # per core (at most 4) on a CPU with four images a worker to do, else 1 (this process)
    workers: int | None = None


@dataclass
class DensifyResult:
    dense: Path
    n_images: int
    computed: list[str]  # network run this time
    reused: list[str]  # outputs already there (skipped; --force redoes)
    no_sources: list[str]  # no source view with parallax: no depth map
    fallback_ranges: list[str]  # depth range borrowed from neighbours
    input_size: dict[str, tuple[int, int]]  # network input (width, height) per image
    mean_valid_photometric: float  # fraction of pixels with a depth, over computed/reused images
    mean_valid_geometric: float
    seconds_per_image: float  # network + writing, mean over computed images
    seconds: float
    device: str


def inference_precision(precision: str, device: str) -> str:
    """``DensifyOptions.precision`` resolved to "fp32" or "bf16" for ``device``."""
    if precision not in ("auto", "fp32", "bf16"):
        raise SdlmvsError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    if precision == "auto":
        from .model.layers import cpu_has_fast_bf16

        return "bf16" if device == "cpu" and cpu_has_fast_bf16() else "fp32"
    return precision


def find_dense_workspace(path: Path) -> Path:
    """The COLMAP dense workspace at ``path`` or ``path/dense`` (undistorted images + sparse/)."""
    path = Path(path)
    for cand in (path / "dense", path):
        if (cand / "sparse").is_dir() and (cand / "images").is_dir():
            if any((cand / "sparse" / f"cameras.{ext}").exists() for ext in ("bin", "txt")):
                return cand
    if not path.exists():
        raise SdlmvsError(f"workspace does not exist: {path}")
    raise SdlmvsError(f"no COLMAP dense workspace (images/ + sparse/) at {path} or {path / 'dense'}; "
                      "run `sdlmvs undistort` or `colmap image_undistorter` first")


def resolve_device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise SdlmvsError("--device cuda requested but CUDA is not available (torch has no GPU here)")
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise SdlmvsError(f"unknown device {device!r}; use auto, cpu or cuda")
    return device


def network_size(width: int, height: int, max_size: int, stride: int) -> tuple[int, int]:
    """Network input (w, h): long side <= max_size, both sides multiples of ``stride``."""
    s = min(1.0, max_size / max(width, height))
    w = max(stride, int(width * s) // stride * stride)
    h = max(stride, int(height * s) // stride * stride)
    return w, h


@dataclass
class _View:
    name: str
    K: np.ndarray  # pixel-centre K at the full undistorted image size
    cam_from_world: np.ndarray  # 4x4
    width: int
    height: int


def _views_from_model(rec) -> dict[str, _View]:
    out = {}
    for img_id in rec.reg_image_ids():
        im = rec.image(img_id)
        cam = rec.camera(im.camera_id)
        if cam.model_name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise SdlmvsError(f"camera of {im.name} is {cam.model_name}, not PINHOLE: the workspace is not "
                              "undistorted (run `sdlmvs undistort` or `colmap image_undistorter`)")
        T = np.eye(4)
        T[:3, :4] = im.cam_from_world().matrix()
        out[im.name] = _View(im.name, colmap_to_centre_K(cam.calibration_matrix()), T, cam.width, cam.height)
    return out


def _read_rgb(path: Path) -> np.ndarray:
    data = np.fromfile(path, dtype=np.uint8)  # np.fromfile + imdecode: non-ASCII paths are fine
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise SdlmvsError(f"cannot read image {path}")
    return img[..., ::-1]


def normals_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame unit normals (H, W, 3) of a depth map (H, W), pixel-centre K.

    n = (dX/dv x dX/du) of the back-projected points, oriented towards the camera (n . X < 0,
    so z <= 0 for surfaces seen from the front). Pixels whose neighbours have no depth get
    the normal facing the camera along the ray; pixels without depth get 0.
    """
    h, w = depth.shape
    d = np.where(depth > 0, depth, np.nan).astype(np.float64)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    X = rays * d[..., None]
    dXdv, dXdu = np.gradient(X, axis=(0, 1)) if min(h, w) > 1 else (np.full_like(X, np.nan),) * 2
    n = np.cross(dXdv, dXdu)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    bad = ~np.isfinite(n).all(-1) | (norm[..., 0] < 1e-12)
    ray_n = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    n[bad] = ray_n[bad]
    flip = np.sum(n * rays, -1) > 0
    n[flip] = -n[flip]
    n[~(depth > 0)] = 0.0
    return n.astype(np.float32)


def geometric_filter(depth: np.ndarray, K: np.ndarray, T: np.ndarray,
                     sources: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                     min_consistent: int, max_reproj_px: float, max_rel_depth: float,
                     seeing: bool = False) -> np.ndarray:
    """Consistency mask (H, W) of a reference depth map against source depth maps.

    depth: (H, W) reference depth, K (pixel-centre, at H x W), T cam_from_world.
    sources: (depth_s, K_s, T_s) with K_s at the source map's own size. A reference pixel is
    consistent with a source when going ref -> source (at the nearest source pixel, using its
    depth) -> ref lands within ``max_reproj_px`` of where it started with a relative depth
    difference below ``max_rel_depth``. Returns pixels consistent with >= ``min_consistent``
    sources, or with ``seeing`` with every source that can see the pixel when fewer can (it
    lands inside the source with no nearer depth there; at least one), as fusion counts them.
    """
    h, w = depth.shape
    valid = depth > 0
    pts = backproject(depth, K, T)
    u0, v0 = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    count = np.zeros((h, w), np.int32)
    can_see = np.zeros((h, w), np.int32)
    for ds, Ks, Ts in sources:
        hs, ws = ds.shape
        us, vs, zs = project(pts, Ks, Ts)
        ui, vi = np.rint(us), np.rint(vs)
        inside = valid & (zs > 0) & (ui >= 0) & (vi >= 0) & (ui < ws) & (vi < hs)
        ui = np.where(inside, ui, 0).astype(np.int64)
        vi = np.where(inside, vi, 0).astype(np.int64)
        dsrc = np.where(inside, ds[vi, ui], 0.0)
        ok = inside & (dsrc > 0)
        # back-project the sampled source pixel with its own depth, then into the reference
        rays = np.stack([ui, vi, np.ones_like(ui)], -1).astype(np.float64) @ np.linalg.inv(Ks).T
        src_world = (rays * dsrc[..., None]) @ invert_rigid(Ts)[:3, :3].T + invert_rigid(Ts)[:3, 3]
        ur, vr, zr = project(src_world, K, T)
        with np.errstate(invalid="ignore", divide="ignore"):
            err = np.hypot(ur - u0, vr - v0)
            rel = np.abs(zr - depth) / depth
        count += (ok & (err < max_reproj_px) & (rel < max_rel_depth)).astype(np.int32)
        if seeing:
            can_see += inside & ((dsrc == 0) | (dsrc >= zs * (1 - max_rel_depth)))
    need = max(1, min(min_consistent, len(sources)))
    return valid & (count >= (np.clip(can_see, 1, need) if seeing else need))


def _paths(stereo: Path, name: str) -> dict[str, Path]:
    return {
        "depth_photometric": stereo / "depth_maps" / f"{name}.photometric.bin",
        "normal_photometric": stereo / "normal_maps" / f"{name}.photometric.bin",
        "confidence": stereo / "confidence_maps" / f"{name}.bin",
        "sigma": stereo / "sigma_maps" / f"{name}.bin",
        "depth_geometric": stereo / "depth_maps" / f"{name}.geometric.bin",
        "normal_geometric": stereo / "normal_maps" / f"{name}.geometric.bin",
    }


_PHOTOMETRIC = ("depth_photometric", "normal_photometric", "confidence", "sigma")
_GEOMETRIC = ("depth_geometric", "normal_geometric")
_MAP_DIRS = ("depth_maps", "normal_maps", "confidence_maps", "sigma_maps")


@dataclass
class DensifyJob:
    """Everything one image's work needs, picklable: the same code runs here or on Ray workers.

    The maps go straight into the workspace (atomic writes, the depth map last); the methods
    return only small summaries, so a worker sends back a few hundred bytes per image.
    """

    dense: Path
    views: dict[str, _View]
    selections: dict[str, ViewSelection]
    max_size: int
    device: str
    weights: str | None
    model: object | None  # a caller-supplied network; None: load_model(weights) in load()
    min_consistent: int
    max_reproj_px: float
    max_rel_depth: float
    precision: str = "fp32"
    volume_mb: float | None = None
    filter_seeing: bool = True
    refine: RefineOptions | None = None
    zncc_weight: float | None = None
    test_passes: int | None = None
    test_scales: tuple[float, ...] | None = None

    @property
    def stereo(self) -> Path:
        return self.dense / "stereo"

    @property
    def shared_dir(self) -> Path:  # what every Ray node must see (distributed.py)
        return self.dense

    def load(self) -> None:
        """Load the network once (a filter-only run never needs it)."""
        from .model.weights import load_model, with_config

        if self.model is None:
            self.model = load_model(self.weights, device=self.device)
        overrides = {k: v for k, v in (("zncc_weight", self.zncc_weight), ("test_passes", self.test_passes),
                                       ("test_scales", self.test_scales)) if v is not None}
        if overrides:
            if getattr(self.model, "config", None) is None:
                raise SdlmvsError(f"{' and '.join(overrides)} need an SDL-MVS network (the model has no config)")
            self.model = with_config(self.model, **overrides)

    def depth(self, name: str) -> dict:
        """Network maps of ``name``; returns the input size (w, h) and the seconds taken."""
        self.load()
        t = time.perf_counter()
        sel = self.selections[name]
        group = [self.views[name]] + [self.views[s] for s in sel.sources]
        depth, conf, sigma, size = _run_network(self.model, self.device, group, self.dense, self.max_size,
                                                (sel.depth_min, sel.depth_max), self.precision, self.volume_mb,
                                                sel.slab, self.refine)
        p = _paths(self.stereo, name)
        # the depth map last: once it exists, the image's other maps do too
        write_array(p["normal_photometric"], normals_from_depth(depth, _map_K(self.views[name], depth.shape)))
        write_array(p["confidence"], conf)
        write_array(p["sigma"], sigma)
        write_array(p["depth_photometric"], depth)
        seconds = time.perf_counter() - t
        logger.debug("densified %s (%dx%d, %d views) in %.1f s", name, *size, len(group), seconds)
        return {"size": size, "seconds": seconds}

    def filter(self, name: str) -> tuple[float, float]:
        """Geometric maps of ``name`` from its own and its sources' photometric depth maps;
        returns the fractions of pixels with a photometric and a geometric depth."""
        p = _paths(self.stereo, name)
        depth = read_array(p["depth_photometric"])
        view = self.views[name]
        K = _map_K(view, depth.shape)
        srcs = []
        for s in self.selections[name].sources:
            ds = read_array(_paths(self.stereo, s)["depth_photometric"])
            srcs.append((ds, _map_K(self.views[s], ds.shape), self.views[s].cam_from_world))
        mask = geometric_filter(depth, K, view.cam_from_world, srcs, self.min_consistent,
                                self.max_reproj_px, self.max_rel_depth, self.filter_seeing)
        geo = np.where(mask, depth, 0.0).astype(np.float32)
        write_array(p["depth_geometric"], geo)
        write_array(p["normal_geometric"], normals_from_depth(geo, K))
        return float(np.mean(depth > 0)), float(mask.mean())

    def valid_fractions(self, name: str) -> tuple[float, float]:
        """As :meth:`filter` returns them, read from the maps already written."""
        p = _paths(self.stereo, name)
        return (float(np.mean(read_array(p["depth_photometric"]) > 0)),
                float(np.mean(read_array(p["depth_geometric"]) > 0)))


def _run_network(model, device: str, views: list[_View], dense: Path, max_size: int,
                 depth_range: tuple[float, float], precision: str = "fp32", volume_mb: float | None = None,
                 slab: tuple | None = None, refine: RefineOptions | None = None):
    """One network call: returns depth, confidence, sigma (h, w) and the input size (w, h)."""
    ref = views[0]
    size = network_size(ref.width, ref.height, max_size, model.stride)
    rgbs = []
    for v in views:
        rgb = _read_rgb(dense / "images" / v.name)
        if rgb.shape[:2] != (v.height, v.width):
            raise SdlmvsError(f"{v.name}: image is {rgb.shape[1]}x{rgb.shape[0]}, model says {v.width}x{v.height}")
        rgbs.append(rgb)
    depth, conf, sigma = infer_depth(model, device, rgbs, [v.K for v in views],
                                     [v.cam_from_world for v in views], size, depth_range, precision, volume_mb,
                                     slab, refine)
    return depth, conf, sigma, size


def infer_depth(model, device: str, rgbs: list[np.ndarray], Ks: list[np.ndarray], Ts: list[np.ndarray],
                size: tuple[int, int], depth_range: tuple[float, float], precision: str = "fp32",
                volume_mb: float | None = None, slab: tuple | None = None, refine: RefineOptions | None = None):
    """Depth, confidence and sigma maps (h, w) of the reference ``rgbs[0]``.

    rgbs: (H_i, W_i, 3) uint8 RGB per view (reference first); Ks: pixel-centre K at each
    image's own size; Ts: 4x4 cam_from_world; size: network input (w, h), multiples of the
    stride; depth_range: (min, max) reference z in metres. Sources whose image x axis points
    against the reference's are turned by 180 degrees first; every view is resized to
    ``size`` and its K follows its own resize factors. Invalid depths are 0. precision:
    "fp32" or "bf16" (autocast; the outputs are float32 either way). volume_mb: the
    network's band budget (``SDLMVS.forward``). slab: the reference's scene slab
    (:class:`~sdlmvs_colmap.views.ViewSelection`): per-pixel depth ranges inside ``depth_range``.
    refine: then sharpen the depth against the same resized images (:mod:`sdlmvs_colmap.refine`).
    """
    import torch

    w, h = size
    rgbs, Ks, Ts = list(rgbs), list(Ks), list(Ts)
    for j in range(1, len(rgbs)):
        # The CNN features are not rotation-equivariant and training views share a heading:
        # a source shot from the opposite flight line is turned to face the reference's way.
        if float(np.dot(Ts[j][0, :3], Ts[0][0, :3])) < 0:
            Ks[j], Ts[j] = rotate_180(Ks[j], Ts[j], rgbs[j].shape[1], rgbs[j].shape[0])
            rgbs[j] = np.ascontiguousarray(rgbs[j][::-1, ::-1])
    imgs = [cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA) for rgb in rgbs]
    Ks = [scale_centre_K(K, w / rgb.shape[1], h / rgb.shape[0]) for K, rgb in zip(Ks, rgbs)]
    images = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float().div(255.0)[None]
    intr = torch.from_numpy(np.stack(Ks)).float()[None]
    cfw = torch.from_numpy(np.stack(Ts)).float()[None]
    if slab is None:
        dmin = torch.tensor([depth_range[0]], dtype=torch.float32)
        dmax = torch.tensor([depth_range[1]], dtype=torch.float32)
    else:
        near, far = slab_depth_range(Ks[0], Ts[0], slab, size, depth_range)
        dmin, dmax = torch.from_numpy(near)[None], torch.from_numpy(far)[None]
    if precision not in ("fp32", "bf16"):
        raise SdlmvsError(f"precision must be fp32 or bf16, got {precision!r}")
    with torch.inference_mode(), torch.autocast(torch.device(device).type, dtype=torch.bfloat16,
                                                enabled=precision == "bf16"):
        out = model(images.to(device), intr.to(device), cfw.to(device), dmin.to(device), dmax.to(device),
                    volume_mb=volume_mb)
    depth = out["depth"][0].float().cpu().numpy()
    conf = out["confidence"][0].float().cpu().numpy()
    sigma = out["sigma"][0].float().cpu().numpy()
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    sigma = sigma.astype(np.float32)
    if refine is not None:
        depth, _ = refine_with_images(depth, sigma, imgs, Ks, Ts, refine)
    return depth, conf.astype(np.float32), sigma


def _map_K(view: _View, shape: tuple[int, int]) -> np.ndarray:
    """Pixel-centre K of ``view`` at a map of shape (h, w): the same scaling COLMAP applies."""
    h, w = shape
    return scale_centre_K(view.K, w / view.width, h / view.height)


def write_config_files(stereo: Path, selections: dict[str, ViewSelection], names: list[str]) -> None:
    """``patch-match.cfg`` (explicit source lists) and ``fusion.cfg`` (images to fuse)."""
    pm = "".join(f"{n}\n{', '.join(selections[n].sources)}\n" for n in names)
    write_text(stereo / "patch-match.cfg", pm)
    write_text(stereo / "fusion.cfg", "".join(f"{n}\n" for n in names))


def _local_workers(opts: DensifyOptions, device: str, model, n_todo: int) -> int:
    """Processes for a run on this machine. "auto" keeps to this process on a GPU, for a
    caller's model (it would be pickled to every worker) and for random-init weights (the
    plumbing tests' tiny runs, where starting workers costs more than it saves)."""
    if opts.workers is not None:
        if opts.workers < 1:
            raise SdlmvsError(f"workers must be at least 1, got {opts.workers}")
        return min(opts.workers, max(n_todo, 1))
    if device != "cpu" or model is not None or opts.weights is None:
        return 1
    from .pool import auto_workers

    return auto_workers(n_todo, bytes_per_worker=3 * 2 ** 30)


def densify(ws: Path, opts: DensifyOptions = DensifyOptions(), model=None) -> DensifyResult:
    """Run SDL-MVS on every image of the dense workspace at ``ws`` (or ``ws/dense``).

    ``model``: an already loaded network (reused across calls); by default
    ``load_model(opts.weights, device)``. Images whose outputs exist are skipped unless
    ``opts.force``. Raises SdlmvsError on a missing or distorted workspace.
    """
    import pycolmap
    from tqdm import tqdm

    from .model.config import SDLMVSConfig
    from .model.weights import weights_checksum

    t0 = time.perf_counter()
    if opts.zncc_weight is not None and not opts.zncc_weight >= 0:
        raise SdlmvsError(f"zncc_weight must be >= 0, got {opts.zncc_weight}")
    if opts.test_passes not in (None, 1, 2, 3, 4):
        raise SdlmvsError(f"test_passes must be 1-4, got {opts.test_passes}")
    if opts.test_scales is not None:
        SDLMVSConfig(test_scales=opts.test_scales)  # its checks, before any work
    dense = find_dense_workspace(ws)
    stereo = dense / "stereo"
    rec = pycolmap.Reconstruction(dense / "sparse")
    views = _views_from_model(rec)
    selections = select_views(rec, dataclasses.replace(opts.view_options, num_views=opts.views))
    device = resolve_device(opts.device)
    precision = inference_precision(opts.precision, device)
    names = sorted(n for n, s in selections.items() if s.sources)
    no_sources = sorted(n for n, s in selections.items() if not s.sources)
    if not names:
        raise SdlmvsError("no image has a source view with enough parallax; nothing to densify")

    weights_used = "caller-supplied model" if model is not None else opts.weights
    settings = {"weights": None if weights_used is None else str(weights_used),
                # the file's checksum too: retrained "default" weights must not reuse old maps
                "weights_sha256": weights_checksum(opts.weights) if model is None else None,
                "views": opts.views, "max_size": opts.max_size, "slab": opts.view_options.slab}
    # None for maps left unrefined, as every workspace before refinement existed
    settings["refine"] = None if opts.refine is None else dataclasses.asdict(opts.refine)
    if precision != "fp32":  # only then: fp32 workspaces of earlier versions stay valid
        settings["precision"] = precision
    if opts.zncc_weight is not None:  # likewise
        settings["zncc_weight"] = opts.zncc_weight
    if opts.test_passes is not None:
        settings["test_passes"] = opts.test_passes
    if opts.test_scales is not None:
        settings["test_scales"] = [float(x) for x in opts.test_scales]
    for sub in _MAP_DIRS:
        sweep_temporaries(stereo / sub)  # leftovers of a killed run
    force = opts.force
    previous = stereo / "densify.json"
    filters = {"min_consistent": opts.min_consistent, "max_reproj_px": opts.max_reproj_px,
               "max_rel_depth": opts.max_rel_depth}
    if opts.filter_seeing:  # a key only when on: masks made without it are refiltered, not kept
        filters["filter_seeing"] = True
    refilter = force
    if not force and previous.exists():
        old = json.loads(previous.read_text())
        refilter = {k: old.get(k) for k in filters} != filters  # new thresholds: redo every mask
        if {k: old.get(k) for k in settings} != settings:
            # maps made with other settings must not be mixed with new ones
            logger.info("densify settings changed since the last run (%s); recomputing every image",
                        {k: old.get(k) for k in settings})
            force = True
    todo = [n for n in names if force or not all(_paths(stereo, n)[k].exists() for k in _PHOTOMETRIC)]
    reused = [n for n in names if n not in todo]
    job = DensifyJob(dense=dense, views=views, selections=selections, max_size=opts.max_size,
                     device=device, weights=opts.weights, model=model, min_consistent=opts.min_consistent,
                     max_reproj_px=opts.max_reproj_px, max_rel_depth=opts.max_rel_depth, precision=precision,
                     volume_mb=opts.volume_mb, filter_seeing=opts.filter_seeing, refine=opts.refine,
                     zncc_weight=opts.zncc_weight, test_passes=opts.test_passes, test_scales=opts.test_scales)
    to_filter = [n for n in names if refilter or n in todo or any(s in todo for s in selections[n].sources)
                 or not all(_paths(stereo, n)[k].exists() for k in _GEOMETRIC)]
    workers = 1 if opts.ray else _local_workers(opts, device, model, len(todo))
    if opts.ray or workers > 1:
        tasks = [("depth", n, ()) for n in todo]
        tasks += [("filter", n, tuple(("depth", s) for s in [n, *selections[n].sources] if s in todo))
                  for n in to_filter]
        if opts.ray:
            from .distributed import RayOptions, run_job

            done = run_job(job, tasks, RayOptions(address=opts.ray, workers=opts.ray_workers,
                                                  threads=opts.ray_threads))
        else:
            from .pool import cpu_cores, run_local

            threads = max(1, cpu_cores() // workers)
            logger.info("densify on %d local processes x %d threads", workers, threads)
            with tqdm(total=len(tasks), desc="densify", unit="task", disable=None) as bar:
                done = run_local(job, tasks, workers, threads, bar)
        depth_done, filtered = done.get("depth", {}), done.get("filter", {})
        for sub in _MAP_DIRS:
            sweep_temporaries(stereo / sub)  # what a (restarted) Ray worker killed mid-write left behind
    else:
        depth_done = {name: job.depth(name) for name in tqdm(todo, desc="densify", unit="img", disable=None)}
        # Maps are read per reference (not all kept in memory), so memory stays flat with many images.
        filtered = {name: job.filter(name) for name in to_filter}
    if reused:
        logger.info("%d images already densified, skipped (use --force to redo)", len(reused))
    input_size = {n: tuple(depth_done[n]["size"]) for n in todo}
    net_seconds = [depth_done[n]["seconds"] for n in todo]
    valid = {n: filtered[n] if n in filtered else job.valid_fractions(n) for n in names}
    valid_photo = [valid[n][0] for n in names]
    valid_geo = [valid[n][1] for n in names]
    write_config_files(stereo, selections, names)

    fallback = sorted(n for n, s in selections.items() if s.fallback)
    result = DensifyResult(
        dense=dense, n_images=len(views), computed=todo, reused=reused, no_sources=no_sources,
        fallback_ranges=fallback, input_size=input_size,
        mean_valid_photometric=float(np.mean(valid_photo)),
        mean_valid_geometric=float(np.mean(valid_geo)),
        seconds_per_image=float(np.mean(net_seconds)) if net_seconds else 0.0,
        seconds=time.perf_counter() - t0, device=device)
    write_json(stereo / "densify.json", {
        **settings, "device": device, **filters,
        "images": {n: {"sources": selections[n].sources, "depth_range": [selections[n].depth_min,
                                                                          selections[n].depth_max],
                       "slab": selections[n].slab, "fallback_range": selections[n].fallback} for n in names},
        "no_sources": no_sources})
    logger.info("densified %d images (%d computed, %d reused) in %.1f s; %.0f%% pixels kept by the "
                "geometric filter", len(names), len(todo), len(reused), result.seconds,
                100 * result.mean_valid_geometric)
    return result
