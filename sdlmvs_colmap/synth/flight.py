"""A synthetic drone flight written the way a user's SD card looks, with its ground truth.

``OUT/images/IMG_0001.JPG ...``: nadir (optionally oblique) JPEGs along serpentine lines with
the requested forward / side overlap; EXIF holds Make, Model, FocalLength, FocalLengthIn35mmFilm,
DateTimeOriginal and a *noisy* GPS fix (lat, lon, altitude above sea level), optionally with an
altitude drift. ``OUT/dsm_gt.tif``: the true surface heights (metres above sea level) in the
UTM zone of the flight, nodata -9999. ``OUT/truth.json``: the true cameras.

Frames: the town's local frame is UTM minus an integer ``offset`` [E0, N0, Z0]
(x east, y north, z up, metres); ``Z0`` is ``ground_alt`` rounded, the height of the town's
mean ground. The 35 mm equivalent focal length uses the diagonal (43.27 mm) definition.
"""
from __future__ import annotations

import datetime as dt
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import logger
from ..atomic import atomic_path, write_json
from ..errors import SdlmvsError
from ..georef import utm_epsg
from .cameras import aerial_camera, ground_footprint, pinhole_K
from .render import RenderOptions, render_view
from .town import Town, TownOptions, make_town

_DIAG_35MM = float(np.hypot(36.0, 24.0))
NODATA = -9999.0


@dataclass
class FlightOptions:
    """A survey flight over a procedural town (metres and degrees unless stated)."""

    n_images: int = 20
    width: int = 1600
    height: int = 1200
    altitude_agl: float = 80.0          # above the town's mean ground
    focal_35mm: float = 24.0
    sensor_width_mm: float = 13.2       # sets EXIF FocalLength (mm) for the same pixels
    forward_overlap: float = 0.75       # along the flight line (image y)
    side_overlap: float = 0.65          # between lines (image x)
    heading_deg: float = 0.0            # direction of the first line, clockwise from north
    oblique: bool = False               # tilt images in turn forward, right, back and left
    oblique_deg: float = 30.0
    attitude_jitter_deg: float = 1.5
    gps_sigma_h: float = 0.8            # EXIF horizontal noise (std per axis)
    gps_sigma_v: float = 1.5            # EXIF altitude noise (std)
    alt_drift: float = 0.0              # EXIF altitude drift per image (m), e.g. 1.0 for a bad fix
    origin_lat: float = 47.37
    origin_lon: float = 8.54
    ground_alt: float = 408.0           # sea-level height of the town's mean ground
    dsm_cell: float = 0.25
    jpeg_quality: int = 92
    make: str = "SDLMVS"
    model: str = "SynthCam S1"
    seed: int = 0
    town: TownOptions | None = None     # None: default town sized to cover the flight
    render: RenderOptions = field(default_factory=RenderOptions)


def focal_pixels(o: FlightOptions) -> float:
    """Focal length in pixels from the 35 mm equivalent (diagonal definition)."""
    return o.focal_35mm * float(np.hypot(o.width, o.height)) / _DIAG_35MM


def flight_plan(o: FlightOptions) -> list[tuple[np.ndarray, float]]:
    """Camera centres (local frame) and headings of a serpentine survey, in shooting order."""
    if o.n_images < 2:
        raise SdlmvsError(f"a flight needs at least 2 images, got {o.n_images}")
    if not (0 < o.forward_overlap < 1 and 0 <= o.side_overlap < 1):
        raise SdlmvsError("overlaps must be fractions: 0 < forward < 1, 0 <= side < 1")
    gsd = o.altitude_agl / focal_pixels(o)
    step_f = (1 - o.forward_overlap) * o.height * gsd
    step_s = (1 - o.side_overlap) * o.width * gsd
    n_lines = max(1, int(round(np.sqrt(o.n_images * step_f / step_s))))
    per_line = int(np.ceil(o.n_images / n_lines))
    h = np.radians(o.heading_deg)
    forward = np.array([np.sin(h), np.cos(h), 0.0])
    right = np.array([np.cos(h), -np.sin(h), 0.0])
    plan = []
    for k in range(n_lines):
        for i in range(per_line):
            if len(plan) == o.n_images:
                break
            along = i if k % 2 == 0 else per_line - 1 - i
            pos = ((along - (per_line - 1) / 2) * step_f * forward
                   + (k - (n_lines - 1) / 2) * step_s * right)
            pos[2] = o.altitude_agl
            plan.append((pos, o.heading_deg if k % 2 == 0 else o.heading_deg + 180.0))
    return plan


