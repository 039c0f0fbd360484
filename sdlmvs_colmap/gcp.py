"""Ground control points in OpenDroneMap's ``gcp_list.txt`` format, and their SfM positions.

File format (ODM's): the first non-empty line is the CRS, as a proj string
(``+proj=utm +zone=11 +datum=WGS84 +units=m +no_defs``), ``EPSG:nnnn`` or ``WGS84 UTM 11N``;
every further line is ``geo_x geo_y geo_z image_x image_y image_name [gcp_name]``, one
observation of a point in one photo (pixel coordinates in the original photo, origin at its
top-left corner), fields separated by blanks or tabs. ``#`` starts a comment. Lines with the
same ``gcp_name`` (or, unnamed, the same coordinates) are one point.

A geographic CRS (EPSG:4326) is accepted: its points are moved to their UTM zone, since the
products need metres.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import logger
from .errors import SdlmvsError

_UTM_SHORT = re.compile(r"^\s*WGS\s*-?\s*84\s+UTM\s+(\d{1,2})\s*([NS])\s*$", re.IGNORECASE)


@dataclass
class GroundControlPoint:
    """One surveyed point: CRS coordinates (x, y, z) and its pixel observations."""

    name: str
    xyz: np.ndarray  # (3,) in the file's CRS (after a geographic CRS: in its UTM zone)
    observations: list[tuple[str, float, float]] = field(default_factory=list)  # (image, x, y)


@dataclass
class GcpSet:
    """The points of one ``gcp_list.txt`` and the CRS they are in (as pyproj reads it)."""

    crs: str  # "EPSG:nnnn" when the CRS has a code, else its WKT
    points: list[GroundControlPoint]

    def names(self) -> list[str]:
        return [p.name for p in self.points]


def parse_crs(text: str) -> str:
    """A CRS line of gcp_list.txt -> "EPSG:nnnn" (or WKT when it matches no code).

    Raises SdlmvsError for anything pyproj cannot read."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    m = _UTM_SHORT.match(text)
    if m:
        zone = int(m.group(1))
        if not 1 <= zone <= 60:
            raise SdlmvsError(f"UTM zone {zone} is out of range (1..60) in CRS line {text!r}")
        return f"EPSG:{(32600 if m.group(2).upper() == 'N' else 32700) + zone}"
    try:
        crs = CRS.from_user_input(text.strip())
    except CRSError:
        raise SdlmvsError(f"cannot read the CRS line {text.strip()!r} (expected a proj string, "
                          "EPSG:nnnn or 'WGS84 UTM 11N')") from None
    # A proj string never names its EPSG code; 70 % is pyproj's default confidence for a match.
    code = crs.to_epsg(min_confidence=70)
    return f"EPSG:{code}" if code else crs.to_wkt()


