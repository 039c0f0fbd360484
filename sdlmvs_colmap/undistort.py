"""``WS/sparse`` -> COLMAP dense workspace ``WS/dense`` (undistorted PINHOLE images + model).

Thin wrapper over ``pycolmap.undistort_images``: the result is what ``colmap
image_undistorter`` writes (images/, sparse/, stereo/ with patch-match.cfg and fusion.cfg),
at most ``max_size`` pixels on the long side. The folder is built beside the target and moved
into place, so ``WS/dense`` is either the old workspace or a complete new one.
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from . import logger
from .atomic import write_json
from .errors import SdlmvsError
from .sfm import replace_dir


@dataclass
class UndistortOptions:
    """``max_size``: long side of the undistorted images in pixels (-1: keep the full size).
    ``force``: rebuild even when ``WS/dense`` already holds a workspace of that size made from
    the current sparse model (rebuilding deletes its depth maps)."""

    max_size: int = 1600
    force: bool = False


@dataclass
class UndistortResult:
    dense: Path
    n_images: int
    image_size: tuple[int, int]  # largest (width, height) of the undistorted images
    reused: bool  # True when an existing workspace of the same size was kept
    seconds: float


def _marker(dense: Path) -> Path:
    return dense / "undistort.json"


def undistort(ws: Path, opts: UndistortOptions = UndistortOptions()) -> UndistortResult:
    """Undistort the model in ``ws/sparse`` with images ``ws/images`` into ``ws/dense``."""
    import pycolmap

    ws = Path(ws)
    sparse, images, dense = ws / "sparse", ws / "images", ws / "dense"
    if not (sparse / "cameras.bin").exists() and not (sparse / "cameras.txt").exists():
        raise SdlmvsError(f"no sparse model in {sparse} (run `sdlmvs sfm` first)")
    if not images.is_dir():
        raise SdlmvsError(f"no image folder {images}")
    t0 = time.perf_counter()
    # The marker ties the dense workspace to the sparse model it came from and its size.
    stamp = {"max_size": opts.max_size, "source": str(sparse), "sparse_signature": _signature(sparse)}
    if dense.exists() and not opts.force and _marker(dense).exists():
        if json.loads(_marker(dense).read_text()) == stamp:
            rec = pycolmap.Reconstruction(dense / "sparse")
            logger.info("%s already holds an undistorted workspace (max size %d); kept", dense, opts.max_size)
            return UndistortResult(dense, rec.num_reg_images(), _largest(rec), True, time.perf_counter() - t0)
    tmp = ws / ".dense.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    uopts = pycolmap.UndistortCameraOptions()
    uopts.max_image_size = opts.max_size
    logger.info("undistorting into %s (max size %d)", dense, opts.max_size)
    pycolmap.undistort_images(tmp, sparse, images, output_type="COLMAP", undistort_options=uopts)
    rec = pycolmap.Reconstruction(tmp / "sparse")
    write_json(_marker(tmp), stamp)
    replace_dir(tmp, dense)
    res = UndistortResult(dense, rec.num_reg_images(), _largest(rec), False, time.perf_counter() - t0)
    logger.info("undistorted %d images (up to %dx%d) in %.1f s", res.n_images, *res.image_size, res.seconds)
    return res


def _signature(sparse: Path) -> list:
    """(name, size, mtime) of the model files: changes whenever sfm rewrites the model."""
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in sorted(sparse.iterdir()) if p.is_file()]


def _largest(rec) -> tuple[int, int]:
    return max(((c.width, c.height) for c in rec.cameras.values()), key=lambda wh: wh[0] * wh[1])