def _dms(value: float):
    from PIL.TiffImagePlugin import IFDRational

    v = abs(value)
    d = int(v)
    m = int((v - d) * 60)
    s = (v - d - m / 60) * 3600
    return (IFDRational(d, 1), IFDRational(m, 1), IFDRational(int(round(s * 10000)), 10000))


def _exif(o: FlightOptions, lat: float, lon: float, alt: float, when: dt.datetime, f_mm: float):
    from PIL import Image
    from PIL.TiffImagePlugin import IFDRational

    exif = Image.Exif()
    exif[0x010F] = o.make
    exif[0x0110] = o.model
    exif[0x0132] = when.strftime("%Y:%m:%d %H:%M:%S")
    sub = exif.get_ifd(0x8769)  # Exif IFD
    sub[0x9003] = when.strftime("%Y:%m:%d %H:%M:%S")  # DateTimeOriginal
    sub[0x920A] = IFDRational(int(round(f_mm * 1000)), 1000)  # FocalLength, mm
    sub[0xA405] = int(round(o.focal_35mm))  # FocalLengthIn35mmFilm
    sub[0xA002] = o.width
    sub[0xA003] = o.height
    gps = exif.get_ifd(0x8825)  # GPS IFD
    gps[0x0000] = b"\x02\x03\x00\x00"
    gps[0x0001] = "N" if lat >= 0 else "S"
    gps[0x0002] = _dms(lat)
    gps[0x0003] = "E" if lon >= 0 else "W"
    gps[0x0004] = _dms(lon)
    gps[0x0005] = b"\x00" if alt >= 0 else b"\x01"
    gps[0x0006] = IFDRational(int(round(abs(alt) * 1000)), 1000)
    return exif


def _cameras(o: FlightOptions):
    """K, the true cam_from_world of every image, and the generator that continues with GPS noise."""
    K = pinhole_K(focal_pixels(o), o.width, o.height)
    rng = np.random.default_rng(np.random.SeedSequence([int(o.seed), 0xF117]))
    cams = []
    tilt_dirs = (0.0, 90.0, 180.0, 270.0)
    for i, (pos, heading) in enumerate(flight_plan(o)):
        tilt = o.oblique_deg if o.oblique else 0.0
        jitter = rng.normal(0, np.radians(o.attitude_jitter_deg), 3)
        cams.append(aerial_camera(pos, heading, tilt, tilt_dirs[i % 4], jitter))
    return K, cams, rng


def flight_town(options: FlightOptions) -> Town:
    """The town ``write_flight(out, options)`` renders (``options.town``, or one sized to cover
    every footprint with a 30 m margin), rebuilt deterministically."""
    o = options
    town_opts = o.town
    if town_opts is None:
        K, cams, _ = _cameras(o)
        corners = np.concatenate([ground_footprint(K, T, o.width, o.height) for T in cams])
        town_opts = TownOptions(size=float(np.ceil((2 * float(np.abs(corners).max()) + 60) / 10) * 10))
    return make_town(int(np.random.SeedSequence([int(o.seed), 0x70]).generate_state(1)[0]), town_opts)


