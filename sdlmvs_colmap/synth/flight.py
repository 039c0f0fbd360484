"""A synthetic drone flight written the way a user's SD card looks, with its ground truth.

``OUT/images/IMG_0001.JPG ...``: nadir (optionally oblique) JPEGs along serpentine lines with
the requested forward / side overlap, flown at one altitude or following the terrain; EXIF
holds Make, Model, FocalLength, FocalLengthIn35mmFilm, DateTimeOriginal and a *noisy* GPS fix
(lat, lon, altitude above sea level) from one of the error models below, optionally DJI-style
XMP (gimbal attitude with noise, barometric RelativeAltitude, RTK flags).
``OUT/dsm_gt.tif``: the true surface heights (metres above sea level) in the UTM zone of the
flight, nodata -9999. ``OUT/truth.json``: the true cameras (and GCPs).
``OUT/gcp_list.txt`` (``n_gcps`` > 0): white ground targets, surveyed to ``gcp_sigma``, with
their pixel observations in every photo that sees them (ODM's format).

GPS error models (``gps``): "consumer" (``gps_sigma_h``/``gps_sigma_v`` white noise plus
``alt_drift`` metres per image and a random walk of ``alt_walk`` metres per image), "rtk"
(2 / 3 cm, RTK-fixed XMP tags), "none" (no GPS tags at all).

Frames: the town's local frame is UTM minus an integer ``offset`` [E0, N0, Z0]
(x east, y north, z up, metres); ``Z0`` is ``ground_alt`` rounded, the height of the town's
mean ground. The 35 mm equivalent focal length uses the diagonal (43.27 mm) definition.
"""
from __future__ import annotations

import datetime as dt
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import logger
from ..atomic import atomic_path, write_json
from ..errors import SdlmvsError
from ..georef import gimbal_angles, utm_epsg
from .cameras import aerial_camera, ground_footprint, pinhole_K
from .render import RenderOptions, render_view
from .town import Town, TownOptions, add_target, make_town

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
    rig: bool = False                   # a 5-camera oblique rig: each station shoots nadir, then
    #                                     forward, right, back and left at oblique_deg (n_images
    #                                     photos from n_images / 5 stations; overlaps are the nadir camera's)
    attitude_jitter_deg: float = 1.5
    mission: str = "constant"           # "constant" altitude or "terrain-following" (altitude_agl above ground)
    terrain_slope_deg: float = 0.0      # planar slope of the town's terrain...
    terrain_slope_azimuth_deg: float = 30.0  # ...rising towards this compass direction
    terrain_relief: float | None = None  # undulation (peak-to-peak scale); None: the town's default
    gps: str = "consumer"               # GPS error model: consumer, rtk or none
    gps_sigma_h: float = 0.8            # EXIF horizontal noise (std per axis)
    gps_sigma_v: float = 1.5            # EXIF altitude noise (std)
    alt_drift: float = 0.0              # EXIF altitude drift per image (m), e.g. 1.0 for a bad fix
    alt_walk: float = 0.0               # EXIF altitude random walk (std of each image's step, m)
    xmp: bool = False                   # write DJI XMP: gimbal attitude, RelativeAltitude, RTK flags
    xmp_attitude_sigma_deg: float = 0.3  # noise of the XMP gimbal angles
    baro_sigma: float = 0.15            # noise of the XMP RelativeAltitude (m)
    n_gcps: int = 0                     # white ground targets with a gcp_list.txt
    gcp_sigma: float = 0.01             # survey noise of the GCP coordinates (m)
    gcp_pixel_sigma: float = 0.5        # noise of their marked pixel positions
    origin_lat: float = 47.37
    origin_lon: float = 8.54
    ground_alt: float = 408.0           # sea-level height of the town's mean ground
    dsm_cell: float = 0.25
    jpeg_quality: int = 92
    make: str = "SDLMVS"
    model: str = "SynthCam S1"
    seed: int = 0
    family: str = "A"                   # "B": the held-out synth.family_b scenes (test flights only)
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


def _exif(o: FlightOptions, gps, when: dt.datetime, f_mm: float):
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
    if gps is None:
        return exif
    ifd = exif.get_ifd(0x8825)  # GPS IFD
    ifd[0x0000] = b"\x02\x03\x00\x00"
    ifd[0x0001] = "N" if gps.lat >= 0 else "S"
    ifd[0x0002] = _dms(gps.lat)
    ifd[0x0003] = "E" if gps.lon >= 0 else "W"
    ifd[0x0004] = _dms(gps.lon)
    ifd[0x0005] = b"\x00" if gps.alt >= 0 else b"\x01"
    ifd[0x0006] = IFDRational(int(round(abs(gps.alt) * 1000)), 1000)
    return exif


