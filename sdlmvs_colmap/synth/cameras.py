"""Aerial camera poses in the town frame (x east, y north, z up), OpenCV camera axes."""
from __future__ import annotations

import numpy as np


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrix of the axis-angle vector ``w`` (radians)."""
    w = np.asarray(w, np.float64)
    a = np.linalg.norm(w)
    if a < 1e-15:
        return np.eye(3)
    k = w / a
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def aerial_camera(centre, heading_deg: float, tilt_deg: float = 0.0, tilt_dir_deg: float = 0.0,
                  jitter: np.ndarray | None = None) -> np.ndarray:
    """``cam_from_world`` (4, 4) of an aerial camera at ``centre`` (3,).

    ``heading_deg`` is the compass direction (clockwise from north, +y) the top of the image
    points to. Nadir (tilt 0): camera z looks down, x points right of the heading, y back.
    ``tilt_deg`` tilts the optical axis away from nadir towards ``heading + tilt_dir_deg``
    (0 = forward, 90 = right). ``jitter`` (3,) is a small extra rotation (axis-angle, radians)
    in the camera frame: attitude noise.
    """
    h = np.radians(heading_deg)
    forward = np.array([np.sin(h), np.cos(h), 0.0])
    right = np.array([np.cos(h), -np.sin(h), 0.0])
    td = h + np.radians(tilt_dir_deg)
    tilt_to = np.array([np.sin(td), np.cos(td), 0.0])
    t = np.radians(tilt_deg)
    z = np.cos(t) * np.array([0.0, 0.0, -1.0]) + np.sin(t) * tilt_to
    x = right - np.dot(right, z) * z
    if np.linalg.norm(x) < 1e-9:  # tilted exactly towards the right: fall back on forward
        x = np.cross(forward, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    if jitter is not None:
        R = rotation_from_vector(jitter) @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(centre, np.float64)
    return T


def pinhole_K(f: float, width: int, height: int) -> np.ndarray:
    """Pixel-centre intrinsics with the principal point at the image centre ((W-1)/2, (H-1)/2)."""
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


def ground_footprint(K: np.ndarray, T: np.ndarray, width: int, height: int) -> np.ndarray:
    """(4, 2) x, y where the rays of the image corners meet the plane z = 0.

    A ray at or above the horizon is cut off at five times the camera height.
    """
    R, t = T[:3, :3], T[:3, 3]
    c = -R.T @ t
    pts = []
    for u, v in ((0, 0), (width - 1, 0), (width - 1, height - 1), (0, height - 1)):
        d = R.T @ np.linalg.solve(K, [u, v, 1.0])
        s = -c[2] / d[2] if d[2] < -1e-6 else 5 * c[2] / np.linalg.norm(d[:2])
        pts.append((c + s * d)[:2])
    return np.array(pts)
