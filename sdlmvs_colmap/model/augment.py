"""Per-view domain randomisation of training images (our addition; the paper trains on WHU).

Real flights differ from the synthetic towns in radiometry and optics, and differently in
every photo: auto exposure and white balance, clouds and cast shadows that move between
shots, sun glints on roofs, cars and water, motion blur, sensor noise, JPEG compression and
lens vignetting. :func:`randomize_views` draws each effect independently per view with
probability ``p``, so the views of one sample disagree the way real photos do and the
network must match structure, not brightness. Geometry (depth, cameras) is untouched.

:func:`retexture_views` changes the scene instead: it replaces part of every view's fine
texture with one new pattern fixed in world space, so the views still agree where the scene
does and the network meets textures the generator never made. The pattern is procedural
(:func:`world_texture`) or, given photos, a photo laid over the scene (:func:`photo_texture`):
FlyingThings3D's lesson (Mayer et al. 2016) that stereo networks trained on objects textured
with arbitrary photos generalise, because the photos bring natural images' statistics.

Deterministic: every draw comes from the caller's ``numpy.random.Generator``.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import SdlmvsError


def randomize_views(stack: np.ndarray, rng: np.random.Generator, p: float) -> np.ndarray:
    """Randomised copy of ``stack`` (N, H, W, 3) float32 RGB in [0, 1]; ``p`` in [0, 1] is the
    probability of each effect per view (0 returns the input unchanged)."""
    if p <= 0:
        return stack
    out = np.empty_like(stack)
    for i, img in enumerate(stack):
        out[i] = _randomize(img, rng, p)
    return out


def _randomize(img: np.ndarray, rng: np.random.Generator, p: float) -> np.ndarray:
    h, w = img.shape[:2]
    img = img.copy()
    if rng.random() < p:  # white balance and a tone curve (another camera's processing)
        img = img * rng.uniform(0.85, 1.15, 3).astype(np.float32)
        img = np.clip(img, 0, 1) ** np.float32(rng.uniform(0.8, 1.25))
    if rng.random() < p:  # a cloud or cast shadow that is not where the other views have it
        img *= 1 - np.float32(rng.uniform(0.3, 0.7)) * _blob_mask(rng, h, w)[..., None]
    if rng.random() < p:  # specular glints: small saturated spots in this view only
        img += _glints(rng, h, w)[..., None]
    if rng.random() < p:  # vignetting with an off-centre optical axis
        cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / np.float32(max(w, h) ** 2 / 2)
        img *= (1 - np.float32(rng.uniform(0.1, 0.4)) * r2)[..., None]
    if rng.random() < p:  # defocus or motion blur
        img = _blur(img, rng)
    if rng.random() < p:  # read + shot noise
        sigma = np.sqrt(rng.uniform(0.002, 0.02) ** 2 + rng.uniform(0, 0.0008) * np.clip(img, 0, 1))
        img = img + (sigma * rng.standard_normal(img.shape)).astype(np.float32)
    img = np.clip(img, 0, 1)
    if rng.random() < p:  # JPEG re-compression (block artefacts, chroma subsampling)
        q = int(rng.integers(35, 91))
        ok, buf = cv2.imencode(".jpg", np.rint(img * 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, q])
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).astype(np.float32) / 255.0
    return img.astype(np.float32, copy=False)


def _blob_mask(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Soft-edged random blobs (H, W) in [0, 1], covering a random 10-50 % of the view."""
    grid = rng.random((max(2, h // 32), max(2, w // 32))).astype(np.float32)
    noise = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
    threshold = np.quantile(noise, rng.uniform(0.5, 0.9))
    soft = rng.uniform(0.02, 0.1)
    return np.clip((noise - threshold) / soft, 0, 1)


def _glints(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A few Gaussian highlights (H, W), peak 0.3-0.9, radius 1-6 px."""
    out = np.zeros((h, w), np.float32)
    for _ in range(int(rng.integers(1, 6))):
        x, y = rng.integers(0, w), rng.integers(0, h)
        r = rng.uniform(1.0, 6.0)
        k = int(3 * r) + 1
        y0, y1, x0, x1 = max(0, y - k), min(h, y + k + 1), max(0, x - k), min(w, x + k + 1)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        out[y0:y1, x0:x1] += rng.uniform(0.3, 0.9) * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * r * r))
    return out


def _blur(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Gaussian defocus (sigma 0.4-1.2 px) or a linear motion blur of 2-5 px."""
    if rng.random() < 0.5:
        return cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.4, 1.2)))
    length = int(rng.integers(2, 6))
    kernel = np.zeros((2 * length + 1, 2 * length + 1), np.float32)
    angle = rng.uniform(0, np.pi)
    for t in np.linspace(-length / 2, length / 2, 2 * length + 1):
        kernel[int(round(length + t * np.sin(angle))), int(round(length + t * np.cos(angle)))] = 1
    return cv2.filter2D(img, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


def world_texture(points: np.ndarray, rng: np.random.Generator, terms: tuple[int, int] = (3, 16),
                  wavelength_m: tuple[float, float] = (0.6, 10.0)) -> np.ndarray:
    """A random solid texture at world ``points`` (..., 3) metres, NaN = no surface: (..., 3)
    float32 RGB factors around 1, and exactly 1 where a point is NaN.

    A sum of plane waves (their count drawn from ``terms``: few give regular rows and plaids,
    many an irregular noise) with random 3-D directions (so facades are textured as well as
    roofs and ground), log-uniform wavelengths (the shortest is 3 px at the training sets'
    coarsest GSD after a 0.5 resize, so views sample it alike), amplitudes growing as
    sqrt(wavelength) as natural images' spectra fall, and RGB tints; normalised to unit spread
    and pushed through ``tanh`` with a random gain: smooth mottling at low gain, hard-edged
    patches (tiles, paving, markings) at high gain. A solid texture needs no surface
    parametrisation, and one drawn pattern gives every view the same albedo at a point.
    """
    terms = int(rng.integers(terms[0], terms[1] + 1))
    d = rng.standard_normal((terms, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lam = np.exp(rng.uniform(np.log(wavelength_m[0]), np.log(wavelength_m[1]), terms))
    amp = rng.uniform(0.3, 1.0, terms) * np.sqrt(lam / wavelength_m[1])
    phase = rng.uniform(0, 2 * np.pi, terms)
    tint = rng.uniform(0.6, 1.4, (terms, 3))
    gain = rng.uniform(0.5, 4.0)
    valid = np.isfinite(points).all(-1)
    x = np.where(valid[..., None], points, 0.0)
    if valid.any():  # one origin for the whole call, so all its views share the pattern
        x = x - points[valid].mean(axis=0)
    x = x.astype(np.float32)  # centred: a few hundred metres, well inside float32's phase precision
    waves = np.sin(x @ (2 * np.pi * d / lam[:, None]).T.astype(np.float32) + phase.astype(np.float32))
    waves *= amp.astype(np.float32)  # (..., terms)
    spread = np.sqrt((amp ** 2).sum() / 2)
    t = np.tanh(gain * waves.sum(-1) / spread) / np.tanh(gain)  # (...,) in [-1, 1]
    weight = np.abs(waves)
    colour = weight @ tint / (weight.sum(-1, keepdims=True) + 1e-6)  # the strongest terms' tint
    factor = 1 + t[..., None] * colour * np.float32(rng.uniform(0.2, 0.6))
    return np.where(valid[..., None], factor, 1.0).astype(np.float32)


def load_texture_photos(folder: str | Path, max_side: int = 1024) -> tuple[np.ndarray, ...]:
    """The JPEG/PNG photos of ``folder`` (sorted by name) as (H, W, 3) float32 RGB in [0, 1],
    shrunk to at most ``max_side`` pixels a side; greyscale ones are repeated over RGB."""
    folder = Path(folder)
    paths = sorted(p for p in folder.glob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    photos = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)  # BGR uint8, greyscale expanded
        if img is None or min(img.shape[:2]) < 32:
            continue
        k = max_side / max(img.shape[:2])
        if k < 1:
            img = cv2.resize(img, (round(img.shape[1] * k), round(img.shape[0] * k)), interpolation=cv2.INTER_AREA)
        photos.append(np.ascontiguousarray(img[..., ::-1], np.float32) / 255.0)
    if not photos:
        raise SdlmvsError(f"{folder}: no readable .jpg or .png photos for the texture")
    return tuple(photos)


def _mirror(x: np.ndarray, n: int) -> np.ndarray:
    """Coordinates ``x`` folded into [0, n - 1] by mirroring (a tiling without seams)."""
    period = 2.0 * (n - 1)
    return (n - 1) - np.abs(np.mod(x, period) - (n - 1))


def photo_texture(points: np.ndarray, rng: np.random.Generator, photos: tuple[np.ndarray, ...],
                  scale_m: tuple[float, float] = (0.02, 0.25), shear: float = 1.0) -> np.ndarray:
    """One of ``photos`` laid over world ``points`` (N, H, W, 3) metres (NaN = no surface):
    (N, H, W, 3) float32 RGB factors around 1 (the photo over its mean colour, at a random
    contrast in [0.4, 1]), exactly 1 where a point is NaN.

    The photo is a planar map of the world: rotated by a random angle, ``scale_m`` metres a
    photo pixel (log-uniform), mirrored without seams past its edges, and sheared by up to
    ``shear`` x the height so facades get texture too (a plain top-down map would smear one
    column of the photo down each wall). Being a function of the point alone, it gives every
    view the same albedo at a point. Detail finer than half the views' ground sample distance
    (from the first view's neighbouring points) is blurred away first, so no view aliases it
    differently from another.
    """
    photo = photos[int(rng.integers(len(photos)))]
    h_p, w_p = photo.shape[:2]
    scale = float(np.exp(rng.uniform(np.log(scale_m[0]), np.log(scale_m[1]))))
    angle = rng.uniform(0, 2 * np.pi)
    a, b = rng.uniform(-shear, shear, 2)
    u0, v0 = rng.uniform(0, w_p), rng.uniform(0, h_p)
    contrast = np.float32(rng.uniform(0.4, 1.0))
    valid = np.isfinite(points).all(-1)
    if not valid.any():
        return np.ones(points.shape, np.float32)
    step = np.linalg.norm(np.diff(points[0], axis=1), axis=-1)
    step = step[np.isfinite(step)]
    gsd = float(np.median(step)) if step.size else scale
    sigma = 0.5 * gsd / scale  # photo pixels
    if sigma > 0.3:
        photo = cv2.GaussianBlur(photo, (0, 0), sigma)
    x = np.where(valid[..., None], points - points[valid].mean(axis=0), 0.0)
    c, s = np.cos(angle), np.sin(angle)
    u = _mirror(((c * x[..., 0] - s * x[..., 1]) + a * x[..., 2]) / scale + u0, w_p).astype(np.float32)
    v = _mirror(((s * x[..., 0] + c * x[..., 1]) + b * x[..., 2]) / scale + v0, h_p).astype(np.float32)
    mean = photo.reshape(-1, 3).mean(axis=0) + 1e-3
    out = np.ones(points.shape, np.float32)
    for i in range(points.shape[0]):
        tex = cv2.remap(photo, u[i], v[i], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        factor = 1 + contrast * (tex / mean - 1)
        out[i] = np.where(valid[i][..., None], np.clip(factor, 0.2, 2.5), 1.0)
    return out


def retexture_views(stack: np.ndarray, points: np.ndarray, rng: np.random.Generator,
                    photos: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
    """``stack`` (N, H, W, 3) float32 RGB in [0, 1] with each view's world points (N, H, W, 3)
    (from its own depth map, NaN = none): a copy whose fine texture is replaced, by a random
    fraction in [0.3, 0.9], with one pattern over the views' local mean (a Gaussian blur of
    2-6 px), which keeps shading, shadows and the scene's large shapes. The pattern is a
    :func:`photo_texture` of ``photos`` when given, else a :func:`world_texture`."""
    factor = photo_texture(points, rng, photos) if photos else world_texture(points, rng)
    beta = np.float32(rng.uniform(0.3, 0.9))
    radius = float(rng.uniform(2.0, 6.0))
    out = np.empty_like(stack)
    for i, img in enumerate(stack):
        mean = cv2.GaussianBlur(img, (0, 0), radius)
        out[i] = np.clip((1 - beta) * img + beta * mean * factor[i], 0, 1)
    return out
