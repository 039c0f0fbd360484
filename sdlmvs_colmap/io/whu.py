"""WHU-MVS / LuoJia-MVS datasets: camera files, uint16 depth PNGs, pair.txt and sample lists.

On disk (both datasets)::

    <root>/index.txt                         scene (WHU) or strip (LuoJia) names
    <root>/pair.txt                          N, then N blocks "ref count src src ..."
    <root>/Images/<scene>/<view>/<name>.png  RGB
    <root>/Cams/<scene>/<view>/<name>.txt    camera file
    <root>/Depths/<scene>/<view>/<name>.png  uint16, metres x 64, 0 = invalid

Camera files are 30 whitespace tokens: ``extrinsic``, a 4x4 **camera->world** matrix whose
camera axes are x right, **y up, z backwards** (photogrammetric), ``f x0 y0`` (pixels),
``depth_min depth_max depth_interval`` (metres), ``index 0 0 0 0 width height``.
This module converts to the package convention once, here: OpenCV axes (R_cw_opencv =
R diag(1, -1, -1)), ``cam_from_world`` = inverse of [R_opencv | C], and
``K = [[f, 0, x0], [0, f, y0], [0, 0, 1]]``, whose integer pixel indices are pixel centres
(MVSNet style) -- the package's pixel-centre convention, so K needs no shift.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import logger
from ..atomic import atomic_path, write_text
from ..errors import SdlmvsError
from ..geometry import invert_rigid

DEPTH_SCALE = 64.0                        # stored value = metres x 64
MAX_DEPTH = 65535 / DEPTH_SCALE           # largest storable depth, metres
_FLIP_YZ = np.diag([1.0, -1.0, -1.0])     # photogrammetric <-> OpenCV camera axes
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


@dataclass
class WhuCamera:
    """One camera of a WHU/LuoJia sample, in the package conventions.

    K: (3, 3) pixel-centre intrinsics. cam_from_world: (4, 4) world->camera, OpenCV axes.
    depth_min, depth_max, depth_interval: camera z range and plane spacing, metres.
    width, height: image size in pixels. index: the image index written in the file.
    """

    K: np.ndarray
    cam_from_world: np.ndarray
    depth_min: float
    depth_max: float
    depth_interval: float
    width: int
    height: int
    index: int = 0


def read_camera(path: str | os.PathLike) -> WhuCamera:
    """Read a WHU/LuoJia camera file; malformed -> SdlmvsError naming the file and token."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise SdlmvsError(f"{path}: cannot read camera file ({e.strerror})") from None
    tokens = []  # (line number, token)
    for lineno, line in enumerate(text.splitlines(), 1):
        tokens += [(lineno, tok) for tok in line.split()]
    if not tokens or tokens[0][1].lower() != "extrinsic":
        where = f"line {tokens[0][0]}" if tokens else "empty file"
        raise SdlmvsError(f"{path}: {where}: expected 'extrinsic' at the start of a WHU camera file")
    if len(tokens) < 30:
        raise SdlmvsError(f"{path}: camera file has {len(tokens) - 1} numbers after 'extrinsic', expected 29")

    def number(i):
        lineno, tok = tokens[i]
        try:
            v = float(tok)
        except ValueError:
            raise SdlmvsError(f"{path}: line {lineno}: token {i + 1} '{tok}' is not a number") from None
        if not np.isfinite(v):
            raise SdlmvsError(f"{path}: line {lineno}: token {i + 1} '{tok}' is not finite")
        return v

    vals = [number(i) for i in range(1, 30)]
    world_from_cam = np.array(vals[:16]).reshape(4, 4)
    R = world_from_cam[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise SdlmvsError(f"{path}: line {tokens[1][0]}: extrinsic rotation is not a proper rotation")
    f, x0, y0, dmin, dmax, dint = vals[16:22]
    index, width, height = vals[22], vals[27], vals[28]
    if f <= 0:
        raise SdlmvsError(f"{path}: line {tokens[17][0]}: focal length {f} must be positive")
    if not (0 <= dmin < dmax) or dint <= 0:
        raise SdlmvsError(f"{path}: line {tokens[20][0]}: bad depth range {dmin} {dmax} {dint}")
    if width <= 0 or height <= 0 or width != int(width) or height != int(height):
        raise SdlmvsError(f"{path}: line {tokens[28][0]}: bad image size {width} x {height}")
    world_from_cam_cv = np.eye(4)
    world_from_cam_cv[:3, :3] = R @ _FLIP_YZ
    world_from_cam_cv[:3, 3] = world_from_cam[:3, 3]
    K = np.array([[f, 0.0, x0], [0.0, f, y0], [0.0, 0.0, 1.0]])
    return WhuCamera(K=K, cam_from_world=invert_rigid(world_from_cam_cv), depth_min=dmin,
                     depth_max=dmax, depth_interval=dint, width=int(width), height=int(height),
                     index=int(index))


def write_camera(path: str | os.PathLike, cam: WhuCamera) -> None:
    """Write ``cam`` as a WHU camera file (camera->world, y up / z back), atomically."""
    K = np.asarray(cam.K, np.float64)
    if abs(K[0, 0] - K[1, 1]) > 1e-9 * K[0, 0] or abs(K[0, 1]) > 1e-12:
        raise SdlmvsError("WHU camera files hold one focal length and no skew: fx must equal fy")
    world_from_cam = invert_rigid(np.asarray(cam.cam_from_world, np.float64))
    world_from_cam[:3, :3] = world_from_cam[:3, :3] @ _FLIP_YZ
    world_from_cam[3] = (0, 0, 0, 1)
    rows = "\n".join(" ".join(repr(float(v)) for v in row) for row in world_from_cam)
    text = (f"extrinsic\n{rows}\n\n"
            f"{float(K[0, 0])!r} {float(K[0, 2])!r} {float(K[1, 2])!r}\n\n"
            f"{float(cam.depth_min)!r} {float(cam.depth_max)!r} {float(cam.depth_interval)!r}\n"
            f"{int(cam.index)} 0 0 0 0 {int(cam.width)} {int(cam.height)}\n")
    write_text(path, text)


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """Read a uint16 depth PNG as (H, W) float32 metres (value / 64; 0 = invalid)."""
    import cv2

    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SdlmvsError(f"{path}: cannot read depth image")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise SdlmvsError(f"{path}: depth PNG must be single-channel uint16, got {img.dtype} "
                          f"with shape {img.shape}")
    return img.astype(np.float32) / DEPTH_SCALE


def write_depth(path: str | os.PathLike, depth: np.ndarray) -> None:
    """Write (H, W) metres as a uint16 PNG (round(metres x 64)); <= 0 or NaN -> 0 (invalid)."""
    import cv2

    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise SdlmvsError(f"{path}: depth must be (H, W), got shape {d.shape}")
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    if d.max(initial=0) > MAX_DEPTH:
        raise SdlmvsError(f"{path}: depth {d.max():.1f} m exceeds the uint16 x 1/64 range "
                          f"({MAX_DEPTH:.1f} m)")
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.rint(d * DEPTH_SCALE).astype(np.uint16)):
            raise SdlmvsError(f"{path}: cannot write depth PNG")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as (H, W, 3) uint8 RGB."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise SdlmvsError(f"{path}: cannot read image")
    return img[..., ::-1].copy()


