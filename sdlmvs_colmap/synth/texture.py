"""Procedural surface textures evaluated at ray hits, anti-aliased by a mip pyramid.

Fine detail comes from two periodic noise tiles with equal energy per octave (amplitude
~ 1/frequency), so there is contrast at every scale down to ``texel`` (a few centimetres,
finer than any GSD used here). The tiles have incommensurate periods and one is rotated, so
their sum never repeats within a town (SIFT sees no duplicates). Each pixel samples the mip
level matching its ground footprint, so texture does not alias into view-dependent noise.
"""
from __future__ import annotations

import numpy as np

from .town import FACADE, GROUND, MARKER, ROOF_FLAT, ROOF_GABLE, TREE, Town

_MAX_REMAP = 32000


def remap_points(img: np.ndarray, x: np.ndarray, y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear samples of ``img`` (H, W[, C]) at pixel-centre coordinates (P,): (P[, C])."""
    import cv2

    p = len(x)
    if p == 0:
        return np.zeros((0, *img.shape[2:]), img.dtype)
    # Fold the point list into a 2D map: cv2.remap needs fewer than SHRT_MAX rows and columns.
    cols = min(p, _MAX_REMAP)
    rows = -(-p // cols)
    pad = rows * cols - p
    xm = np.pad(x, (0, pad)).reshape(rows, cols)
    ym = np.pad(y, (0, pad)).reshape(rows, cols)
    out = cv2.remap(img, xm, ym, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * cols, *img.shape[2:])[:p]


class NoiseTile:
    """A periodic (N, N) noise tile and its band-limited mip levels.

    Level L has N / 2**L texels of ``texel * 2**L`` metres; it is the level-0 tile with the
    frequencies above its Nyquist limit removed (exact, by cropping the spectrum).
    """

    def __init__(self, seed: int, n: int = 1024, texel: float = 0.03, min_size: int = 16):
        rng = np.random.default_rng(seed)
        f = np.fft.fftfreq(n) * n
        fr = np.hypot(f[None, :], f[:, None])
        fr[0, 0] = 1.0
        spec = (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))) / fr
        spec[0, 0] = 0.0
        spec[fr < 2] = 0.0  # no variation at the scale of the whole tile
        shifted = np.fft.fftshift(spec)
        scale = None
        self.levels, self.texel = [], texel
        size = n
        while size >= min_size:
            lo = (n - size) // 2
            crop = np.fft.ifftshift(shifted[lo:lo + size, lo:lo + size])
            tile = np.fft.ifft2(crop).real * (size * size) / (n * n)
            if scale is None:
                scale = 1.0 / tile.std()
            self.levels.append((tile * scale).astype(np.float32))
            size //= 2

    def sample(self, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear sample at metric coordinates (u, v) for a pixel footprint (metres), (P,)."""
        lod = np.log2(np.maximum(footprint, 1e-6) / self.texel)
        lod = np.clip(lod, 0, len(self.levels) - 1.001)
        lo = np.floor(lod).astype(np.int64)
        frac = (lod - lo).astype(np.float32)
        out = np.zeros(u.shape, np.float32)
        for level in np.flatnonzero(np.bincount(lo)):
            sel = np.flatnonzero(lo == level)
            a = self._bilinear(int(level), u[sel], v[sel])
            b = self._bilinear(int(level) + 1, u[sel], v[sel])
            out[sel] = a + (b - a) * frac[sel]
        return out

    def _bilinear(self, level: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        import cv2

        tile = self.levels[level]
        size = tile.shape[0]
        t = self.texel * 2 ** level
        # Wrap in float64 first: float32 metric coordinates would lose the fine texels.
        x = np.mod(u / t, size).astype(np.float32)
        y = np.mod(v / t, size).astype(np.float32)
        return remap_points(tile, x, y, cv2.BORDER_WRAP)


class TownTextures:
    """The two detail tiles of a town (built once per town, from its seed)."""

    def __init__(self, seed: int):
        self.a = NoiseTile(seed * 2 + 11, texel=0.03)
        self.b = NoiseTile(seed * 2 + 12, texel=0.0437)
        ang = np.radians(37.0)
        self.rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])

    def detail(self, u, v, footprint):
        """Zero-mean, roughly unit-variance aperiodic detail at metric (u, v), (P,) float32."""
        ur = self.rot[0, 0] * u + self.rot[0, 1] * v + 17.3
        vr = self.rot[1, 0] * u + self.rot[1, 1] * v - 5.1
        return 0.7071 * (self.a.sample(u, v, footprint) + self.b.sample(ur, vr, footprint))


def textures_of(town: Town) -> TownTextures:
    if town._textures is None:
        town._textures = TownTextures(town.seed % (2 ** 30))
    return town._textures