GPS_MODELS = ("consumer", "rtk", "none")
MISSIONS = ("constant", "terrain-following")


def _cameras(o: FlightOptions, town: Town | None = None):
    """K, the true cam_from_world of every image, and the generator that continues with GPS
    noise. A terrain-following mission needs the ``town`` (without it: its constant-altitude
    plan, which sizes the town)."""
    if o.mission not in MISSIONS:
        raise SdlmvsError(f"unknown mission {o.mission!r}; choose one of {', '.join(MISSIONS)}")
    if o.gps not in GPS_MODELS:
        raise SdlmvsError(f"unknown GPS model {o.gps!r}; choose one of {', '.join(GPS_MODELS)}")
    K = pinhole_K(focal_pixels(o), o.width, o.height)
    rng = np.random.default_rng(np.random.SeedSequence([int(o.seed), 0xF117]))
    cams = []
    tilt_dirs = (0.0, 90.0, 180.0, 270.0)
    if o.rig:
        stations = flight_plan(replace(o, n_images=max(2, -(-o.n_images // 5))))
        shots = [(pos, heading, tilt, d) for pos, heading in stations
                 for tilt, d in [(0.0, 0.0)] + [(o.oblique_deg, d) for d in tilt_dirs]][:o.n_images]
    else:
        shots = [(pos, heading, o.oblique_deg if o.oblique else 0.0, tilt_dirs[i % 4])
                 for i, (pos, heading) in enumerate(flight_plan(o))]
    for pos, heading, tilt, tilt_dir in shots:
        if town is not None and o.mission == "terrain-following":
            pos = pos.copy()
            pos[2] = o.altitude_agl + float(town.ground_height(pos[0], pos[1]))
        jitter = rng.normal(0, np.radians(o.attitude_jitter_deg), 3)
        cams.append(aerial_camera(pos, heading, tilt, tilt_dir, jitter))
    return K, cams, rng


def flight_town(options: FlightOptions) -> Town:
    """The town ``write_flight(out, options)`` renders (``options.town``, or one sized to cover
    every footprint with a 30 m margin and shaped by the terrain options), rebuilt
    deterministically; with its GCP targets."""
    o = options
    town_opts = o.town
    if town_opts is None:
        K, cams, _ = _cameras(o)
        corners = np.concatenate([ground_footprint(K, T, o.width, o.height) for T in cams])
        town_opts = TownOptions(size=float(np.ceil((2 * float(np.abs(corners).max()) + 60) / 10) * 10),
                                slope_deg=o.terrain_slope_deg, slope_azimuth_deg=o.terrain_slope_azimuth_deg)
        if o.terrain_relief is not None:
            town_opts.terrain_relief = o.terrain_relief
    seed = int(np.random.SeedSequence([int(o.seed), 0x70]).generate_state(1)[0])
    if o.family == "B":
        from .family_b import SceneOptions, make_scene

        if o.n_gcps:
            raise SdlmvsError("GCP targets are laid in family A towns only")
        return make_scene(seed, SceneOptions(size=town_opts.size))
    if o.family != "A":
        raise SdlmvsError(f"unknown scene family {o.family!r}; choose A or B")
    town = make_town(seed, town_opts)
    gcp_targets(o, town)
    return town


def gcp_targets(o: FlightOptions, town: Town) -> np.ndarray:
    """(n_gcps, 3) centres of the ground targets: one per cell of a grid over the inner
    footprint, at a random spot of open ground (as a surveyor lays them: not under a roof or
    a tree); laid into ``town`` once (a town holding them already returns its own)."""
    if o.n_gcps <= 0:
        return np.zeros((0, 3))
    if town.gcp_centres is not None:
        return town.gcp_centres
    K, cams, _ = _cameras(o)
    corners = np.concatenate([ground_footprint(K, T, o.width, o.height) for T in cams])
    lo, hi = corners.min(0), corners.max(0)
    lo, hi = lo + 0.15 * (hi - lo), hi - 0.15 * (hi - lo)
    rng = np.random.default_rng(np.random.SeedSequence([int(o.seed), 0x6C9]))
    side = int(np.ceil(np.sqrt(o.n_gcps)))
    cells = [(i, j) for i in range(side) for j in range(side)]
    pick = rng.choice(len(cells), o.n_gcps, replace=False)
    spots = []
    for k in sorted(pick):
        i, j = cells[k]
        for _ in range(50):
            xy = lo + (np.array([i, j]) + rng.uniform(0.1, 0.9, 2)) / side * (hi - lo)
            # Open ground: the surface over a 3 m square is the terrain itself.
            top = town.dsm(xy[0] - 1.5, xy[1] - 1.5, xy[0] + 1.5, xy[1] + 1.5, 0.5)
            gx, gy = np.meshgrid(xy[0] - 1.25 + 0.5 * np.arange(6), xy[1] - 1.25 + 0.5 * np.arange(6))
            if np.nanmax(np.abs(top - town.ground_height(gx, gy)[::-1])) < 0.3:
                break
        spots.append(xy)
    town.gcp_centres = np.array([add_target(town, float(x), float(y)) for x, y in spots])
    return town.gcp_centres


START = dt.datetime(2026, 6, 1, 10, 0, 0)
SECONDS_PER_PHOTO = 3.0


def capture_metadata(o: FlightOptions, cams: list[np.ndarray], rng: np.random.Generator, offset, epsg: int):
    """Per image: the GPS fix, capture time and DJI XMP tags the drone would record (noisy),
    as ``(CaptureMeta, xmp tags dict)``; deterministic given ``rng``'s state."""
    import pyproj

    from ..images import CaptureMeta, GpsFix

    to_geo = pyproj.Transformer.from_crs(f"EPSG:{epsg}", "EPSG:4326", always_xy=True)
    rtk = o.gps == "rtk"
    sh, sv = (0.02, 0.03) if rtk else (o.gps_sigma_h, o.gps_sigma_v)
    takeoff = offset[2] + float(T_centre(cams[0])[2]) - o.altitude_agl  # the ground under the first photo
    out, walk = [], 0.0
    for i, T in enumerate(cams):
        c = T_centre(T)
        utm = c + np.array(offset, float)
        walk += rng.normal(0, o.alt_walk) if o.alt_walk > 0 else 0.0
        noisy = utm + np.array([*rng.normal(0, sh, 2), rng.normal(0, sv) + o.alt_drift * i + walk])
        ypr = np.array(gimbal_angles(T[:3, :3])) + rng.normal(0, o.xmp_attitude_sigma_deg, 3)
        baro = float(utm[2] - takeoff + rng.normal(0, o.baro_sigma))
        lon, lat = to_geo.transform(noisy[0], noisy[1])
        gps = None if o.gps == "none" else GpsFix(float(lat), float(lon), float(noisy[2]),
                                                   sh if rtk else None, sv if rtk else None, rtk)
        tags = {}
        if o.xmp:
            tags = {"GimbalYawDegree": f"{ypr[0]:+.2f}", "GimbalPitchDegree": f"{ypr[1]:+.2f}",
                    "GimbalRollDegree": f"{ypr[2]:+.2f}", "RelativeAltitude": f"{baro:+.2f}"}
            if gps is not None:
                tags["AbsoluteAltitude"] = f"{noisy[2]:+.2f}"
            if rtk:
                tags.update(RtkFlag="50", RtkStdLon=f"{sh:.3f}", RtkStdLat=f"{sh:.3f}", RtkStdHgt=f"{sv:.3f}")
        when = START + dt.timedelta(seconds=SECONDS_PER_PHOTO * i)
        meta = CaptureMeta(gps=gps, time=when.replace(tzinfo=dt.timezone.utc).timestamp(), gimbal_ypr_deg=tuple(float(f"{v:+.2f}") for v in ypr) if o.xmp else None,
                           relative_alt=float(f"{baro:+.2f}") if o.xmp else None,
                           absolute_alt=float(f"{noisy[2]:+.2f}") if o.xmp and gps is not None else None)
        out.append((meta, tags))
    return out


def T_centre(T: np.ndarray) -> np.ndarray:
    return -T[:3, :3].T @ T[:3, 3]


def xmp_packet(tags: dict[str, str]) -> bytes:
    """A DJI-style XMP packet (attributes in the drone-dji namespace)."""
    attrs = "".join(f'\n   drone-dji:{k}="{v}"' for k, v in tags.items())
    return ('<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>\n<x:xmpmeta xmlns:x="adobe:ns:meta/">\n'
            ' <rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">\n'
            '  <rdf:Description rdf:about="DJI Meta Data" xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"'
            f'{attrs}>\n  </rdf:Description>\n </rdf:RDF>\n</x:xmpmeta>\n<?xpacket end="w"?>').encode()


def gcp_observations(o: FlightOptions, town: Town, K: np.ndarray, cams, names, rng) -> list[tuple]:
    """(name, centre (3,), [(image, x, y), ...]) of each target, pixels in COLMAP's corner
    convention, seen where the target centre is in the image and not hidden (ray cast)."""
    import open3d as o3d

    from ..geometry import project

    out = []
    for k, X in enumerate(gcp_targets(o, town)):
        obs = []
        for name, T in zip(names, cams):
            u, v, z = (a[0] for a in project(X[None], K, T))
            if z <= 0 or not (20 <= u < o.width - 20 and 20 <= v < o.height - 20):
                continue
            c = T_centre(T)
            d = X - c
            dist = float(np.linalg.norm(d))
            ray = np.r_[c, d / dist].astype(np.float32)[None]
            hit = float(town.scene.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
            if hit < dist - 0.1:
                continue
            obs.append((name, float(u + 0.5 + rng.normal(0, o.gcp_pixel_sigma)),
                        float(v + 0.5 + rng.normal(0, o.gcp_pixel_sigma))))
        out.append((f"GCP{k + 1:02d}", X, obs))
    return out


def write_gcp_list(path: Path, epsg: int, offset, gcps: list[tuple], rng, sigma: float) -> list[dict]:
    """ODM gcp_list.txt in ``EPSG:epsg``; returns the surveyed coordinates written."""
    lines, written = [f"EPSG:{epsg}"], []
    for name, X, obs in gcps:
        g = X + np.array(offset, float) + rng.normal(0, sigma, 3)
        written.append({"name": name, "xyz": g.tolist(), "true_local": X.tolist(), "n_images": len(obs)})
        lines += [f"{g[0]:.3f} {g[1]:.3f} {g[2]:.3f} {x:.2f} {y:.2f} {im} {name}" for im, x, y in obs]
    from ..atomic import write_text

    write_text(path, "\n".join(lines) + "\n")
    return written


def write_flight(out_dir: str | os.PathLike, options: FlightOptions | None = None) -> dict:
    """Render a flight into ``out_dir`` (images/, dsm_gt.tif, truth.json, gcp_list.txt);
    returns the truth dict."""
    import pyproj
    import rasterio
    from PIL import Image
    from rasterio.transform import Affine

    o = options or FlightOptions()
    out = Path(out_dir)
    town = flight_town(o)
    K, cams, rng = _cameras(o, town)
    corners = np.concatenate([ground_footprint(K, T, o.width, o.height) for T in cams])
    f = K[0, 0]

    epsg = utm_epsg(o.origin_lat, o.origin_lon)
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    to_geo = pyproj.Transformer.from_crs(f"EPSG:{epsg}", "EPSG:4326", always_xy=True)
    e_org, n_org = to_utm.transform(o.origin_lon, o.origin_lat)
    offset = [int(round(e_org)), int(round(n_org)), int(round(o.ground_alt))]

    f_mm = f * o.sensor_width_mm / o.width
    metas = capture_metadata(o, cams, rng, offset, epsg)
    images = []
    names = [f"IMG_{i + 1:04d}.JPG" for i in range(len(cams))]
    for i, (T, name, (meta, tags)) in enumerate(zip(cams, names, metas)):
        view_seed = int(np.random.SeedSequence([int(o.seed), i, 0x1A6]).generate_state(1)[0])
        if o.family == "B":
            from . import family_b

            rgb, _ = family_b.render_view(town, K, T, o.width, o.height, None, view_seed,
                                          time_s=SECONDS_PER_PHOTO * i)
        else:
            rgb, _ = render_view(town, K, T, o.width, o.height, o.render, view_seed)
        c = T_centre(T)
        utm = c + np.array(offset, float)
        lon, lat = to_geo.transform(utm[0], utm[1])
        exif = _exif(o, meta.gps, START + dt.timedelta(seconds=SECONDS_PER_PHOTO * i), f_mm)
        extra = {"xmp": xmp_packet(tags)} if tags else {}
        with atomic_path(out / "images" / name) as tmp:
            Image.fromarray(rgb).save(tmp, "JPEG", quality=o.jpeg_quality, exif=exif, **extra)
        g = meta.gps
        images.append({"name": name, "lat": lat, "lon": lon, "alt": float(utm[2]),
                       "utm": utm.tolist(), "centre_local": c.tolist(), "K": K.tolist(),
                       "cam_from_world": T.tolist(), "width": o.width, "height": o.height,
                       "exif_lat": g.lat if g else None, "exif_lon": g.lon if g else None,
                       "exif_alt": g.alt if g else None, "gimbal_ypr_deg": gimbal_angles(T[:3, :3])})
        logger.debug("flight image %d/%d rendered", i + 1, len(cams))

    gcps = []
    if o.n_gcps > 0:
        grng = np.random.default_rng(np.random.SeedSequence([int(o.seed), 0x6C8]))
        obs = gcp_observations(o, town, K, cams, names, grng)
        gcps = write_gcp_list(out / "gcp_list.txt", epsg, offset, obs, grng, o.gcp_sigma)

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
             "dsm_bounds_local": [float(x0), float(y0), float(x1), float(y1)], "images": images,
             "gcps": gcps, "mission": o.mission, "terrain_slope_deg": o.terrain_slope_deg, "gps": o.gps}
    write_json(out / "truth.json", truth)
    logger.info("flight of %d images written to %s (EPSG:%d)", len(images), out, epsg)
    return truth