def write_image(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write (H, W, 3) uint8 RGB atomically (format from the suffix)."""
    import cv2

    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(np.asarray(rgb)[..., ::-1])):
            raise SdlmvsError(f"{path}: cannot write image")


def read_pairs(path: str | os.PathLike) -> dict[int, list[int]]:
    """Read pair.txt: {ref_view_id: [source ids in file order]}."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise SdlmvsError(f"{path}: cannot read pair file ({e.strerror})") from None
    tokens = [(n, t) for n, line in enumerate(lines, 1) for t in line.split()]
    pos = 0

    def integer(what):
        nonlocal pos
        if pos >= len(tokens):
            raise SdlmvsError(f"{path}: ends early, expected {what}")
        lineno, tok = tokens[pos]
        pos += 1
        try:
            return int(tok)
        except ValueError:
            raise SdlmvsError(f"{path}: line {lineno}: expected {what}, got '{tok}'") from None

    n = integer("the number of views")
    pairs = {}
    for _ in range(n):
        ref = integer("a reference view id")
        count = integer("a source count")
        pairs[ref] = [integer("a source view id") for _ in range(count)]
    return pairs


def write_pairs(path: str | os.PathLike, pairs: dict[int, list[int]]) -> None:
    """Write pair.txt in the WHU layout (no scores)."""
    lines = [str(len(pairs))]
    for ref, srcs in pairs.items():
        lines.append(" ".join(str(v) for v in [ref, len(srcs), *srcs]))
    write_text(path, "\n".join(lines) + "\n")


@dataclass
class WhuSample:
    """One training/test sample: a name seen from a reference view and its sources.

    ``images``, ``cams`` and ``depths`` are ordered reference first; ``depths[0]`` is the
    ground truth of the reference (the others may be absent on disk, e.g. test sets).
    """

    scene: str
    name: str
    views: list[int]
    images: list[Path]
    cams: list[Path]
    depths: list[Path]

    @property
    def depth(self) -> Path:
        return self.depths[0]


def list_samples(root: str | os.PathLike, n_views: int = 5) -> list[WhuSample]:
    """All samples of a WHU-MVS or LuoJia-MVS root with ``n_views`` views (ref + sources).

    With fewer views than pair.txt lists, the first sources in file order are used (for
    3 views: the first two). A name lacking an image or camera in some view folder is skipped
    with a warning.
    """
    root = Path(root)
    if n_views < 2:
        raise SdlmvsError(f"n_views must be at least 2, got {n_views}")
    for f in ("index.txt", "pair.txt"):
        if not (root / f).is_file():
            raise SdlmvsError(f"{root}: not a WHU/LuoJia dataset root (no {f})")
    scenes = (root / "index.txt").read_text(encoding="utf-8", errors="replace").split()
    pairs = read_pairs(root / "pair.txt")
    for ref, srcs in pairs.items():
        if len(srcs) < n_views - 1:
            raise SdlmvsError(f"{root / 'pair.txt'}: view {ref} has {len(srcs)} sources, "
                              f"{n_views} views need {n_views - 1}")
    samples = []
    for scene in scenes:
        img_dir = root / "Images" / scene
        if not img_dir.is_dir():
            logger.warning("%s: scene listed in index.txt has no image folder, skipped", img_dir)
            continue
        for ref, srcs in pairs.items():
            views = [ref, *srcs[: n_views - 1]]
            ref_dir = img_dir / str(ref)
            if not ref_dir.is_dir():
                logger.warning("%s: missing view folder, skipped", ref_dir)
                continue
            for img in sorted(p for p in ref_dir.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES):
                name = img.stem
                images = [_find_image(img_dir / str(v), name) for v in views]
                cams = [root / "Cams" / scene / str(v) / f"{name}.txt" for v in views]
                if any(p is None for p in images) or not all(c.is_file() for c in cams):
                    bad = [v for v, p, c in zip(views, images, cams) if p is None or not c.is_file()]
                    logger.warning("%s/%s: image or camera missing in views %s, skipped", scene, name, bad)
                    continue
                depths = [root / "Depths" / scene / str(v) / f"{name}.png" for v in views]
                samples.append(WhuSample(scene=scene, name=name, views=views, images=images,
                                         cams=cams, depths=depths))
    return samples


def _find_image(folder: Path, name: str) -> Path | None:
    for suffix in _IMAGE_SUFFIXES:
        p = folder / f"{name}{suffix}"
        if p.is_file():
            return p
    return None