def _ground_lookup(town: Town, x, y):
    import cv2

    cell = town.options.ground_raster_cell
    gx = ((x + town.half) / cell - 0.5).astype(np.float32)
    gy = ((y + town.half) / cell - 0.5).astype(np.float32)
    rgb = remap_points(town.ground_rgb, gx, gy, cv2.BORDER_REPLICATE)
    amp = remap_points(town.ground_detail, gx, gy, cv2.BORDER_REPLICATE)
    return rgb, amp


def _line_coverage(dist, half_width, footprint):
    """Fraction of a pixel footprint covered by a line at distance ``dist`` (box filter)."""
    return np.clip((half_width + footprint / 2 - dist) / footprint, 0, 1) * np.minimum(
        1, 2 * half_width / footprint)


def _road_markings(town: Town, x, y, footprint):
    """Coverage in [0, 1] of dashed centre lines and edge lines of roads, (P,) float32."""
    mark = np.zeros(x.shape, np.float64)
    for axis, c, w in town.roads:
        across, along = (x, y) if axis == 0 else (y, x)
        d = np.abs(across - c)
        near = d < w / 2 + footprint
        if not near.any():
            continue
        dash = np.mod(along[near] + 0.37 * c, 6.0) < 3.0
        centre = _line_coverage(d[near], 0.075, footprint[near]) * dash
        edge = _line_coverage(np.abs(d[near] - (w / 2 - 0.35)), 0.075, footprint[near])
        mark[near] = np.maximum(mark[near], np.maximum(centre, edge))
    return mark.astype(np.float32)


def shade_albedo(town: Town, points: np.ndarray, prim: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Linear albedo (P, 3) float32 at hit points (P, 3) on triangles ``prim`` (P,).

    ``footprint`` (P,) is the metric size of the pixel on the surface (for the mip level).
    """
    tex = textures_of(town)
    out = np.empty((len(points), 3), np.float32)
    mat = town.material[prim]
    x, y, z = (points[:, k].astype(np.float64) for k in range(3))

    sel = np.flatnonzero(mat == GROUND)
    if len(sel):
        rgb, amp = _ground_lookup(town, x[sel], y[sel])
        det = tex.detail(x[sel], y[sel], footprint[sel])
        rgb = rgb * np.clip(1 + amp * det, 0.2, 2.5)[:, None]
        mark = _road_markings(town, x[sel], y[sel], footprint[sel])
        out[sel] = rgb * (1 - mark[:, None]) + 0.75 * mark[:, None]

    sel = np.flatnonzero(mat == ROOF_FLAT)
    if len(sel):  # weakly textured: faint detail only
        det = tex.detail(x[sel], y[sel], footprint[sel])
        out[sel] = town.albedo[prim[sel]] * (1 + 0.04 * det)[:, None]

    sel = np.flatnonzero(mat == ROOF_GABLE)
    if len(sel):  # tile rows across the slope direction
        p = prim[sel]
        s = x[sel] * town.u_axis[p, 0] + y[sel] * town.u_axis[p, 1]
        phase = np.mod(s / town.spacing[p], 1.0)
        rows = 0.78 + 0.3 * phase  # a dark seam at the top of each row of tiles
        det = tex.detail(x[sel] + 3.1 * z[sel], y[sel], footprint[sel])
        out[sel] = town.albedo[p] * (rows * (1 + 0.22 * det))[:, None]

    sel = np.flatnonzero(mat == FACADE)
    if len(sel):  # wall with a grid of windows: u along the wall, z up
        p = prim[sel]
        u = x[sel] * town.u_axis[p, 0] + y[sel] * town.u_axis[p, 1]
        pitch = town.spacing[p]
        fu = np.mod(u / pitch, 1.0)
        fz = np.mod(z[sel] / 3.0, 1.0)
        window = (np.abs(fu - 0.5) < 0.22) & (np.abs(fz - 0.55) < 0.22)
        det = tex.detail(u, z[sel], footprint[sel])
        wall = town.albedo[p] * (1 + 0.2 * det)[:, None]
        glass = np.array([0.06, 0.08, 0.1], np.float32) * (1 + 0.3 * det)[:, None]
        out[sel] = np.where(window[:, None], glass, wall)

    sel = np.flatnonzero(mat == TREE)
    if len(sel):  # foliage: strong fine contrast
        det = tex.detail(x[sel] + 0.7 * z[sel], y[sel] - 0.4 * z[sel], footprint[sel])
        out[sel] = town.albedo[prim[sel]] * np.clip(1 + 0.6 * det, 0.15, 3.0)[:, None]

    sel = np.flatnonzero(mat == MARKER)
    out[sel] = 1.0
    return out
