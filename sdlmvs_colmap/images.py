"""Image input: discover photos in a folder, validate them, read EXIF GPS and DJI XMP.

COLMAP reads images itself, so this module only makes sure that what it will read is sane:
every discovered file is fully decoded once (a truncated or corrupt file is skipped with a
warning), and images COLMAP or the network would mishandle (grayscale, 16-bit, palette,
alpha) get a normalised 8-bit RGB copy in the workspace. Good files are linked, never copied
or modified, and the input folder is never written to.
"""
from __future__ import annotations

import datetime as dt
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from . import logger
from .atomic import atomic_path
from .errors import SdlmvsError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")

_EXIF_MAKE, _EXIF_MODEL, _GPS_IFD, _EXIF_IFD = 0x010F, 0x0110, 0x8825, 0x8769
_GPS_DOP, _GPS_H_ERROR, _DATETIME_ORIGINAL = 0x000B, 0x001F, 0x9003
# DJI RtkFlag values: 50 = fixed solution, 34 = float; anything else is a plain GNSS fix.
_RTK_FIXED, _RTK_FLOAT = 50, 34


@dataclass(frozen=True)
class GpsFix:
    """An EXIF GPS fix: WGS84 degrees (east / north positive) and altitude in metres (or None).

    ``sigma_h`` / ``sigma_v``: the receiver's own 1-sigma accuracy (m) when the photo states
    one (DJI RTK standard deviations, EXIF GPSHPositioningError or GPSDOP), else None.
    """

    lat: float
    lon: float
    alt: float | None
    sigma_h: float | None = None
    sigma_v: float | None = None
    rtk: bool = False


@dataclass(frozen=True)
class CaptureMeta:
    """What a photo says about where and how it was taken, beyond pixels.

    ``gimbal_ypr_deg``: DJI XMP GimbalYaw/Pitch/RollDegree (yaw clockwise from north, pitch
    -90 = nadir): the camera's attitude, gravity-referenced by the gimbal's IMU.
    ``relative_alt``: XMP RelativeAltitude (m above take-off, barometric): precise *changes*
    of height with an unknown zero. ``time``: DateTimeOriginal as POSIX seconds (naive,
    only differences are used).
    """

    gps: GpsFix | None = None
    time: float | None = None
    gimbal_ypr_deg: tuple[float, float, float] | None = None
    flight_ypr_deg: tuple[float, float, float] | None = None
    relative_alt: float | None = None
    absolute_alt: float | None = None


@dataclass
class ImageInfo:
    """One usable image. ``name`` is its file name, which is also its COLMAP image name."""

    name: str
    source: Path
    width: int
    height: int
    camera_key: tuple[str, str, int, int]  # (EXIF make, EXIF model, width, height)
    gps: GpsFix | None
    normalised: bool  # True when the workspace holds a converted 8-bit RGB copy
    meta: CaptureMeta = field(default_factory=CaptureMeta)


@dataclass
class ImageSet:
    """Images prepared for COLMAP: ``root / info.name`` is readable for every entry."""

    root: Path
    images: list[ImageInfo]
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file name, reason)

    def gps(self) -> dict[str, GpsFix]:
        return {im.name: im.gps for im in self.images if im.gps is not None}

    def meta(self) -> dict[str, CaptureMeta]:
        return {im.name: im.meta for im in self.images}


def discover_images(folder: Path) -> list[Path]:
    """Image files directly inside ``folder`` (jpg/jpeg/png/tif/tiff, any case), sorted by name."""
    folder = Path(folder)
    if not folder.exists():
        raise SdlmvsError(f"image folder does not exist: {folder}")
    if not folder.is_dir():
        raise SdlmvsError(f"not a folder: {folder}")
    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))
    if not files:
        raise SdlmvsError(f"no images (jpg, jpeg, png, tif) found in {folder}")
    return files


def _rational(x) -> float:
    return float(x[0]) / float(x[1]) if isinstance(x, tuple) else float(x)


def _dms(value) -> float:
    d, m, s = (_rational(v) for v in value)
    return d + m / 60.0 + s / 3600.0