def write_flight(out_dir: str | os.PathLike, options: FlightOptions | None = None) -> dict:
    """Render a flight into ``out_dir`` (images/, dsm_gt.tif, truth.json); returns the truth dict."""
    import pyproj
    import rasterio
    from PIL import Image
    from rasterio.transform import Affine

    o = options or FlightOptions()
    out = Path(out_dir)
    K, cams, rng = _cameras(o)
    corners = np.concatenate([ground_footprint(K, T, o.width, o.height) for T in cams])
    town = flight_town(o)
    f = K[0, 0]

    epsg = utm_epsg(o.origin_lat, o.origin_lon)
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    to_geo = pyproj.Transformer.from_crs(f"EPSG:{epsg}", "EPSG:4326", always_xy=True)
    e_org, n_org = to_utm.transform(o.origin_lon, o.origin_lat)
    offset = [int(round(e_org)), int(round(n_org)), int(round(o.ground_alt))]

    f_mm = f * o.sensor_width_mm / o.width
    start = dt.datetime(2026, 6, 1, 10, 0, 0)
    images = []
    for i, T in enumerate(cams):
        name = f"IMG_{i + 1:04d}.JPG"
        view_seed = int(np.random.SeedSequence([int(o.seed), i, 0x1A6]).generate_state(1)[0])
        rgb, _ = render_view(town, K, T, o.width, o.height, o.render, view_seed)
        c = -T[:3, :3].T @ T[:3, 3]
        utm = c + np.array(offset, float)
        lon, lat = to_geo.transform(utm[0], utm[1])
        noisy = utm + np.array([*rng.normal(0, o.gps_sigma_h, 2),
                                rng.normal(0, o.gps_sigma_v) + o.alt_drift * i])
        exif_lon, exif_lat = to_geo.transform(noisy[0], noisy[1])
        exif = _exif(o, exif_lat, exif_lon, noisy[2], start + dt.timedelta(seconds=3 * i), f_mm)
        with atomic_path(out / "images" / name) as tmp:
            Image.fromarray(rgb).save(tmp, "JPEG", quality=o.jpeg_quality, exif=exif)
        images.append({"name": name, "lat": lat, "lon": lon, "alt": float(utm[2]),
                       "utm": utm.tolist(), "centre_local": c.tolist(), "K": K.tolist(),
                       "cam_from_world": T.tolist(), "width": o.width, "height": o.height,
                       "exif_lat": exif_lat, "exif_lon": exif_lon, "exif_alt": float(noisy[2])})
        logger.debug("flight image %d/%d rendered", i + 1, len(cams))

    # Ground-truth DSM over the union of footprints, clipped to the town, snapped to the cell.
    cell = o.dsm_cell
    lo = np.maximum(corners.min(0), -town.half)
    hi = np.minimum(corners.max(0), town.half)
    x0, y0 = np.floor(lo / cell) * cell
    x1, y1 = np.ceil(hi / cell) * cell
    dsm = town.dsm(x0, y0, x1, y1, cell).astype(np.float64) + offset[2]
    dsm = np.where(np.isfinite(dsm), dsm, NODATA).astype(np.float32)
    transform = Affine(cell, 0.0, x0 + offset[0], 0.0, -cell, y1 + offset[1])  # north-up
    with atomic_path(out / "dsm_gt.tif") as tmp:
        with rasterio.open(tmp, "w", driver="GTiff", width=dsm.shape[1], height=dsm.shape[0], count=1,
                           dtype="float32", crs=f"EPSG:{epsg}", transform=transform, nodata=NODATA,
                           compress="deflate") as ds:
            ds.write(dsm, 1)

    truth = {"epsg": epsg, "offset": offset, "origin": [o.origin_lat, o.origin_lon],
             "gsd": o.altitude_agl / f, "sun_dir": town.sun_dir.tolist(),
             "dsm_bounds_local": [float(x0), float(y0), float(x1), float(y1)], "images": images}
    write_json(out / "truth.json", truth)
    logger.info("flight of %d images written to %s (EPSG:%d)", len(images), out, epsg)
    return truth
