"""Georegistration: the SfM model's pose in the world, from every reliable source, jointly.

The model is moved by one similarity ``world = s R x + t`` (world = CRS minus an integer
offset). Nothing assumes level ground. The sources, each a block of residuals with its own
a-priori sigma and a variance factor re-estimated from its residuals (so a drifting GPS
altitude weighs what it is worth, whatever the photos claim):

* ``gps_h``: horizontal GPS positions (RANSAC with an adaptive threshold drops wild fixes);
* ``gps_v``: GPS altitudes, with an offset-plus-linear-drift-in-time error model for a
  plain receiver (consumer altitude wanders by tens of metres in one flight);
* ``gimbal``: DJI XMP GimbalPitch/Roll: world "down" seen in each camera (gravity from the
  gimbal IMU; the magnetometer yaw is not used);
* ``nadir``: without XMP, a camera that looks within ``nadir_max_deg`` of straight down is
  taken to look straight down, with a sigma from the cameras' own scatter (a nadir survey's
  viewing directions are an estimate of the vertical);
* ``baro``: XMP RelativeAltitude, barometric heights with an unknown zero;
* ``plane``: "the cameras flew at one altitude", used only when the camera centres are
  planar and that plane agrees with the other sources (a terrain-following mission fails
  the test and is not levelled on its camera plane);
* ``gcp``: ground control points triangulated in the model (``gcp.py``); checkpoints are
  held out and only reported.

Sources that only *could* tilt the model wrongly are gated: the GPS altitudes enter the
tilt only if their tilt agrees (chi-square, 99 %) with the fit without them (a Hausman
test); otherwise they set the vertical offset alone. With no usable GPS and no GCPs, the
model is levelled (attitude sources, else the ground plane) and left at COLMAP's scale in
a local frame, marked ``crs: null, frame: local-levelled``.

What pycolmap 4.2 offers, and how it is used: ``PosePrior`` holds a position with covariance
(WGS84 or Cartesian) and a gravity vector; ``IncrementalPipelineOptions.use_prior_position``
and ``create_pose_prior_bundle_adjuster`` align the model to the priors and add
position-prior costs to bundle adjustment, but no gravity cost, so with metre-grade
altitudes the tilt of a nadir block is whatever the altitudes say (about 1 deg for 4 m
noise over 200 m); ``run_gravity_refinement`` refines gravity priors from relative rotations
for the global mapper. Hence the similarity here, and COLMAP's pose-prior BA only after it
and only for survey-grade positions (``pose_prior_bundle_adjustment``), where it also
corrects the model's shape.

Conventions: world axes x east, y north, z up, metres; ``R_i`` are cam_from_model rotations
(OpenCV camera axes); gravity vectors are world "down" (0, 0, -1) seen in the camera frame.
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
from .images import CaptureMeta, GpsFix

CHI2_2DOF_99 = 9.21
DOWN = np.array([0.0, 0.0, -1.0])


@dataclass
class GeorefOptions:
    """Options of :func:`georegister` (metres and degrees).

    ``max_error_m``: upper bound of the adaptive RANSAC threshold on horizontal GPS
    residuals (the threshold is 3 robust sigmas of the best hypothesis, at least
    ``min_error_m``). ``min_inlier_ratio``: below this share of inlying fixes the GPS is not
    used. A-priori sigmas (``sigma_*``) apply where the photos state no accuracy; each
    source's variance factor is then estimated from the data.
    """

    max_error_m: float = 25.0
    min_error_m: float = 0.3
    min_images: int = 3
    min_inlier_ratio: float = 0.5  # LMedS's breakdown point: with more wild fixes it cannot tell
    ransac_trials: int = 2000
    sigma_gps_h: float = 2.0
    sigma_gps_v: float = 5.0
    sigma_gimbal_deg: float = 1.0
    sigma_nadir_deg: float = 2.0
    nadir_max_deg: float = 12.0
    sigma_baro: float = 0.5
    sigma_plane: float = 0.5
    sigma_gcp: float = 0.05
    max_gcp_reprojection_px: float = 8.0
    checkpoints: tuple[str, ...] = ()
    pose_prior_ba: bool = True  # survey-grade GPS: COLMAP's pose-prior BA after the similarity
    # The projected CRS for GPS ("EPSG:32631"); None: the UTM zone of the photos' median fix.
    # Split-merge sets the whole flight's zone, so blocks on both sides of a zone border share it.
    crs: str | None = None
    pose_prior_ba_max_sigma: float = 0.1
    seed: int = 0


@dataclass
class Georef:
    """What ``WS/georef.json`` records. ``crs`` is None when the model is not in real
    coordinates (``details["frame"]`` says whether it is levelled or COLMAP's own)."""

    crs: str | None
    offset: list[int] = field(default_factory=lambda: [0, 0, 0])
    method: str = "none"
    residual_m: float | None = None  # RMS horizontal residual of the inlying GPS fixes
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


def gps_to_utm(fixes: list[GpsFix], epsg: int | str) -> np.ndarray:
    """(n, 3) projected (E, N, altitude) of GPS fixes in ``epsg`` (a code or any CRS string);
    a missing altitude is NaN."""
    from pyproj import Transformer

    crs = f"EPSG:{epsg}" if isinstance(epsg, int) else epsg
    tr = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    lon = np.array([f.lon for f in fixes])
    lat = np.array([f.lat for f in fixes])
    e, n = tr.transform(lon, lat)
    z = np.array([np.nan if f.alt is None else f.alt for f in fixes])
    return np.stack([e, n, z], 1)


def rotation_to_z(up: np.ndarray) -> np.ndarray:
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
    normal = np.linalg.svd(points[best] - centre, full_matrices=False)[2][2]  # (n, 3): no n x n U
    return normal, centre, best


def gimbal_axes(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """World (E, N, U) directions of the OpenCV camera axes x, y, z (rows) of DJI gimbal angles.

    Our reading of DJI's convention, in the order of a 3-axis gimbal's motors: yaw (clockwise
    from north) turns the heading, roll turns the camera about the heading axis (right side
    down positive), pitch tilts the optical axis about the camera's x axis (-90 = nadir, image
    top towards the yaw). Unlike yaw-pitch-roll Euler angles this stays regular at nadir,
    where DJI reports roll ~ 0 and yaw = heading.
    """
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    f = np.array([np.sin(y), np.cos(y), 0.0])
    right = np.array([np.cos(y), -np.sin(y), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    x = np.cos(r) * right - np.sin(r) * up
    u2 = np.cos(r) * up + np.sin(r) * right
    z = np.cos(p) * f + np.sin(p) * u2
    return np.stack([x, np.cross(z, x), z])


def gimbal_angles(axes: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`gimbal_axes`: (yaw, pitch, roll) degrees of camera axes (rows x, y, z;
    i.e. a cam_from_world rotation)."""
    x, z = axes[0], axes[2]
    roll = math.asin(float(np.clip(-x[2], -1, 1)))
    h = np.array([x[0], x[1], 0.0]) / max(1e-12, math.hypot(x[0], x[1]))
    yaw = math.atan2(-h[1], h[0])
    f = np.array([math.sin(yaw), math.cos(yaw), 0.0])
    u2 = math.cos(roll) * np.array([0.0, 0.0, 1.0]) + math.sin(roll) * h
    pitch = math.atan2(float(z @ u2), float(z @ f))
    return math.degrees(yaw) % 360.0, math.degrees(pitch), math.degrees(roll)


def gimbal_gravity(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """World down (0, 0, -1) in the OpenCV frame of a camera with DJI gimbal angles (only
    pitch and roll reach it: the gimbal IMU's gravity, not the magnetometer's yaw)."""
    return gimbal_axes(yaw_deg, pitch_deg, roll_deg) @ DOWN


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


def similarity_3d(src: np.ndarray, dst: np.ndarray):
    """Least-squares 3-D similarity dst ~ s R src + t (Umeyama). Returns (s, R 3x3, t)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    R = u @ d @ vt
    var = (a ** 2).sum() / len(src)
    s = float(np.trace(np.diag(sig) @ d) / var) if var > 0 else 1.0
    return s, R, md - s * R @ ms


def _robust_mean(r: np.ndarray) -> float:
    """Mean of the values within 3 robust sigmas (MAD, at least 0.5 m) of the median."""
    med = float(np.median(r))
    sigma = max(1.4826 * float(np.median(np.abs(r - med))), 0.5)
    return float(np.mean(r[np.abs(r - med) <= 3 * sigma]))


def _rotvec(w: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(w).as_matrix()


# --------------------------------------------------------------------------- observations


@dataclass
class Observations:
    """Per registered image (n) and per GCP (m), in the model frame and the world frame.

    centres (n, 3) and R (n, 3, 3) cam_from_model; gps (n, 3) world targets (NaN missing)
    with sigma (n, 3); gravity (n, 3) measured world-down in each camera (NaN: none);
    rel_alt (n,) barometric heights (NaN); tau (n,) capture time scaled to [-1, 1];
    gcp_model / gcp_world (m, 3) with names.
    """

    names: list[str]
    centres: np.ndarray
    R: np.ndarray
    gps: np.ndarray
    gps_sigma: np.ndarray
    gps_rtk: bool
    gravity: np.ndarray
    rel_alt: np.ndarray
    tau: np.ndarray
    gcp_names: list[str] = field(default_factory=list)
    gcp_model: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    gcp_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    gcp_cov_px2: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))  # model units^2 per px^2
    gcp_pixel_sigma: float = 1.0

    @property
    def view_dirs(self) -> np.ndarray:
        return self.R[:, 2, :]  # optical axes in the model frame


# --------------------------------------------------------------------------- the joint fit


@dataclass
class Fit:
    """new = scale * R @ old + t, and what the fit says about itself."""

    scale: float
    R: np.ndarray
    t: np.ndarray
    extras: dict[str, float]
    sources: dict[str, dict]  # per source: n, sigma (estimated), residual RMS per axis
    tilt_cov: np.ndarray  # (2, 2) rad^2: rotation about world x (east) and y (north)

    @property
    def tilt_sigma_deg(self) -> float:
        return float(np.degrees(np.sqrt(max(0.0, np.trace(self.tilt_cov)))))

    def apply(self, x: np.ndarray) -> np.ndarray:
        return x @ (self.scale * self.R).T + self.t


class _Problem:
    """Residual blocks of the active sources over parameters [w(3), log s, t(3), extras]."""

    def __init__(self, obs: Observations, opts: GeorefOptions, R0, s0, t0, active: set[str],
                 gps_inliers: np.ndarray, nadir: np.ndarray, datum: str):
        self.obs, self.opts, self.R0, self.s0, self.t0 = obs, opts, R0, s0, t0
        self.active, self.inl, self.nadir, self.datum = active, gps_inliers, nadir, datum
        self.extras = []
        if "gps_v" in active:
            if datum != "gps_v":
                self.extras.append("gps_v_offset")
            if not obs.gps_rtk and np.isfinite(obs.gps[:, 2]).sum() >= 8:
                self.extras.append("gps_v_drift")
        if "baro" in active:
            self.extras.append("baro_offset")
        if "plane" in active:
            self.extras.append("plane_z")
        self.factor = {k: 1.0 for k in active}
        if "gcp" in active:
            # Each GCP's world covariance: its triangulation (at the first similarity) plus the
            # survey's own sigma; residuals are whitened with it.
            Rs = s0 * R0
            cov = (obs.gcp_pixel_sigma ** 2 * np.einsum("ij,njk,lk->nil", Rs, obs.gcp_cov_px2, Rs)
                   + opts.sigma_gcp ** 2 * np.eye(3))
            self.gcp_whiten = np.linalg.inv(np.linalg.cholesky(cov))
            self.gcp_sigma = np.sqrt(np.einsum("nii->ni", cov))

    def unpack(self, p):
        R = _rotvec(p[:3]) @ self.R0
        s = self.s0 * math.exp(p[3])
        t = self.t0 + p[4:7]
        return s, R, t, dict(zip(self.extras, p[7:]))

    def raw_blocks(self, p) -> dict[str, tuple[np.ndarray, np.ndarray, int]]:
        """Per source: (residuals in metres or unit-vector differences ~ radians, their
        a-priori sigmas, components per observation)."""
        o, opts = self.obs, self.opts
        s, R, t, ex = self.unpack(p)
        C = o.centres @ (s * R).T + t
        out = {}
        if "gps_h" in self.active:
            out["gps_h"] = ((C - o.gps)[self.inl, :2].ravel(), o.gps_sigma[self.inl, :2].ravel(), 2)
        if "gps_v" in self.active:
            ok = np.isfinite(o.gps[:, 2])
            dz = C[ok, 2] + ex.get("gps_v_offset", 0.0) + ex.get("gps_v_drift", 0.0) * o.tau[ok] - o.gps[ok, 2]
            out["gps_v"] = (dz, o.gps_sigma[ok, 2], 1)
        if "gimbal" in self.active or "nadir" in self.active:
            pred = np.einsum("nij,j->ni", o.R, R.T @ DOWN)
            if "gimbal" in self.active:
                ok = np.isfinite(o.gravity[:, 0])
                d = (pred[ok] - o.gravity[ok]).ravel()
                out["gimbal"] = (d, np.full(len(d), math.radians(opts.sigma_gimbal_deg)), 3)
            if "nadir" in self.active:
                d = (pred[self.nadir] - [0.0, 0.0, 1.0]).ravel()
                out["nadir"] = (d, np.full(len(d), math.radians(opts.sigma_nadir_deg)), 3)
        if "baro" in self.active:
            ok = np.isfinite(o.rel_alt)
            d = C[ok, 2] - o.rel_alt[ok] - ex["baro_offset"]
            out["baro"] = (d, np.full(len(d), opts.sigma_baro), 1)
        if "plane" in self.active:
            d = C[:, 2] - ex["plane_z"]
            out["plane"] = (d, np.full(len(d), opts.sigma_plane), 1)
        if "gcp" in self.active:
            d = (o.gcp_model @ (s * R).T + t - o.gcp_world).ravel()
            out["gcp"] = (d, self.gcp_sigma.ravel(), 3)
        return out

    def blocks(self, p) -> dict[str, np.ndarray]:
        """Residuals of each source divided by their a-priori sigmas."""
        raw = self.raw_blocks(p)
        out = {k: r / sg for k, (r, sg, _) in raw.items()}
        if "gcp" in out:  # full covariance: whiten instead of dividing
            out["gcp"] = np.einsum("nij,nj->ni", self.gcp_whiten, raw["gcp"][0].reshape(-1, 3)).ravel()
        if self.datum == "none":  # nothing fixes the height: keep t_z where it started
            out["_tz"] = np.array([p[6] / 1e-3])
        return out

    def residuals(self, p) -> np.ndarray:
        b = self.blocks(p)
        return np.concatenate([v / self.factor.get(k, 1.0) for k, v in b.items()])

    def solve(self, iterations: int = 5):
        from scipy.optimize import least_squares

        p = np.zeros(7 + len(self.extras))
        if "baro_offset" in self.extras:
            p[7 + self.extras.index("baro_offset")] = _robust_mean(
                (self.obs.centres @ (self.s0 * self.R0).T + self.t0)[:, 2][np.isfinite(self.obs.rel_alt)]
                - self.obs.rel_alt[np.isfinite(self.obs.rel_alt)])
        if "plane_z" in self.extras:
            p[7 + self.extras.index("plane_z")] = float(np.median(
                (self.obs.centres @ (self.s0 * self.R0).T + self.t0)[:, 2]))
        n_par = len(p)
        for _ in range(iterations):
            res = least_squares(self.residuals, p, loss="huber", f_scale=2.5, x_scale="jac")
            p = res.x
            # Variance factors: robust RMS of each source's normalised residuals, with its
            # share of the parameters taken off its redundancy.
            b = self.blocks(p)
            m_total = sum(len(v) for k, v in b.items() if k != "_tz")
            for k, v in b.items():
                if k == "_tz" or len(v) == 0:
                    continue
                dof = max(1.0, len(v) - n_par * len(v) / m_total)
                rms = math.sqrt(float(np.sum(np.minimum(v ** 2, (3 * self.factor[k] * 2.5) ** 2))) / dof)
                # GCP sigmas come from their triangulation: never trusted beyond that.
                self.factor[k] = float(np.clip(rms, 1.0 if k == "gcp" else 0.3, 1000.0))
        res = least_squares(self.residuals, p, loss="huber", f_scale=2.5, x_scale="jac")
        J = res.jac
        cov = np.linalg.pinv(J.T @ J)
        s, R, t, ex = self.unpack(res.x)
        return s, R, t, ex, cov, res.x


def _source_summary(problem: _Problem, p: np.ndarray) -> dict[str, dict]:
    """Per source: observations, a-posteriori sigma and residual RMS (per axis for positions)."""
    out = {}
    for k, (r, sg, comps) in problem.raw_blocks(p).items():
        entry = {"n": len(r) // comps, "sigma": float(np.median(sg)) * problem.factor[k]}
        if k in ("gimbal", "nadir"):
            entry["sigma"] = math.degrees(entry["sigma"])
            entry["rms_deg"] = float(np.degrees(np.sqrt(np.mean(np.sum(r.reshape(-1, 3) ** 2, 1)))))
        elif comps > 1:
            entry["rms_m"] = [_rms(r.reshape(-1, comps)[:, i]) for i in range(comps)]
        else:
            entry["rms_m"] = _rms(r)
        out[k] = entry
    return out


def _run(obs, opts, init, active, inl, nadir, datum) -> Fit:
    s0, R0, t0 = init
    prob = _Problem(obs, opts, R0, s0, t0, active, inl, nadir, datum)
    s, R, t, ex, cov, p = prob.solve()
    return Fit(s, R, t, ex, _source_summary(prob, p), cov[:2, :2])


def _tilt_delta(a: Fit, b: Fit) -> np.ndarray:
    """Rotation about world x / y taking fit a's vertical to fit b's (radians)."""
    up_a = a.R.T @ np.array([0.0, 0.0, 1.0])  # world up in the model frame
    w = np.cross(b.R @ up_a, [0.0, 0.0, 1.0])
    return w[:2]


def _plane_consistent(fit: Fit, obs: Observations) -> tuple[bool, dict]:
    """Do the fitted camera centres lie in a horizontal plane, as a constant-altitude mission's?"""
    C = fit.apply(obs.centres)
    A = np.c_[C[:, 0] - C[:, 0].mean(), C[:, 1] - C[:, 1].mean(), np.ones(len(C))]
    coef, *_ = np.linalg.lstsq(A, C[:, 2], rcond=None)
    resid = C[:, 2] - A @ coef
    sigma = max(0.05, float(np.sqrt(np.sum(resid ** 2) / max(1, len(C) - 3))))
    cov_slope = sigma ** 2 * np.linalg.inv(A.T @ A)[:2, :2]
    slope = coef[:2]
    chi2 = float(slope @ np.linalg.solve(cov_slope + fit.tilt_cov, slope))
    info = {"camera_plane_slope_deg": float(np.degrees(np.arctan(np.linalg.norm(slope)))),
            "camera_plane_rms_m": sigma, "camera_plane_chi2": chi2}
    return chi2 < CHI2_2DOF_99, info


def fit_world_pose(obs: Observations, opts: GeorefOptions = GeorefOptions()) -> tuple[Fit, dict]:
    """The similarity model -> world from all available sources (see the module docstring).

    Needs horizontal GPS (``obs.gps`` finite for >= ``min_images`` images) or >= 3 GCPs.
    Returns the fit and diagnostics (GPS inliers, gating decisions, plane test).
    """
    n = len(obs.names)
    has_h = np.isfinite(obs.gps[:, 0])
    n_gcp = len(obs.gcp_names)
    info: dict = {}
    up0, up_how = _initial_up(obs)
    info["initial_up_from"] = up_how

    inl = np.zeros(n, bool)
    use_gps = has_h.sum() >= max(2, opts.min_images)
    if use_gps:
        try:
            s0, R0, t0, inl, thr = _ransac_horizontal(obs, up0, has_h, opts)
            info["ransac_threshold_m"] = thr
        except SdlmvsError as e:
            info["gps_rejected"] = str(e)
            use_gps = False
        else:
            ratio = inl.sum() / has_h.sum()
            if inl.sum() < max(2, min(3, opts.min_images)) or ratio < opts.min_inlier_ratio:
                info["gps_rejected"] = (f"only {int(inl.sum())} of {int(has_h.sum())} GPS fixes agree with the "
                                        f"model (adaptive threshold {thr:.1f} m)")
                use_gps = False
    if not use_gps:
        if n_gcp < 3:
            why = ("no GPS in the photos" if not has_h.any() else
                   f"GPS for only {int(has_h.sum())} registered images" if "gps_rejected" not in info else
                   info["gps_rejected"])
            raise SdlmvsError(why + (
                f" and only {n_gcp} GCPs (3 needed)" if n_gcp else ""))
        s0, R0, t0 = similarity_3d(obs.gcp_model, obs.gcp_world)
        inl[:] = False
    info["gps_inliers"] = inl

    # Nadir prior: cameras without gimbal tags looking near straight down after the first fit.
    has_g = np.isfinite(obs.gravity[:, 0])
    views_world = obs.view_dirs @ R0.T
    nadir = (~has_g) & (np.degrees(np.arccos(np.clip(-views_world[:, 2], -1, 1))) < opts.nadir_max_deg)
    core = set()
    if use_gps:
        core.add("gps_h")
    if n_gcp:
        core.add("gcp")
    if has_g.sum() >= 2:
        core.add("gimbal")
    if nadir.sum() >= 3:
        core.add("nadir")
    if np.isfinite(obs.rel_alt).sum() >= 3:
        core.add("baro")
    has_v = use_gps and np.isfinite(obs.gps[inl, 2]).sum() >= 3
    datum = "gcp" if n_gcp else "gps_v" if has_v else "none"
    tilt_known = bool(core & {"gimbal", "nadir", "baro"}) or n_gcp >= 3
    init = (s0, R0, t0)

    if datum == "gps_v" and not tilt_known:
        fit = _run(obs, opts, init, core | {"gps_v"}, inl, nadir, datum)
        info["gps_v"] = "tilt and height (no other source of the vertical)"
    else:
        # Without GPS altitudes first; they join (tilt included) only if they agree.
        fit = _run(obs, opts, init, core, inl, nadir, "gcp" if n_gcp else "none")
        ok, plane = _plane_consistent(fit, obs) if n >= 6 else (False, {})
        info.update(plane)
        if ok:
            core.add("plane")
            fit = _run(obs, opts, (fit.scale, fit.R, fit.t), core, inl, nadir, "gcp" if n_gcp else "none")
        info["camera_plane_used"] = ok
        if has_v:
            with_v = _run(obs, opts, (fit.scale, fit.R, fit.t), core | {"gps_v"}, inl, nadir, datum)
            d = _tilt_delta(fit, with_v)
            # Hausman: var(d) = cov(without) - cov(with); floored, as both use their own variance factors.
            ev, evec = np.linalg.eigh(fit.tilt_cov - with_v.tilt_cov)
            ev = np.maximum(ev, 0.1 * np.trace(fit.tilt_cov) / 2 + 1e-12)
            chi2 = float(d @ (evec @ np.diag(1 / ev) @ evec.T) @ d)
            info["gps_v_chi2"] = chi2
            if chi2 < CHI2_2DOF_99:
                fit = with_v
                info["gps_v"] = "tilt and height"
            else:
                info["gps_v"] = "height only (its tilt disagrees with the other sources)"
                fit = _shift_to_gps_altitude(fit, obs)
                fit.sources["gps_v"] = with_v.sources["gps_v"]
        elif datum == "none":
            info["gps_v"] = "none: no GPS altitude"
    return fit, info


def _shift_to_gps_altitude(fit: Fit, obs: Observations) -> Fit:
    C = fit.apply(obs.centres)
    ok = np.isfinite(obs.gps[:, 2])
    tz = _robust_mean(obs.gps[ok, 2] - C[ok, 2])
    return Fit(fit.scale, fit.R, fit.t + [0.0, 0.0, tz], fit.extras, fit.sources, fit.tilt_cov)


def _initial_up(obs: Observations) -> tuple[np.ndarray, str]:
    """A first 'up' in the model frame: gimbal gravity, else coherent viewing directions."""
    has_g = np.isfinite(obs.gravity[:, 0])
    if has_g.sum() >= 2:
        down = np.einsum("nji,nj->ni", obs.R[has_g], obs.gravity[has_g]).mean(0)
        return -down / np.linalg.norm(down), "gimbal"
    mean_view = obs.view_dirs.mean(0)
    if np.linalg.norm(mean_view) > 0.8:
        return -mean_view / np.linalg.norm(mean_view), "viewing-direction"
    return None, "gps"


def _ransac_horizontal(obs: Observations, up: np.ndarray | None, has_h: np.ndarray, opts: GeorefOptions):
    """Scale, heading and shift from horizontal GPS after levelling by ``up`` (LMedS over
    2-point samples, then least squares on the inliers of an adaptive threshold)."""
    idx = np.flatnonzero(has_h)
    if up is None:  # no vertical cue at all: a 3-D similarity to the fixes gives one
        ok = idx[np.isfinite(obs.gps[idx, 2])]
        if len(ok) < 3:
            raise SdlmvsError("cannot tell the vertical: no viewing-direction, gimbal or altitude information")
        _, Rg, _ = similarity_3d(obs.centres[ok], obs.gps[ok])
        up = Rg.T @ np.array([0.0, 0.0, 1.0])
    R0 = rotation_to_z(up)
    lev = obs.centres[idx] @ R0.T
    src, dst = lev[:, :2], obs.gps[idx, :2]
    n = len(idx)

    def residuals(s, R2, t2):
        return np.linalg.norm(src @ (s * R2).T + t2 - dst, axis=1)

    rng = np.random.default_rng(opts.seed)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    if len(pairs) > opts.ransac_trials:
        pick = rng.choice(len(pairs), opts.ransac_trials, replace=False)
        pairs = [pairs[k] for k in sorted(pick)]
    best, best_med = None, np.inf
    for i, j in pairs:
        if np.linalg.norm(src[i] - src[j]) < 1e-9:
            continue
        med = float(np.median(residuals(*_similarity_2d(src[[i, j]], dst[[i, j]]))))
        if med < best_med:
            best, best_med = (i, j), med
    if best is None:
        raise SdlmvsError("GPS positions do not fit the SfM model (no consistent pair of fixes)")
    sigma = 1.4826 * (1 + 5 / max(1, n - 2)) * best_med
    thr = float(np.clip(3 * sigma, opts.min_error_m, opts.max_error_m))
    inl = residuals(*_similarity_2d(src[list(best)], dst[list(best)])) < thr
    for _ in range(5):
        if inl.sum() < 2:
            break
        s, R2, t2 = _similarity_2d(src[inl], dst[inl])
        new = residuals(s, R2, t2) < thr
        if np.array_equal(new, inl) or new.sum() < 2:
            break
        inl = new
    if inl.sum() < 2:
        raise SdlmvsError("GPS positions do not fit the SfM model (no consistent pair of fixes)")
    s, R2, t2 = _similarity_2d(src[inl], dst[inl])
    R = np.eye(3)
    R[:2, :2] = R2
    R = R @ R0
    z = s * lev[:, 2]
    ok = np.isfinite(obs.gps[idx, 2])
    tz = _robust_mean(obs.gps[idx[ok], 2] - z[ok]) if ok.any() else 0.0
    full = np.zeros(len(obs.names), bool)
    full[idx[inl]] = True
    return s, R, np.array([t2[0], t2[1], tz]), full, thr


def level_model(obs: Observations, points: np.ndarray | None, opts: GeorefOptions) -> tuple[np.ndarray, str]:
    """Rotation levelling a model with no world positions: gimbal/nadir attitude, else the
    ground plane. Returns (R, how)."""
    up, how = _initial_up(obs)
    if up is not None:
        R0 = rotation_to_z(up)
        has_g = np.isfinite(obs.gravity[:, 0])
        nadir = (~has_g) & (np.degrees(np.arccos(np.clip(-(obs.view_dirs @ R0.T)[:, 2], -1, 1))) < opts.nadir_max_deg)
        active = {k for k, ok in (("gimbal", has_g.sum() >= 2), ("nadir", nadir.sum() >= 3)) if ok}
        if active:
            fit = _run(obs, opts, (1.0, R0, np.zeros(3)), active, np.zeros(len(obs.names), bool), nadir, "none")
            return fit.R, how
        return R0, how
    if points is None or len(points) < 30:
        raise SdlmvsError("cannot tell up from down: too few sparse points and no common viewing direction")
    scale = float(np.median(np.linalg.norm(points - obs.centres.mean(0), axis=1)))
    normal, centre, _ = fit_plane_ransac(points, 0.01 * scale, seed=opts.seed)
    if float(np.mean((obs.centres - centre) @ normal)) < 0:
        normal = -normal
    return rotation_to_z(normal), "ground-plane"


# --------------------------------------------------------------------------- the stage


def _as_meta(v) -> CaptureMeta:
    return v if isinstance(v, CaptureMeta) else CaptureMeta(gps=v)


def collect_observations(rec, meta: dict, crs: str | None, offset) -> Observations:
    """Arrays of :class:`Observations` for the registered images of ``rec``."""
    images = [rec.image(i) for i in sorted(rec.reg_image_ids())]
    n = len(images)
    names = [im.name for im in images]
    metas = [_as_meta(meta.get(nm, CaptureMeta())) for nm in names]
    centres = np.array([im.projection_center() for im in images]).reshape(n, 3)
    R = np.array([im.cam_from_world().rotation.matrix() for im in images]).reshape(n, 3, 3)
    gps = np.full((n, 3), np.nan)
    sig = np.full((n, 3), np.nan)
    fixes = [(i, m.gps) for i, m in enumerate(metas) if m.gps is not None]
    rtk = bool(fixes) and all(f.rtk for _, f in fixes)
    if fixes and crs is not None:
        xyz = gps_to_utm([f for _, f in fixes], crs) - np.asarray(offset, float)
        for (i, f), p in zip(fixes, xyz):
            gps[i] = p
            sig[i] = [f.sigma_h or np.nan, f.sigma_h or np.nan, f.sigma_v or np.nan]
    gravity = np.full((n, 3), np.nan)
    rel = np.full(n, np.nan)
    t = np.full(n, np.nan)
    for i, m in enumerate(metas):
        if m.gimbal_ypr_deg is not None:
            gravity[i] = gimbal_gravity(*m.gimbal_ypr_deg)
        if m.relative_alt is not None:
            rel[i] = m.relative_alt
        if m.time is not None:
            t[i] = m.time
    if np.isfinite(t).sum() < n or np.ptp(t) <= 0:
        t = np.arange(n, dtype=float)  # no usable capture times: image order
    tau = (t - t.min()) / max(np.ptp(t), 1e-9) * 2 - 1
    return Observations(names, centres, R, gps, sig, rtk, gravity, rel, tau)


def georegister(rec, meta: dict, opts: GeorefOptions = GeorefOptions(), gcps=None) -> Georef:
    """Move a ``pycolmap.Reconstruction`` into the world (CRS - offset), in place.

    ``meta`` maps image names to :class:`CaptureMeta` (or bare :class:`GpsFix`); ``gcps`` an
    optional :class:`gcp.GcpSet`. With neither usable GPS nor 3 GCPs the model is levelled
    in a local frame at COLMAP's scale (``crs`` None, ``frame`` "local-levelled"); it is
    left as it is only when not even the vertical can be told.
    """
    import pycolmap

    from .gcp import triangulate_gcps

    meta = {k: _as_meta(v) for k, v in meta.items()}
    reg = {rec.image(i).name for i in rec.reg_image_ids()}
    fixes = [m.gps for nm, m in meta.items() if nm in reg and m.gps is not None]
    crs, offset = None, [0, 0, 0]
    if gcps is not None:
        crs = gcps.crs
        xyz = np.array([p.xyz for p in gcps.points])
        offset = [int(round(float(np.median(xyz[:, 0])))), int(round(float(np.median(xyz[:, 1])))), 0]
    elif len(fixes) >= opts.min_images:
        lat, lon = float(np.median([f.lat for f in fixes])), float(np.median([f.lon for f in fixes]))
        crs = opts.crs or f"EPSG:{utm_epsg(lat, lon)}"
        utm = gps_to_utm(fixes, crs)
        offset = [int(round(float(np.median(utm[:, 0])))), int(round(float(np.median(utm[:, 1])))), 0]
    obs = collect_observations(rec, meta, crs, offset)
    obs.gps_sigma[:, :2] = np.where(np.isfinite(obs.gps_sigma[:, :2]), obs.gps_sigma[:, :2], opts.sigma_gps_h)
    obs.gps_sigma[:, 2] = np.where(np.isfinite(obs.gps_sigma[:, 2]), obs.gps_sigma[:, 2], opts.sigma_gps_v)
    details: dict = {"n_images": len(obs.names), "n_gps": len(fixes),
                     "n_gimbal": int(np.isfinite(obs.gravity[:, 0]).sum()),
                     "n_baro": int(np.isfinite(obs.rel_alt).sum()), "gps_rtk": obs.gps_rtk}

    gcp_report, check = None, None
    if gcps is not None:
        placed, failed = triangulate_gcps(rec, gcps, opts.max_gcp_reprojection_px)
        unknown = sorted(set(opts.checkpoints) - set(gcps.names()))
        if unknown:
            raise SdlmvsError(f"checkpoints not in the GCP file: {', '.join(unknown)}")
        world = {p.name: p.xyz - np.asarray(offset, float) for p in gcps.points}
        control = [p for p in placed if p.name not in opts.checkpoints]
        check = [p for p in placed if p.name in opts.checkpoints]
        obs.gcp_names = [p.name for p in control]
        obs.gcp_model = np.array([p.xyz_model for p in control]).reshape(-1, 3)
        obs.gcp_world = np.array([world[p.name] for p in control]).reshape(-1, 3)
        obs.gcp_cov_px2 = np.array([p.cov_per_px2 for p in control]).reshape(-1, 3, 3)
        # Marking noise: the pooled reprojection RMS, at least half a pixel.
        obs.gcp_pixel_sigma = max(0.5, float(np.sqrt(np.mean([p.reprojection_px ** 2 for p in placed]))))
        gcp_report = {"placed": placed, "failed": failed, "world": world}
        details.update(n_gcp=len(control), n_checkpoints=len(check), gcp_failed=failed)

    points = np.array([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else None
    try:
        fit, info = fit_world_pose(obs, opts)
    except SdlmvsError as e:
        return _local_frame(rec, obs, points, opts, details, str(e))

    inl = info.pop("gps_inliers")
    rec.transform(pycolmap.Sim3d(fit.scale, pycolmap.Rotation3d(fit.R), fit.t))
    if _precise_gps(fit, info, opts):
        info["pose_prior_ba"] = pose_prior_bundle_adjustment(rec, obs, inl, fit)
        # The model is now in the world frame and reshaped: re-read what the checks use.
        obs = collect_observations(rec, meta, crs, offset)
        points = np.array([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else None
        fit = Fit(1.0, np.eye(3), np.zeros(3), fit.extras, fit.sources, fit.tilt_cov)
        if gcp_report is not None:
            placed, _ = triangulate_gcps(rec, gcps, opts.max_gcp_reprojection_px)
            gcp_report["placed"] = placed
            check = [p for p in placed if p.name in opts.checkpoints]
    views = obs.view_dirs @ fit.R.T
    off_nadir = np.degrees(np.arccos(np.clip(-views[:, 2], -1.0, 1.0)))
    C = fit.apply(obs.centres)
    has_h = np.isfinite(obs.gps[:, 0])
    res_h = np.linalg.norm((C - obs.gps)[:, :2], axis=1)
    res_v = (obs.gps[:, 2] - C[:, 2])
    outliers = [nm for nm, h, ok in zip(obs.names, has_h, inl) if h and not ok]
    residual = float(np.sqrt(np.mean(res_h[inl] ** 2))) if inl.any() else None
    vfin = res_v[np.isfinite(res_v)]
    details.update({
        "frame": "crs",
        "epsg": _epsg_of(crs),
        "n_inliers": int(inl.sum()),
        "outliers": outliers,
        "scale": fit.scale,
        "sources": fit.sources,
        "sources_used": sorted(fit.sources),
        "tilt_sigma_deg": fit.tilt_sigma_deg,
        "up_from": "+".join(k for k in ("gcp", "gimbal", "nadir", "baro", "plane", "gps_v") if k in fit.sources
                            and not (k == "gps_v" and info.get("gps_v", "").startswith("height only"))) or "gps",
        "median_off_nadir_deg": float(np.median(off_nadir)),
        "gps_residual_m": {"east": _rms(C[inl, 0] - obs.gps[inl, 0]), "north": _rms(C[inl, 1] - obs.gps[inl, 1]),
                           "up": _rms(vfin) if len(vfin) else None},
        "gps_altitude_spread_m": float(np.ptp(vfin)) if len(vfin) else None,
        "vertical_residual_m": float(np.median(np.abs(vfin))) if len(vfin) else None,
        "vertical_datum": ("GCPs" if obs.gcp_names else "GPS altitude" if len(vfin) else
                           "none: no GPS altitude or GCP (heights relative)"),
        "ground_slope_deg": _ground_slope(points, fit, opts.seed),
        **{k: v for k, v in info.items()},
    })
    if gcp_report is not None:
        details.update(_gcp_residuals(fit, gcp_report, check))
    details["agl_check"] = _agl_check(rec, meta, obs.names, C)
    _warn(details, opts)
    method = "joint-" + "+".join(sorted(fit.sources))
    logger.info("georegistered to %s from %s: horizontal RMS %s, tilt sigma %.3f deg", crs,
                ", ".join(sorted(fit.sources)), "n/a" if residual is None else f"{residual:.2f} m",
                fit.tilt_sigma_deg)
    return Georef(crs=crs, offset=offset, method=method, residual_m=residual, details=details)


def _precise_gps(fit: Fit, info: dict, opts: GeorefOptions) -> bool:
    """Survey-grade positions (a posteriori sigmas within ``pose_prior_ba_max_sigma``) that
    also set the tilt: then they can correct the model's shape, not only its pose."""
    h, v = fit.sources.get("gps_h"), fit.sources.get("gps_v")
    return (opts.pose_prior_ba and h is not None and v is not None and info.get("gps_v") == "tilt and height"
            and h["sigma"] <= opts.pose_prior_ba_max_sigma and v["sigma"] <= 1.5 * opts.pose_prior_ba_max_sigma)


def pose_prior_bundle_adjustment(rec, obs: Observations, inliers: np.ndarray, fit: Fit) -> dict:
    """COLMAP's pose-prior bundle adjustment with the GPS positions (already in the model's
    world frame) and their a-posteriori sigmas, in place; returns what changed.

    Why: on a nadir flight self-calibration trades the focal length against the vertical
    scale (tests/bench: the ground ~0.3 % of the flying height off with perfect camera
    positions); precise positions at known heights fix that, which no similarity can.
    Not for metre-grade GPS: BA has no gravity term, so weak vertical priors would tilt it.
    """
    import pycolmap

    sh, sv = fit.sources["gps_h"]["sigma"], fit.sources["gps_v"]["sigma"]
    focal0 = {i: c.mean_focal_length() for i, c in rec.cameras.items()}
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    priors = []
    for name, ok, pos in zip(obs.names, inliers, obs.gps):
        if not ok or not np.all(np.isfinite(pos)):
            continue
        prior = pycolmap.PosePrior()
        prior.corr_data_id = by_name[name].data_id
        prior.position = pos
        prior.position_covariance = np.diag([sh ** 2, sh ** 2, sv ** 2])
        prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
        priors.append(prior)
    config = pycolmap.BundleAdjustmentConfig()
    for i in rec.reg_image_ids():
        config.add_image(i)
    ba_opts = pycolmap.BundleAdjustmentOptions()
    ba_opts.print_summary = False
    ba_opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    summary = pycolmap.create_pose_prior_bundle_adjuster(
        ba_opts, pycolmap.PosePriorBundleAdjustmentOptions(), config, priors, rec).solve()
    change = {str(i): 100.0 * (c.mean_focal_length() / focal0[i] - 1.0) for i, c in rec.cameras.items()}
    logger.info("pose-prior bundle adjustment with %d survey-grade positions: focal length change %s %%",
                len(priors), ", ".join(f"{v:+.3f}" for v in change.values()))
    return {"n_priors": len(priors), "termination": str(summary.termination_type).split(".")[-1],
            "focal_change_pct": change}


def _rms(x) -> float | None:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x ** 2))) if len(x) else None


def _agl_check(rec, meta: dict, names: list[str], centres: np.ndarray) -> dict | None:
    """The model's flying height above its median tie point vs the photos' XMP
    RelativeAltitude (height above take-off), None without 3 such tags or tie points.

    On a nadir flight a self-calibrated focal length and the depth scale are one unknown:
    GPS pins the cameras, not the ground, so a focal length off by x % puts the ground x % of
    the flying height too deep. The drone's barometer knows its height above the take-off
    point; where that point is at the survey's ground level the ratio is the depth scale's
    error. Reported (and warned about in :func:`_warn`), not applied: a take-off from a
    roof, a hill or a boat breaks the assumption.
    """
    rel = np.array([meta[n].relative_alt if n in meta and meta[n].relative_alt is not None else np.nan
                    for n in names], float)
    ok = np.isfinite(rel)
    if ok.sum() < 3 or rec.num_points3D() < 20:
        return None
    z = np.array([p.xyz[2] for p in rec.points3D.values()])
    ground = float(np.median(z))
    model = float(np.median(centres[ok, 2]) - ground)
    baro = float(np.median(rel[ok]))
    if baro <= 1.0:
        return None
    return {"model_agl_m": model, "relative_altitude_m": baro, "ratio": model / baro,
            "ground_relief_m": float(np.percentile(z, 90) - np.percentile(z, 10))}


def _epsg_of(crs: str) -> int | None:
    return int(crs.split(":")[1]) if crs.upper().startswith("EPSG:") else None


def _ground_slope(points, fit: Fit, seed: int) -> float | None:
    """Slope of the dominant ground plane after registration (information, not a check)."""
    if points is None or len(points) < 30:
        return None
    p = fit.apply(points)
    scale = float(np.median(np.linalg.norm(p - p.mean(0), axis=1)))
    normal = fit_plane_ransac(p, 0.01 * scale, seed=seed)[0]
    return float(np.degrees(np.arccos(min(1.0, abs(normal[2])))))


def _gcp_residuals(fit: Fit, rep: dict, check) -> dict:
    """Per-GCP and per-checkpoint residuals (world - model), and their RMS."""
    def table(pts):
        rows = []
        for p in pts:
            d = rep["world"][p.name] - fit.apply(p.xyz_model[None])[0]
            rows.append({"name": p.name, "dx": float(d[0]), "dy": float(d[1]), "dz": float(d[2]),
                         "reprojection_px": p.reprojection_px, "n_images": p.n_used})
        return rows

    placed = [p for p in rep["placed"] if p.name not in {c.name for c in check}]
    out = {"gcps": table(placed), "checkpoints": table(check)}
    for key, rows in (("gcp_rms_m", out["gcps"]), ("checkpoint_rms_m", out["checkpoints"])):
        if rows:
            out[key] = {"horizontal": _rms([math.hypot(r["dx"], r["dy"]) for r in rows]),
                        "vertical": _rms([r["dz"] for r in rows])}
    return out


def _warn(details: dict, opts: GeorefOptions) -> None:
    if details["outliers"]:
        logger.warning("ignored %d GPS fixes off by more than %.1f m: %s", len(details["outliers"]),
                       details.get("ransac_threshold_m", opts.max_error_m), ", ".join(details["outliers"]))
    if details.get("gps_v", "").startswith("height only"):
        logger.warning("GPS altitudes disagree with the images' vertical (spread %.1f m): they set the height "
                       "only, not the tilt", details["gps_altitude_spread_m"] or 0.0)
    if details["tilt_sigma_deg"] > 0.5:
        logger.warning("the model's vertical is uncertain (tilt sigma %.2f deg): use XMP attitude, RTK or "
                       "ground control for an accurate DSM", details["tilt_sigma_deg"])
    agl = details.get("agl_check")
    if (agl and not details.get("n_gcp") and details["median_off_nadir_deg"] < 15
            and agl["ground_relief_m"] < 0.25 * agl["relative_altitude_m"] and abs(agl["ratio"] - 1) > 0.05):
        logger.warning("the model flies %.1f m above its median ground, the photos' RelativeAltitude says %.1f m: "
                       "if the drone took off at ground level, depths and heights below the cameras are %+.0f %% "
                       "off (a self-calibrated focal length on a nadir flight); use the calibrated focal length "
                       "(--fixed-intrinsics), ground control, or --focal-from-relative-altitude if it did",
                       agl["model_agl_m"], agl["relative_altitude_m"],
                       100 * (agl["ratio"] - 1))
    cp = details.get("checkpoint_rms_m")
    if cp:
        logger.info("checkpoints: RMS %.3f m horizontal, %.3f m vertical", cp["horizontal"], cp["vertical"])


def _local_frame(rec, obs: Observations, points, opts: GeorefOptions, details: dict, why: str) -> Georef:
    """No world positions: level the model, centre it on the cameras, keep COLMAP's scale."""
    import pycolmap

    try:
        R, how = level_model(obs, points, opts)
    except SdlmvsError as e:
        logger.warning("no georegistration (%s), and the model cannot be levelled (%s): COLMAP's frame kept", why, e)
        return Georef(crs=None, method="none", details={**details, "frame": "colmap", "reason": f"{why}; {e}"})
    centre = (obs.centres @ R.T).mean(0)
    ground = float(np.percentile((points @ R.T)[:, 2], 5)) if points is not None and len(points) else centre[2]
    t = -np.array([centre[0], centre[1], ground])
    rec.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(R), t))
    logger.warning("no georegistration (%s): products are in a local levelled frame (z up, ground near 0) at "
                   "COLMAP's arbitrary scale, with no CRS", why)
    return Georef(crs=None, method="local-levelled",
                  details={**details, "frame": "local-levelled", "up_from": how, "reason": why,
                           "units": "arbitrary (COLMAP scale)"})