def gps_from_exif(exif: Image.Exif, xmp: dict[str, str] | None = None) -> GpsFix | None:
    """The GPS fix in a Pillow ``Exif`` block, or None when there is none (or it is unusable).

    Accuracy comes from DJI's XMP RTK tags when ``xmp`` has them, else from EXIF
    GPSHPositioningError, else from GPSDOP (sigma_h = 2 m x DOP: a consumer receiver's
    range error of ~2 m scaled by the geometry; our reading, no standard gives one).
    """
    gps = exif.get_ifd(_GPS_IFD)
    try:
        lat = _dms(gps[2]) * (-1.0 if str(gps.get(1, "N")).upper().startswith("S") else 1.0)
        lon = _dms(gps[4]) * (-1.0 if str(gps.get(3, "E")).upper().startswith("W") else 1.0)
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or (lat == 0.0 and lon == 0.0):
        return None
    alt = None
    if 6 in gps:
        try:
            alt = _rational(gps[6])
            ref = gps.get(5, b"\x00")
            if (ref[0] if isinstance(ref, bytes) and ref else ref) == 1:  # 1 = below sea level
                alt = -alt
        except (TypeError, ValueError, ZeroDivisionError):
            alt = None
    sigma_h = sigma_v = None
    rtk = False
    xmp = xmp or {}
    flag = _xmp_float(xmp, "RtkFlag")
    std = [_xmp_float(xmp, k) for k in ("RtkStdLon", "RtkStdLat", "RtkStdHgt")]
    if flag in (_RTK_FIXED, _RTK_FLOAT) and None not in std:
        rtk = flag == _RTK_FIXED
        sigma_h, sigma_v = float(np.hypot(std[0], std[1]) / np.sqrt(2)), float(std[2])
    else:
        try:
            if _GPS_H_ERROR in gps:
                sigma_h = _rational(gps[_GPS_H_ERROR])
            elif _GPS_DOP in gps:
                sigma_h = 2.0 * _rational(gps[_GPS_DOP])
        except (TypeError, ValueError, ZeroDivisionError):
            sigma_h = None
        if sigma_h is not None and not (0 < sigma_h < 1000):
            sigma_h = None
    return GpsFix(lat, lon, alt, sigma_h, sigma_v, rtk)


_XMP_ATTR = re.compile(r'([A-Za-z][\w.-]*):([A-Za-z]\w*)\s*=\s*"([^"]*)"')
_XMP_ELEM = re.compile(r"<([A-Za-z][\w.-]*):([A-Za-z]\w*)>([^<]*)</\1:\2>")


def parse_xmp(xmp: bytes | str | None) -> dict[str, str]:
    """Flat ``{tag: value}`` of an XMP packet's simple properties, namespace prefixes dropped
    (DJI writes them as attributes, other tools as elements; both are read)."""
    if not xmp:
        return {}
    text = xmp.decode("utf-8", "replace") if isinstance(xmp, bytes) else xmp
    tags = {name: value.strip() for _, name, value in _XMP_ELEM.findall(text)}
    tags.update({name: value.strip() for ns, name, value in _XMP_ATTR.findall(text) if ns != "xmlns"})
    return tags


def _xmp_float(tags: dict[str, str], key: str) -> float | None:
    try:
        v = float(tags[key])
    except (KeyError, ValueError):
        return None
    return v if np.isfinite(v) else None


def _xmp_triple(tags: dict[str, str], prefix: str) -> tuple[float, float, float] | None:
    v = [_xmp_float(tags, f"{prefix}{k}Degree") for k in ("Yaw", "Pitch", "Roll")]
    return None if None in v else (v[0], v[1], v[2])


