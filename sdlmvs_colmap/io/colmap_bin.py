"""COLMAP dense-map ``.bin`` files (depth, normal and our confidence maps).

Layout (COLMAP ``mvs/mat.h``): an ASCII header ``W&H&C&`` followed by little-endian float32
values stored **channel-planar**: value (c, row, col) is at index ``c*W*H + row*W + col``.
Depth maps have C = 1 (camera z, <= 0 invalid); normal maps C = 3 (camera frame, unit,
pointing towards the camera).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..errors import SdlmvsError


def read_array(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP ``.bin`` map as (H, W) for one channel or (H, W, C)."""
    path = Path(path)
    data = path.read_bytes()
    try:
        # The header is three '&'-terminated integers; the float data follows the third '&'.
        first = data.index(b"&")
        second = data.index(b"&", first + 1)
        third = data.index(b"&", second + 1)
        w, h, c = (int(x) for x in data[:third].split(b"&"))
    except ValueError:
        raise SdlmvsError(f"{path}: not a COLMAP .bin map (bad header)") from None
    arr = np.frombuffer(data, dtype="<f4", offset=third + 1)
    if arr.size != w * h * c:
        raise SdlmvsError(f"{path}: truncated COLMAP .bin map ({arr.size} of {w * h * c} values)")
    arr = arr.reshape(c, h, w).transpose(1, 2, 0)
    return np.ascontiguousarray(arr[..., 0] if c == 1 else arr)


def write_array(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write (H, W) or (H, W, C) as a COLMAP ``.bin`` map, atomically."""
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3:
        raise ValueError(f"expected (H, W) or (H, W, C), got shape {a.shape}")
    h, w, c = a.shape
    header = f"{w}&{h}&{c}&".encode("ascii")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(np.ascontiguousarray(a.transpose(2, 0, 1)).tobytes())
