"""Family-B texture tiles: photo crops of real drone images plus procedural patterns
(cellular, value-noise, brick, metal seams, glass panels, asphalt) unlike family A's
1/f Gaussian noise tiles.

Every tile is a periodic (N, N, 3) float32 linear-RGB pattern with mean luminance 1; a
surface multiplies it by its own tint (linear albedo). Tiles are sampled at metric (u, v)
with trilinear filtering over a wrap-around mip pyramid, chosen from the pixel footprint.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from ...errors import SdlmvsError
from ..texture import remap_points

# Tile ids of a scene's tile set (TileSet.tiles index).
(PHOTO_GREEN, PHOTO_GREY, PHOTO_FOLIAGE, GRAVEL, SOIL, BRICK, METAL, GLASS, ASPHALT,
 SHINGLE) = range(10)

_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)
_TILE = 512  # procedural tiles; photo tiles are twice as large (a 36 m period at 3.5 cm)


def _normalise(rgb: np.ndarray) -> np.ndarray:
    return (rgb / max(float((rgb @ _LUMA).mean()), 1e-6)).astype(np.float32)


def _grey(v: np.ndarray) -> np.ndarray:
    return np.repeat(v[..., None], 3, axis=-1).astype(np.float32)


def _periodic_upsample(grid: np.ndarray, n: int) -> np.ndarray:
    """Bicubic upsampling of a periodic (m, m) grid to (n, n), still periodic."""
    import cv2

    m = grid.shape[0]
    pad = np.pad(grid, 2, mode="wrap").astype(np.float32)
    big = cv2.resize(pad, ((m + 4) * n // m, (m + 4) * n // m), interpolation=cv2.INTER_CUBIC)
    o = 2 * n // m
    return big[o:o + n, o:o + n]


def value_noise(rng: np.random.Generator, n: int, base: int, octaves: int, gain: float) -> np.ndarray:
    """Fractal value noise (n, n), zero mean, unit std; octave k has 2**k * base cells and
    amplitude gain**k (gain 0.5-0.7: more low-frequency energy than family A's 1/f tiles)."""
    out = np.zeros((n, n), np.float32)
    for k in range(octaves):
        m = min(base * 2 ** k, n)
        out += gain ** k * _periodic_upsample(rng.random((m, m)), n)
    return (out - out.mean()) / out.std()


def worley(rng: np.random.Generator, n: int, points: int) -> tuple[np.ndarray, np.ndarray]:
    """Periodic cellular noise: distances (n, n) to the nearest and second-nearest of
    ``points`` random sites, in units of the mean site spacing."""
    from scipy.spatial import cKDTree

    sites = rng.random((points, 2)) * n
    tree = cKDTree(sites, boxsize=n)
    g = np.stack(np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5), -1).reshape(-1, 2)
    d, _ = tree.query(g, k=2)
    spacing = n / np.sqrt(points)
    return (d[:, 0].reshape(n, n) / spacing).astype(np.float32), (d[:, 1].reshape(n, n) / spacing).astype(np.float32)


def _gravel(rng, n):
    f1, f2 = worley(rng, n, 2500)
    stones = np.clip(1.4 * (f2 - f1), 0, 1) ** 0.5  # bright stones, dark gaps
    return _grey(0.6 + 0.5 * stones + 0.15 * value_noise(rng, n, 8, 5, 0.6))


def _soil(rng, n):
    v = value_noise(rng, n, 4, 7, 0.62)
    f1, _ = worley(rng, n, 60)
    clods = np.exp(-3 * f1)
    rgb = np.stack([1 + 0.25 * v, 0.9 + 0.2 * v, 0.7 + 0.15 * v], -1) * (0.8 + 0.5 * clods)[..., None]
    return np.clip(rgb, 0.05, None)