def _exif_time(exif: Image.Exif) -> float | None:
    raw = exif.get_ifd(_EXIF_IFD).get(_DATETIME_ORIGINAL) or exif.get(0x0132)
    try:
        when = dt.datetime.strptime(str(raw).strip("\x00 "), "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    return when.replace(tzinfo=dt.timezone.utc).timestamp()


def capture_meta(exif: Image.Exif, xmp: bytes | str | None) -> CaptureMeta:
    """GPS, capture time and DJI XMP attitude / altitude of one photo."""
    tags = parse_xmp(xmp)
    return CaptureMeta(gps=gps_from_exif(exif, tags), time=_exif_time(exif),
                       gimbal_ypr_deg=_xmp_triple(tags, "Gimbal"), flight_ypr_deg=_xmp_triple(tags, "Flight"),
                       relative_alt=_xmp_float(tags, "RelativeAltitude"),
                       absolute_alt=_xmp_float(tags, "AbsoluteAltitude"))


def read_meta(path: Path) -> CaptureMeta:
    """GPS, time and XMP attitude of an image file."""
    with Image.open(path) as im:
        return capture_meta(im.getexif(), im.info.get("xmp"))


def read_gps(path: Path) -> GpsFix | None:
    """EXIF GPS of an image file, or None."""
    return read_meta(path).gps


def _to_rgb8(im: Image.Image) -> Image.Image:
    """Any Pillow image -> 8-bit RGB; 16-bit and float data are rescaled by their range."""
    if im.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(im, dtype=np.float64)
        lo, hi = float(a.min()), float(a.max())
        # 16-bit data rarely spans the full range; stretch what is there rather than dim it.
        a = (a - lo) / (hi - lo) * 255.0 if hi > lo else np.zeros_like(a)
        im = Image.fromarray(np.round(a).astype(np.uint8), "L")
    if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info):
        im = im.convert("RGBA")
        # Transparent pixels carry arbitrary colours; put them on black so SIFT sees no texture.
        bg = Image.new("RGBA", im.size, (0, 0, 0, 255))
        im = Image.alpha_composite(bg, im)
    return im.convert("RGB")


def _needs_copy(im: Image.Image) -> bool:
    return im.mode != "RGB"


def _link_or_copy(src: Path, dst: Path) -> None:
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    try:
        os.symlink(src.resolve(), dst)
    except OSError:  # file systems without symlinks
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)


def prepare_images(folder: Path, out_dir: Path) -> ImageSet:
    """Validate the images in ``folder`` and expose them to COLMAP under ``out_dir``.

    Each usable image appears in ``out_dir`` under its own file name: a symlink to the
    original when it is 8-bit RGB, otherwise a normalised 8-bit RGB copy (EXIF kept for JPEG
    and PNG, so COLMAP still sees the focal length). Corrupt files are skipped with a warning.
    Raises SdlmvsError for a missing or empty folder or fewer than two usable images.
    """
    folder, out_dir = Path(folder), Path(out_dir)
    files = discover_images(folder)
    if folder.resolve() == out_dir.resolve():
        raise SdlmvsError(f"the workspace image folder must not be the input folder: {folder}")
    out_dir.mkdir(parents=True, exist_ok=True)
    images: list[ImageInfo] = []
    skipped: list[tuple[str, str]] = []
    for path in files:
        try:
            with Image.open(path) as im:
                im.load()  # decodes everything: raises on truncated or corrupt data
                exif = im.getexif()
                meta = capture_meta(exif, im.info.get("xmp"))
                make = str(exif.get(_EXIF_MAKE, "")).strip("\x00 ")
                model = str(exif.get(_EXIF_MODEL, "")).strip("\x00 ")
                w, h = im.size
                normalised = _needs_copy(im)
                if normalised:
                    rgb = _to_rgb8(im)
                    fmt = {".jpg": "JPEG", ".jpeg": "JPEG", ".png": "PNG"}.get(path.suffix.lower(), "TIFF")
                    # EXIF (focal length for COLMAP) is carried into JPEG/PNG copies; a TIFF's
                    # "EXIF" is its own image structure tags, which would corrupt the copy.
                    extra = {"quality": 95} if fmt == "JPEG" else {}
                    if fmt != "TIFF":
                        extra["exif"] = exif.tobytes()
                    with atomic_path(out_dir / path.name) as tmp:
                        rgb.save(tmp, format=fmt, **extra)
        except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as e:
            reason = f"{type(e).__name__}: {e}"
            logger.warning("skipping unreadable image %s (%s)", path.name, reason)
            skipped.append((path.name, reason))
            continue
        if not normalised:
            _link_or_copy(path, out_dir / path.name)
        images.append(ImageInfo(path.name, path, w, h, (make, model, w, h), meta.gps, normalised, meta))
    if len(images) < 2:
        raise SdlmvsError(f"need at least 2 readable images, found {len(images)} in {folder}"
                          + (f" ({len(skipped)} unreadable)" if skipped else ""))
    n_norm = sum(im.normalised for im in images)
    logger.info("%d images usable (%d normalised to 8-bit RGB), %d skipped", len(images), n_norm, len(skipped))
    return ImageSet(out_dir, images, skipped)
