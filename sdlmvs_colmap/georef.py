"""Georegistration of an SfM model to EXIF GPS: world frame = UTM minus an integer offset.

Why not a plain least-squares similarity (``estimate_sim3d``) of camera centres to GPS:
consumer GPS altitude drifts by tens of metres over a flight, and camera centres of a
survey flight are nearly coplanar, so the fit happily tilts the model to follow the drift
(a measured real case: 46 degrees). Here the vertical is taken from the images instead:

1. ``up`` in the SfM frame = normal of the dominant ground plane of the sparse points
   (RANSAC), oriented towards the cameras (the mean viewing direction when points are few),
   refined to the normal of the camera plane when the flight spans one (see estimate_up).
2. The model is levelled (``up`` -> +z), then a 2-D similarity (scale, heading, E/N shift)
   is fitted to the horizontal GPS positions with RANSAC, rejecting bad fixes.
3. The vertical shift is a trimmed mean of the altitude differences over all fixes, so
   drift only moves the model up or down by its typical value, never tilts it.
4. Checks on the result (ground tilt, camera off-nadir angle, residuals) go into
   ``georef.json`` and warnings.

Conventions: UTM coordinates (E, N, Z) in metres, Z = GPS altitude; local world = UTM - offset
with an integer offset [E0, N0, Z0].
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import logger
from .atomic import write_json
from .errors import SdlmvsError
from .images import GpsFix


@dataclass
class GeorefOptions:
    """Options of :func:`georegister`.

    ``max_error_m``: RANSAC inlier threshold on the horizontal GPS residual (consumer GPS
    scatters by metres). ``min_inlier_ratio``: below this fraction of inlying fixes the
    registration is refused and the model stays in COLMAP's frame. ``max_tilt_deg``: the
    largest acceptable ground tilt after levelling (a failed ground-plane fit shows here).
    """

    max_error_m: float = 5.0
    min_images: int = 3
    min_inlier_ratio: float = 0.5
    max_tilt_deg: float = 10.0
    ransac_trials: int = 2000
    seed: int = 0


@dataclass
class Georef:
    """What ``WS/georef.json`` records. ``crs`` is None when the model is in COLMAP's frame."""

    crs: str | None
    offset: list[int] = field(default_factory=lambda: [0, 0, 0])
    method: str = "none"
    residual_m: float | None = None  # RMS horizontal residual of the inlying fixes
    details: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"crs": self.crs, "offset": list(self.offset), "method": self.method,
                "residual_m": self.residual_m, **self.details}


def write_georef(path: Path, georef: Georef) -> None:
    write_json(path, georef.to_json())


def read_georef(path: Path) -> Georef:
    """Read ``georef.json``; a missing file means the COLMAP frame."""
    path = Path(path)
    if not path.exists():
        return Georef(crs=None, method="none")
    try:
        d = json.loads(path.read_text())
        crs, offset = d.pop("crs"), [int(v) for v in d.pop("offset", [0, 0, 0])]
        return Georef(crs, offset, d.pop("method", "none"), d.pop("residual_m", None), d)
    except (ValueError, KeyError, TypeError) as e:
        raise SdlmvsError(f"{path}: not a valid georef.json ({e})") from None


def utm_epsg(lat: float, lon: float) -> int:
    """EPSG code of the WGS84 UTM zone containing (lat, lon): 326zz north, 327zz south."""
    if not -80.0 <= lat <= 84.0:
        raise SdlmvsError(f"latitude {lat} is outside the UTM range (-80..84)")
    zone = int(math.floor((lon + 180.0) / 6.0)) % 60 + 1
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:  # Norway's widened zone 32V
        zone = 32
    elif 72.0 <= lat < 84.0 and lon >= 0.0:  # Svalbard
        zone = 31 if lon < 9.0 else 33 if lon < 21.0 else 35 if lon < 33.0 else 37 if lon < 42.0 else zone
    return (32600 if lat >= 0.0 else 32700) + zone