def read_gcp_file(path: Path) -> GcpSet:
    """Parse an ODM ``gcp_list.txt``; every problem names its file and line."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except FileNotFoundError:
        raise SdlmvsError(f"GCP file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SdlmvsError(f"cannot read GCP file {path}: {e}") from None
    body = [(i + 1, ln.split("#", 1)[0].strip()) for i, ln in enumerate(lines)]
    body = [(n, ln) for n, ln in body if ln]
    if not body:
        raise SdlmvsError(f"{path}: empty GCP file (the first line must be the CRS)")
    crs_line, crs_text = body[0]
    try:
        crs = parse_crs(crs_text)
    except SdlmvsError as e:
        raise SdlmvsError(f"{path}:{crs_line}: {e}") from None
    points: dict[str, GroundControlPoint] = {}
    for n, ln in body[1:]:
        f = ln.split()
        if len(f) < 6:
            raise SdlmvsError(f"{path}:{n}: expected 'geo_x geo_y geo_z image_x image_y image_name [gcp_name]', "
                              f"got {len(f)} fields")
        try:
            gx, gy, gz, ix, iy = (float(v) for v in f[:5])
        except ValueError:
            raise SdlmvsError(f"{path}:{n}: the first five fields must be numbers, got {' '.join(f[:5])!r}") from None
        if not all(np.isfinite([gx, gy, gz, ix, iy])) or ix < 0 or iy < 0:
            raise SdlmvsError(f"{path}:{n}: coordinates must be finite and pixel coordinates non-negative")
        name = f[6] if len(f) > 6 else f"{gx:.3f}_{gy:.3f}_{gz:.3f}"
        p = points.setdefault(name, GroundControlPoint(name, np.array([gx, gy, gz])))
        if np.abs(p.xyz - [gx, gy, gz]).max() > 1e-6:
            raise SdlmvsError(f"{path}:{n}: GCP {name!r} has other coordinates than on an earlier line")
        p.observations.append((f[5], ix, iy))
    if not points:
        raise SdlmvsError(f"{path}: no GCP lines after the CRS line")
    return _to_metres(GcpSet(crs, list(points.values())))


def load_gcps(path: Path | None, checkpoints=()) -> GcpSet | None:
    """The GCP file of a run (None without one); checkpoints need one."""
    if path is None:
        if checkpoints:
            raise SdlmvsError("checkpoints need a GCP file (--gcp)")
        return None
    return read_gcp_file(path)


def _to_metres(gcps: GcpSet) -> GcpSet:
    """Geographic GCPs (lon, lat, h) -> their UTM zone; projected ones are returned as they are."""
    from pyproj import CRS, Transformer

    crs = CRS.from_user_input(gcps.crs)
    if not crs.is_geographic:
        if crs.axis_info and crs.axis_info[0].unit_name not in ("metre", "meter"):
            raise SdlmvsError(f"GCP CRS {gcps.crs} is not in metres ({crs.axis_info[0].unit_name})")
        return gcps
    from .georef import utm_epsg

    lon = float(np.median([p.xyz[0] for p in gcps.points]))
    lat = float(np.median([p.xyz[1] for p in gcps.points]))
    epsg = utm_epsg(lat, lon)
    tr = Transformer.from_crs(crs, f"EPSG:{epsg}", always_xy=True)
    for p in gcps.points:
        e, n = tr.transform(p.xyz[0], p.xyz[1])
        p.xyz = np.array([e, n, p.xyz[2]])
    logger.info("GCPs given in geographic coordinates: moved to EPSG:%d", epsg)
    return GcpSet(f"EPSG:{epsg}", gcps.points)


@dataclass
class TriangulatedGcp:
    """A GCP placed in the SfM model from its observations."""

    name: str
    xyz_model: np.ndarray  # (3,) in the model's frame
    cov_per_px2: np.ndarray  # (3, 3) its covariance in model units^2 for 1 px of marking noise
    reprojection_px: float  # RMS over the used observations
    n_used: int
    dropped: list[str]  # images whose observation was unusable (unregistered, off by > max_px)


def triangulate_gcps(rec, gcps: GcpSet, max_reprojection_px: float = 8.0) -> tuple[list[TriangulatedGcp], list[str]]:
    """Intersect each GCP's viewing rays in the model (``pycolmap.Reconstruction``).

    Rays come from COLMAP's own camera model (distortion included). The least-squares
    intersection is refined by dropping observations off by more than
    ``max_reprojection_px`` (a mis-click) and repeating. Returns the placed points and the
    names of GCPs that could not be placed (fewer than 2 usable observations), with a warning.
    """
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    placed, failed = [], []
    for p in gcps.points:
        obs = [(nm, x, y) for nm, x, y in p.observations if nm in by_name]
        dropped = [nm for nm, _, _ in p.observations if nm not in by_name]
        X = None
        while len(obs) >= 2:
            X, cov = _intersect([by_name[nm] for nm, _, _ in obs], np.array([[x, y] for _, x, y in obs]))
            err = np.array([_reprojection(by_name[nm], X, x, y) for nm, x, y in obs])
            worst = int(np.argmax(err))
            if err[worst] <= max_reprojection_px:
                break
            dropped.append(obs.pop(worst)[0])
            X = None
        if X is None:
            failed.append(p.name)
            logger.warning("GCP %s: fewer than 2 usable observations in registered images; not used", p.name)
            continue
        placed.append(TriangulatedGcp(p.name, X, cov, float(np.sqrt(np.mean(err ** 2))), len(obs), dropped))
    return placed, failed


def _intersect(images, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point closest to the rays of pixels ``xy`` (n, 2) in ``images``, each ray weighted by
    its precision across (distance x angle of one pixel), and the point's covariance for
    1 px of noise: a narrow baseline shows up as a large vertical variance."""
    rays = []
    for im, (x, y) in zip(images, xy):
        R = im.cam_from_world().rotation.matrix()
        d = R.T @ np.append(im.camera.cam_from_img(np.array([[x, y]]))[0], 1.0)
        rays.append((np.asarray(im.projection_center()), d / np.linalg.norm(d), im.camera.mean_focal_length()))
    X = None
    for _ in range(2):  # the weights need the distances: once unweighted, once weighted
        A, b = np.zeros((3, 3)), np.zeros(3)
        for c, d, f in rays:
            w = 1.0 if X is None else (f / max(np.linalg.norm(X - c), 1e-9)) ** 2
            P = w * (np.eye(3) - np.outer(d, d))
            A += P
            b += P @ c
        X = np.linalg.solve(A, b)
    return X, np.linalg.inv(A)


def _reprojection(im, X: np.ndarray, x: float, y: float) -> float:
    T = im.cam_from_world()
    pc = T.rotation.matrix() @ X + T.translation
    if pc[2] <= 0:
        return float("inf")
    uv = im.camera.img_from_cam(pc[None])[0]
    return float(np.hypot(uv[0] - x, uv[1] - y))
