"""Reading a dense workspace written by ``densify`` (or by ``colmap image_undistorter``).

Layout (see docs/DEVELOPING.md, "Dense workspace")::

    WS/georef.json                          {"crs": "EPSG:326xx" | null, "offset": [E0, N0, Z0], ...}
    WS/dense/sparse/                        PINHOLE cameras; frame = georef frame (UTM - offset)
    WS/dense/images/<name>
    WS/dense/stereo/depth_maps/<name>.{geometric|photometric}.bin
    WS/dense/stereo/normal_maps/<name>.{geometric|photometric}.bin
    WS/dense/stereo/confidence_maps/<name>.bin      network confidence, 0..1
    WS/dense/stereo/sigma_maps/<name>.bin           DHD sigma of the last stage, metres

Conventions: :class:`DenseView` holds ``K`` in the **pixel-centre** convention at the image
resolution (converted from COLMAP's corner-origin K here, once) and ``cam_from_world`` as a
4x4 world->camera matrix with OpenCV axes. Maps may be smaller than their image; use
:meth:`DenseView.K_at` for the K of a map.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import logger
from .errors import SdlmvsError
from .geometry import camera_centre, colmap_to_centre_K, scale_centre_K
from .io.colmap_bin import read_array

DEPTH_TYPES = ("geometric", "photometric")


@dataclass(frozen=True)
class Georef:
    """World frame of the workspace: ``crs`` coordinates = local coordinates + ``offset``.

    ``frame``: "crs" (real coordinates), "local-levelled" (z up, COLMAP's scale, no CRS) or
    "colmap" (COLMAP's arbitrary frame)."""

    crs: str | None
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    frame: str = "colmap"

    @property
    def levelled(self) -> bool:
        return self.frame in ("crs", "local-levelled")

    @property
    def epsg(self) -> int | None:
        if self.crs and self.crs.upper().startswith("EPSG:"):
            return int(self.crs.split(":", 1)[1])
        return None


@dataclass(frozen=True)
class DenseView:
    """One undistorted image of the workspace.

    ``K`` (3, 3) pixel-centre convention at ``width`` x ``height``; ``cam_from_world`` (4, 4).
    """

    name: str
    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int

    @property
    def centre(self) -> np.ndarray:
        """Camera centre (3,) in the world frame."""
        return camera_centre(self.cam_from_world)

    def K_at(self, width: int, height: int) -> np.ndarray:
        """Pixel-centre K of a map of ``width`` x ``height`` covering the whole image."""
        if (width, height) == (self.width, self.height):
            return self.K.copy()
        return scale_centre_K(self.K, width / self.width, height / self.height)


@dataclass
class DenseWorkspace:
    """A dense workspace: ``dense`` folder, its views (those with a depth map) and georef."""

    dense: Path
    views: list[DenseView]
    georef: Georef
    depth_type: str

    @property
    def stereo(self) -> Path:
        return self.dense / "stereo"

    def depth_path(self, view: DenseView) -> Path:
        return self.stereo / "depth_maps" / f"{view.name}.{self.depth_type}.bin"

    def read_depth(self, view: DenseView) -> np.ndarray:
        """Depth map (h, w) float32, camera z in metres; invalid pixels (<= 0, NaN) are 0."""
        depth = read_array(self.depth_path(view))
        if depth.ndim != 2:
            raise SdlmvsError(f"{self.depth_path(view)}: a depth map must have one channel")
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        return depth

    def _read_optional(self, path: Path, shape: tuple[int, ...]) -> np.ndarray | None:
        if not path.exists():
            return None
        arr = read_array(path)
        if arr.shape != shape:
            logger.warning("%s: shape %s does not match its depth map %s; ignored", path, arr.shape, shape)
            return None
        return arr

    def read_normal(self, view: DenseView, shape: tuple[int, int]) -> np.ndarray | None:
        """Normal map (h, w, 3) in the camera frame, or None when absent or mis-sized."""
        path = self.stereo / "normal_maps" / f"{view.name}.{self.depth_type}.bin"
        return self._read_optional(path, (*shape, 3))

    def read_confidence(self, view: DenseView, shape: tuple[int, int]) -> np.ndarray | None:
        """Network confidence (h, w) in [0, 1], or None when absent or mis-sized."""
        return self._read_optional(self.stereo / "confidence_maps" / f"{view.name}.bin", shape)

    def read_sigma(self, view: DenseView, shape: tuple[int, int]) -> np.ndarray | None:
        """DHD sigma (h, w) in metres of camera depth, or None when absent or mis-sized."""
        return self._read_optional(self.stereo / "sigma_maps" / f"{view.name}.bin", shape)

    def read_image(self, view: DenseView, shape: tuple[int, int] | None = None) -> np.ndarray:
        """RGB image (h, w, 3) uint8, resized (area filter) to ``shape`` = (h, w) if given.

        A missing or unreadable image gives mid-grey, with a warning: colour is cosmetic.
        """
        import cv2

        path = self.dense / "images" / view.name
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.exists() else None
        h, w = shape if shape is not None else (view.height, view.width)
        if bgr is None:
            logger.warning("%s: image missing or unreadable; points get grey", path)
            return np.full((h, w, 3), 128, np.uint8)
        if bgr.shape[:2] != (h, w):
            bgr = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(bgr[..., ::-1])


def find_dense_dir(path: str | Path) -> Path:
    """``WS`` or ``WS/dense`` -> the dense folder; SdlmvsError when neither layout matches."""
    path = Path(path)
    for cand in (path / "dense", path):
        if (cand / "sparse").is_dir() and (cand / "stereo").is_dir():
            return cand
    raise SdlmvsError(f"{path}: not a dense workspace (expected dense/sparse and dense/stereo); run densify first")


def read_georef(ws_root: Path) -> Georef:
    """``WS/georef.json`` -> :class:`Georef`; a missing file means an unreferenced model."""
    path = ws_root / "georef.json"
    if not path.exists():
        return Georef(crs=None)
    try:
        data = json.loads(path.read_text())
        offset = np.asarray(data.get("offset") or [0, 0, 0], dtype=np.float64).reshape(3)
        crs = data.get("crs")
        frame = data.get("frame") or ("crs" if crs else "colmap")
    except (ValueError, TypeError) as e:
        raise SdlmvsError(f"{path}: malformed georef.json ({e})") from None
    return Georef(crs=crs, offset=offset, frame=frame)


def open_workspace(path: str | Path, depth_type: str = "auto", filtered: bool = False) -> DenseWorkspace:
    """Open ``WS`` or ``WS/dense``; keep the views that have a depth map of ``depth_type``.

    ``depth_type``: "geometric", "photometric" or "auto". "auto" is geometric when any
    exists, except in an SDL-MVS workspace (``stereo/densify.json``) read for fusion: there
    the geometric maps are the photometric ones masked by the same multi-view check that
    fusion makes, and checking twice drops a third of the surface (bench/end_to_end.py),
    so fusion reads the photometric maps. ``filtered=True`` (consumers without their own
    check, e.g. TSDF integration) keeps geometric.
    Views without a depth map are skipped with a warning (as COLMAP's stereo_fusion does).
    """
    import pycolmap

    dense = find_dense_dir(path)
    georef = read_georef(dense.parent if dense.name == "dense" else dense)
    try:
        rec = pycolmap.Reconstruction(str(dense / "sparse"))
    except Exception as e:  # pycolmap raises a bare RuntimeError/ValueError on bad models
        raise SdlmvsError(f"{dense / 'sparse'}: cannot read the COLMAP model ({e})") from None
    if depth_type not in ("auto", *DEPTH_TYPES):
        raise SdlmvsError(f"depth type must be auto, geometric or photometric, not {depth_type!r}")
    depth_dir = dense / "stereo" / "depth_maps"
    if depth_type == "auto":
        ours = (dense / "stereo" / "densify.json").exists() and not filtered
        depth_type = "geometric" if not ours and any(depth_dir.glob("*.geometric.bin")) else "photometric"

    views: list[DenseView] = []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        cam = image.camera
        if cam.model.name != "PINHOLE":
            raise SdlmvsError(f"{dense / 'sparse'}: camera {cam.camera_id} is {cam.model.name}; "
                              "a dense workspace needs undistorted PINHOLE cameras")
        T = np.eye(4)
        T[:3] = image.cam_from_world().matrix()
        view = DenseView(name=image.name, K=colmap_to_centre_K(cam.calibration_matrix()),
                         cam_from_world=T, width=int(cam.width), height=int(cam.height))
        if (depth_dir / f"{view.name}.{depth_type}.bin").exists():
            views.append(view)
        else:
            logger.warning("%s: no %s depth map; skipped", view.name, depth_type)
    if not views:
        raise SdlmvsError(f"{depth_dir}: no {depth_type} depth maps for the images of the model")
    views.sort(key=lambda v: v.name)
    return DenseWorkspace(dense=dense, views=views, georef=georef, depth_type=depth_type)