def gps_to_utm(fixes: list[GpsFix], epsg: int) -> np.ndarray:
    """(n, 3) UTM (E, N, altitude) of GPS fixes; a missing altitude is NaN."""
    from pyproj import Transformer

    tr = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    lon = np.array([f.lon for f in fixes])
    lat = np.array([f.lat for f in fixes])
    e, n = tr.transform(lon, lat)
    z = np.array([np.nan if f.alt is None else f.alt for f in fixes])
    return np.stack([e, n, z], 1)


def _rotation_to_z(up: np.ndarray) -> np.ndarray:
    """Rotation matrix taking the unit vector ``up`` to +z (minimal rotation)."""
    up = up / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(up, z), float(up @ z)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def fit_plane_ransac(points: np.ndarray, threshold: float, trials: int = 500, seed: int = 0):
    """Dominant plane of (n, 3) points: returns (unit normal, point on plane, inlier mask)."""
    rng = np.random.default_rng(seed)
    n = len(points)
    best = None
    for _ in range(trials):
        a, b, c = points[rng.choice(n, 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-12:
            continue
        inl = np.abs((points - a) @ (normal / norm)) < threshold
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None or best.sum() < 3:
        raise SdlmvsError("cannot fit a ground plane to the sparse points (degenerate geometry)")
    centre = points[best].mean(0)
    normal = np.linalg.svd(points[best] - centre)[2][2]
    return normal, centre, best


def estimate_up(centres: np.ndarray, view_dirs: np.ndarray, points: np.ndarray | None, seed: int = 0,
                max_disagreement_deg: float = 10.0, flatness: float = 0.01):
    """The world 'up' direction of an SfM model, from the reconstruction only (no GPS).

    centres, view_dirs: (n, 3) camera centres and optical axes (world frame).
    points: (m, 3) sparse points or None. Returns (unit up, how).

    The rough up is the ground-plane normal (RANSAC on the points, oriented towards the
    cameras), or the reversed mean viewing direction when points are few. When the cameras
    span a plane (a survey flown at constant altitude, several lines) and its normal agrees
    with the rough up within ``max_disagreement_deg``, the camera plane's normal is used:
    SfM places cameras more precisely than it places a sloping ground.
    """
    mean_view = view_dirs.mean(0)
    if points is not None and len(points) >= 30:
        scale = float(np.median(np.linalg.norm(points - centres.mean(0), axis=1)))
        up, centre, _ = fit_plane_ransac(points, 0.01 * scale, seed=seed)
        # The cameras are above the ground: orient the normal towards them.
        if float(np.mean((centres - centre) @ up)) < 0:
            up = -up
        how = "ground-plane"
    elif np.linalg.norm(mean_view) > 1e-6:
        up, how = -mean_view / np.linalg.norm(mean_view), "viewing-direction"
    else:
        raise SdlmvsError("cannot tell up from down: too few sparse points and no common viewing direction")
    if len(centres) >= 4:
        _, sv, vt = np.linalg.svd(centres - centres.mean(0))
        flat = sv[1] > 0.2 * sv[0] and sv[2] < flatness * sv[1]
        normal = vt[2] if vt[2] @ up > 0 else -vt[2]
        if flat and np.degrees(np.arccos(min(1.0, float(normal @ up)))) < max_disagreement_deg:
            return normal, "camera-plane"
    return up, how


def _similarity_2d(src: np.ndarray, dst: np.ndarray):
    """Least-squares 2-D similarity dst ~ s R src + t (Umeyama). Returns (s, R 2x2, t)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.diag([1.0, np.sign(np.linalg.det(u @ vt))])
    R = u @ d @ vt
    var = (a ** 2).sum() / len(src)
    s = float(np.trace(np.diag(sig) @ d) / var) if var > 0 else 1.0
    return s, R, md - s * R @ ms


def _robust_mean(r: np.ndarray) -> float:
    """Mean of the values within 3 robust sigmas (MAD, at least 0.5 m) of the median."""
    med = float(np.median(r))
    sigma = max(1.4826 * float(np.median(np.abs(r - med))), 0.5)
    return float(np.mean(r[np.abs(r - med) <= 3 * sigma]))


@dataclass
class GeorefFit:
    """new = scale * R @ old + t, with per-fix inlier flags and residuals."""

    scale: float
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    horizontal_residual: np.ndarray  # (n,) metres
    vertical_residual: np.ndarray  # (n,) metres, NaN without altitude


def fit_georef(centres: np.ndarray, targets: np.ndarray, up: np.ndarray,
               opts: GeorefOptions = GeorefOptions()) -> GeorefFit:
    """Robust similarity from SfM camera centres (n, 3) to local UTM targets (n, 3).

    The vertical comes from ``up`` (SfM frame); GPS fixes only set the horizontal similarity
    (RANSAC over 2-point samples, then least squares on the inliers) and the vertical shift
    (trimmed mean over the fixes with an altitude). Target altitudes may be NaN.
    """
    n = len(centres)
    if n < max(2, opts.min_images):
        raise SdlmvsError(f"need GPS for at least {max(2, opts.min_images)} registered images, have {n}")
    R0 = _rotation_to_z(up)
    lev = centres @ R0.T
    src, dst = lev[:, :2], targets[:, :2]

    def residuals(s, R2, t2):
        return np.linalg.norm(src @ (s * R2).T + t2 - dst, axis=1)

    rng = np.random.default_rng(opts.seed)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    if len(pairs) > opts.ransac_trials:
        idx = rng.choice(len(pairs), opts.ransac_trials, replace=False)
        pairs = [pairs[k] for k in sorted(idx)]
    best_key, best_inl = None, None
    for i, j in pairs:
        if np.linalg.norm(src[i] - src[j]) < 1e-9:
            continue
        res = residuals(*_similarity_2d(src[[i, j]], dst[[i, j]]))
        inl = res < opts.max_error_m
        key = (int(inl.sum()), -float(np.minimum(res, opts.max_error_m).sum()))
        if best_key is None or key > best_key:
            best_key, best_inl = key, inl
    if best_inl is None or best_inl.sum() < 2:
        raise SdlmvsError("GPS positions do not fit the SfM model (no consistent pair of fixes)")
    inl = best_inl
    for _ in range(3):  # refine: least squares on inliers, recompute inliers
        s, R2, t2 = _similarity_2d(src[inl], dst[inl])
        res = residuals(s, R2, t2)
        new = res < opts.max_error_m
        if new.sum() < 2 or np.array_equal(new, inl):
            break
        inl = new
    R = np.eye(3)
    R[:2, :2] = R2
    R = R @ R0
    z_model = s * lev[:, 2]
    # All altitudes vote: a horizontal outlier says nothing about its altitude, and the
    # trimmed mean ignores wild values.
    has_alt = np.isfinite(targets[:, 2])
    tz = _robust_mean(targets[has_alt, 2] - z_model[has_alt]) if has_alt.any() else 0.0
    t = np.array([t2[0], t2[1], tz])
    vres = targets[:, 2] - (z_model + tz)
    return GeorefFit(s, R, t, inl, res, vres)


def georegister(rec, gps: dict[str, GpsFix], opts: GeorefOptions = GeorefOptions()) -> Georef:
    """Move a ``pycolmap.Reconstruction`` into UTM - offset using EXIF GPS, in place.

    ``gps`` maps image names to fixes. Returns the :class:`Georef` to store. When there is no
    usable GPS, or the fit fails its checks, the model is left untouched in COLMAP's frame and
    the returned Georef (crs None) says why.
    """
    import pycolmap

    images = [im for im in rec.images.values() if im.has_pose and im.name in gps]
    if len(images) < opts.min_images:
        why = "no EXIF GPS" if not images else f"EXIF GPS for only {len(images)} registered images"
        logger.info("model left in COLMAP's frame (%s)", why)
        return Georef(crs=None, method="none", details={"reason": why})
    fixes = [gps[im.name] for im in images]
    epsg = utm_epsg(float(np.median([f.lat for f in fixes])), float(np.median([f.lon for f in fixes])))
    utm = gps_to_utm(fixes, epsg)
    offset = [int(round(float(np.median(utm[:, 0])))), int(round(float(np.median(utm[:, 1])))), 0]
    targets = utm - np.array(offset, dtype=np.float64)

    centres = np.array([im.projection_center() for im in images])
    view_dirs = np.array([im.viewing_direction() for im in images])
    points = np.array([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else None
    up, up_how = estimate_up(centres, view_dirs, points, opts.seed)
    try:
        fit = fit_georef(centres, targets, up, opts)
    except SdlmvsError as e:
        logger.warning("georegistration failed, model left in COLMAP's frame: %s", e)
        return Georef(crs=None, method="none", details={"reason": str(e)})
    names = [im.name for im in images]
    ratio = float(fit.inliers.mean())
    new_points = None if points is None else points @ (fit.scale * fit.R).T + fit.t
    new_views = view_dirs @ fit.R.T
    off_nadir = np.degrees(np.arccos(np.clip(-new_views[:, 2], -1.0, 1.0)))
    tilt = 0.0
    if new_points is not None and len(new_points) >= 30:
        scale = float(np.median(np.linalg.norm(new_points - new_points.mean(0), axis=1)))
        normal = fit_plane_ransac(new_points, 0.01 * scale, seed=opts.seed)[0]
        tilt = float(np.degrees(np.arccos(min(1.0, abs(normal[2])))))
    vres = fit.vertical_residual[np.isfinite(fit.vertical_residual)]
    details = {
        "epsg": epsg,
        "n_gps": len(images),
        "n_inliers": int(fit.inliers.sum()),
        "outliers": [nm for nm, ok in zip(names, fit.inliers) if not ok],
        "scale": fit.scale,
        "up_from": up_how,
        "ground_tilt_deg": tilt,
        "median_off_nadir_deg": float(np.median(off_nadir)),
        "gps_altitude_spread_m": float(np.ptp(vres)) if len(vres) else None,
        "vertical_residual_m": float(np.median(np.abs(vres))) if len(vres) else None,
        "vertical_datum": "GPS altitude (trimmed mean over all fixes)" if len(vres) else "none: no GPS altitude",
    }
    if ratio < opts.min_inlier_ratio or tilt > opts.max_tilt_deg:
        why = (f"only {fit.inliers.sum()} of {len(images)} GPS fixes agree with the model"
               if ratio < opts.min_inlier_ratio else f"ground tilted {tilt:.1f} deg after levelling")
        logger.warning("georegistration rejected, model left in COLMAP's frame: %s", why)
        return Georef(crs=None, method="none", details={"reason": why, **details})
    rec.transform(pycolmap.Sim3d(fit.scale, pycolmap.Rotation3d(fit.R), fit.t))
    residual = float(np.sqrt(np.mean(fit.horizontal_residual[fit.inliers] ** 2)))
    if details["outliers"]:
        logger.warning("ignored %d GPS fixes off by more than %.1f m: %s", len(details["outliers"]),
                       opts.max_error_m, ", ".join(details["outliers"]))
    if details["gps_altitude_spread_m"] and details["gps_altitude_spread_m"] > 2 * opts.max_error_m:
        logger.warning("GPS altitudes disagree with the model by up to %.1f m (drift); the model was "
                       "levelled from the images and shifted by their typical offset", details["gps_altitude_spread_m"])
    logger.info("georegistered to EPSG:%d with %d/%d GPS fixes, horizontal RMS %.2f m", epsg,
                fit.inliers.sum(), len(images), residual)
    return Georef(crs=f"EPSG:{epsg}", offset=offset, method="gps-ransac-2d-levelled",
                  residual_m=residual, details=details)