def _brick(rng, n):
    rows, per_row = 64, 16                       # 8 px courses, 32 px bricks
    h, w = n // rows, n // per_row
    y, x = np.mgrid[0:n, 0:n]
    course = y // h
    xs = x + (course % 2) * (w // 2)
    col = (xs // w) % per_row
    tint = rng.uniform(0.75, 1.25, (rows, per_row, 3)) * np.array([1.0, 0.72, 0.6])
    rgb = tint[course, col]
    mortar = ((y % h) < 1) | ((xs % w) < 1)
    rgb[mortar] = (0.9, 0.88, 0.84)
    return rgb * (1 + 0.12 * value_noise(rng, n, 32, 3, 0.5))[..., None]


def _metal(rng, n):
    x = np.arange(n)
    seam = 32
    profile = 0.85 + 0.25 * np.cos(2 * np.pi * x / 8.0)   # corrugation
    profile[(x % seam) < 2] = 0.45                       # standing seams
    v = np.tile(profile, (n, 1)) * (1 + 0.1 * value_noise(rng, n, 4, 4, 0.5))
    return _grey(v)


def _glass(rng, n):
    panel = 32
    y, x = np.mgrid[0:n, 0:n]
    tone = rng.uniform(0.6, 1.4, (n // panel, n // panel))
    v = tone[y // panel, x // panel]
    mullion = ((x % panel) < 3) | ((y % panel) < 3)
    rgb = _grey(v) * np.array([0.8, 0.95, 1.1])
    rgb[mullion] = (2.5, 2.5, 2.4)
    return rgb


def _asphalt(rng, n):
    import cv2

    grain = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 0.8)
    f1, f2 = worley(rng, n, 40)
    cracks = (f2 - f1) < 0.03
    v = 1 + 0.35 * grain / grain.std() + 0.2 * value_noise(rng, n, 4, 4, 0.6)
    v[cracks] *= 0.35
    return _grey(np.clip(v, 0.1, None))


def _shingle(rng, n):
    rows, per_row = 32, 24
    h = n // rows
    y, x = np.mgrid[0:n, 0:n]
    course = y // h
    w = n / per_row
    xs = x + (course % 2) * w / 2
    col = (xs // w).astype(int) % per_row
    tone = rng.uniform(0.7, 1.3, (rows, per_row))
    v = tone[course, col] * (0.7 + 0.5 * ((y % h) / h))  # shadow line at each course
    return _grey(v * (1 + 0.1 * value_noise(rng, n, 16, 3, 0.5)))


@functools.lru_cache(maxsize=4)
def _photos(photo_dir: str) -> tuple:
    """The drone photos of ``photo_dir`` at half resolution, linear RGB float32 (cached)."""
    import cv2

    paths = sorted(p for p in Path(photo_dir).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if not paths:
        raise SdlmvsError(f"{photo_dir}: no photos for family-B photo textures")
    out = []
    for p in paths:
        bgr = cv2.imread(str(p), cv2.IMREAD_REDUCED_COLOR_2)
        if bgr is None:
            raise SdlmvsError(f"{p}: cannot read photo")
        out.append(bgr)
    return tuple(out)


def _photo_class(rgb: np.ndarray) -> str:
    r, g, b = (float(rgb[..., k].mean()) for k in range(3))
    sat = (max(r, g, b) - min(r, g, b)) / max(max(r, g, b), 1e-6)
    if g > 1.15 * r and g > 1.1 * b:
        # Tree canopy is darker and rougher than lawns.
        return "foliage" if rgb.mean() < 0.12 and rgb.std() > 0.06 else "green"
    return "grey" if sat < 0.15 else "other"


def _photo_tile(rng: np.random.Generator, photos: tuple, want: str, n: int) -> np.ndarray:
    """A mirror-periodic (n, n, 3) tile from a random crop of class ``want`` (green / grey / foliage)."""
    crop = None
    for _ in range(400):
        img = photos[int(rng.integers(len(photos)))]
        h, w = img.shape[:2]
        y, x = int(rng.integers(0, h - n // 2)), int(rng.integers(0, w - n // 2))
        c = (img[y:y + n // 2, x:x + n // 2, ::-1].astype(np.float32) / 255.0) ** 2.2
        if _photo_class(c) == want:
            crop = c
            break
        if crop is None and want != "foliage" and _photo_class(c) in ("green", "foliage", "grey"):
            crop = c  # keep a usable fall-back if the wanted class is rare in these photos
    if crop is None:
        raise SdlmvsError(f"no photo crop of class '{want}' found for family-B textures")
    # Mirror the crop into a seamless periodic tile.
    top = np.concatenate([crop, crop[:, ::-1]], 1)
    return np.concatenate([top, top[::-1]], 0)


class TileSet:
    """The texture tiles of one family-B scene, with wrap-around mip pyramids.

    ``texel[k]`` is the size in metres of a level-0 texel of tile k.
    """

    def __init__(self, seed: int, photo_dir: str | None):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB7E7]))
        n = _TILE
        if photo_dir is not None:
            photos = _photos(str(photo_dir))
            photo = [_photo_tile(rng, photos, c, 2 * n) for c in ("green", "grey", "foliage")]
        else:  # procedural stand-ins (only for tests without the photos)
            photo = [np.stack([0.7 + 0.2 * v, 1 + 0.2 * v, 0.5 + 0.1 * v], -1)
                     for v in (value_noise(rng, n, 8, 6, 0.7) for _ in range(3))]
        tiles = photo + [_gravel(rng, n), _soil(rng, n), _brick(rng, n), _metal(rng, n),
                         _glass(rng, n), _asphalt(rng, n), _shingle(rng, n)]
        # Metric texel sizes: photos at about their own GSD (half-res Brighton: ~3.5 cm).
        self.texel = np.array([rng.uniform(0.03, 0.045), rng.uniform(0.03, 0.045), rng.uniform(0.025, 0.04),
                               0.01, 0.04, 0.03, 0.04, 0.06, 0.015, 0.02])
        self.levels = [_pyramid(_normalise(np.clip(t, 0, None))) for t in tiles]

    def sample(self, tile: int, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear samples (P, 3) of ``tile`` at metric (u, v) for pixel footprints (P,) metres."""
        levels, texel = self.levels[tile], float(self.texel[tile])
        lod = np.clip(np.log2(np.maximum(footprint, 1e-6) / texel), 0, len(levels) - 1.001)
        lo = np.floor(lod).astype(np.int64)
        frac = (lod - lo).astype(np.float32)[:, None]
        out = np.zeros((len(u), 3), np.float32)
        for level in np.flatnonzero(np.bincount(lo)):
            sel = np.flatnonzero(lo == level)
            a = _bilinear(levels[level], texel * 2 ** level, u[sel], v[sel])
            b = _bilinear(levels[level + 1], texel * 2 ** (level + 1), u[sel], v[sel])
            out[sel] = a + (b - a) * frac[sel]
        return out


def _pyramid(tile: np.ndarray) -> list[np.ndarray]:
    import cv2

    levels = [tile]
    while levels[-1].shape[0] > 8:
        t = levels[-1]
        p = 4  # wrap-pad so the periodic tile stays seamless at every level
        down = cv2.pyrDown(np.pad(t, ((p, p), (p, p), (0, 0)), mode="wrap"))
        levels.append(np.ascontiguousarray(down[p // 2:p // 2 + t.shape[0] // 2, p // 2:p // 2 + t.shape[1] // 2]))
    return levels


def _bilinear(tile: np.ndarray, texel: float, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    import cv2

    size = tile.shape[0]
    x = np.mod(u / texel, size).astype(np.float32)  # wrap in float64 first (fine texels)
    y = np.mod(v / texel, size).astype(np.float32)
    return remap_points(tile, x, y, cv2.BORDER_WRAP)


def default_photo_dir() -> Path:
    """``shared/data/brighton_beach/images`` beside the repository (development checkouts)."""
    return Path(__file__).resolve().parents[4] / "shared" / "data" / "brighton_beach" / "images"
