"""Procedural 2.5D towns: terrain relief, roads, buildings (flat and gable roofs), trees.

World frame: local metres, x east, y north, z up. A town covers the square
``[-size/2, size/2]^2``. Everything is a deterministic function of the seed.

The town is one triangle mesh plus per-triangle material attributes that
:mod:`sdlmvs_colmap.synth.texture` turns into albedo at ray hits. Occlusion comes for
free: buildings and tree crowns hide facades and ground between views.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Per-triangle material ids.
GROUND, ROOF_FLAT, ROOF_GABLE, FACADE, TREE, MARKER = 0, 1, 2, 3, 4, 5

# Ground classes of the ground raster.
GRASS, SOIL, PAVEMENT, ROAD = 0, 1, 2, 3

_GROUND_RGB = {  # linear albedo of each ground class
    GRASS: (0.16, 0.26, 0.09),
    SOIL: (0.33, 0.25, 0.17),
    PAVEMENT: (0.36, 0.34, 0.31),
    ROAD: (0.11, 0.11, 0.12),
}
_ROOF_RGB = np.array([(0.45, 0.16, 0.10), (0.30, 0.12, 0.09), (0.22, 0.22, 0.24),
                      (0.40, 0.30, 0.22), (0.18, 0.20, 0.26)])
_FLAT_ROOF_RGB = np.array([(0.42, 0.42, 0.41), (0.30, 0.30, 0.31), (0.52, 0.50, 0.46)])
_FACADE_RGB = np.array([(0.62, 0.58, 0.50), (0.55, 0.45, 0.36), (0.66, 0.64, 0.62),
                        (0.48, 0.40, 0.34), (0.58, 0.54, 0.44)])


@dataclass
class TownOptions:
    """Parameters of a procedural town (metres unless stated)."""

    size: float = 260.0                 # side of the square town
    terrain_relief: float = 4.0         # peak-to-peak scale of the smooth terrain
    slope_deg: float = 0.0              # a planar slope under the relief...
    slope_azimuth_deg: float = 0.0      # ...rising towards this compass direction
    terrain_cell: float = 2.0           # terrain mesh spacing
    road_spacing: tuple[float, float] = (45.0, 75.0)
    road_width: tuple[float, float] = (6.0, 9.0)
    building_fill: float = 0.30         # target fraction of block area under roofs
    building_size: tuple[float, float] = (8.0, 26.0)
    building_height: tuple[float, float] = (4.0, 24.0)
    gable_fraction: float = 0.5
    # Slender flat-roofed towers among the buildings: large disparities, long occlusion shadows
    # in the sources and tall facades, what the blocks of building_height rarely give.
    tower_fraction: float = 0.0         # chance that a placed building is a tower
    tower_size: tuple[float, float] = (6.0, 16.0)
    tower_height: tuple[float, float] = (25.0, 60.0)
    tree_density: float = 0.008         # trees per square metre of free ground
    ground_raster_cell: float = 0.25    # resolution of the ground class / colour raster
    sun_elevation_deg: tuple[float, float] = (30.0, 60.0)


@dataclass
class Town:
    """A generated town: mesh, per-triangle materials, ground raster and sun.

    Attributes:
        vertices: (V, 3) float32, world metres.
        triangles: (T, 3) int32 vertex indices, counter-clockwise seen from outside.
        material: (T,) uint8 material id (GROUND, ROOF_FLAT, ...).
        albedo: (T, 3) float32 linear base colour of each triangle.
        u_axis: (T, 2) float32 horizontal texture direction (along a facade; down a roof slope).
        spacing: (T,) float32 pattern spacing (window pitch of facades, tile rows of roofs).
        ground_rgb: (Hg, Wg, 3) float32 ground albedo raster; row 0 at y = -size/2.
        ground_detail: (Hg, Wg) float32 amplitude of the fine ground texture.
        roads: list of (axis, centre, width); axis 0 = road along y at x = centre.
        sun_dir: (3,) unit vector towards the sun.
        seed: the seed it was made from.
    """

    options: TownOptions
    seed: int
    vertices: np.ndarray
    triangles: np.ndarray
    material: np.ndarray
    albedo: np.ndarray
    u_axis: np.ndarray
    spacing: np.ndarray
    ground_rgb: np.ndarray
    ground_detail: np.ndarray
    roads: list
    sun_dir: np.ndarray
    _terrain_coef: np.ndarray = field(repr=False)
    _scene: object = field(default=None, repr=False)
    gcp_centres: np.ndarray | None = field(default=None, repr=False)  # ground targets (synth.flight)
    _textures: object = field(default=None, repr=False)

    @property
    def half(self) -> float:
        return self.options.size / 2

    def ground_height(self, x, y) -> np.ndarray:
        """Smooth terrain height z(x, y) (the mesh interpolates it linearly between nodes)."""
        return _terrain(np.asarray(x, np.float64), np.asarray(y, np.float64), self._terrain_coef,
                        _slope_gradient(self.options))

    @property
    def scene(self):
        """Open3D ``RaycastingScene`` of the mesh (built on first use, geometry id 0)."""
        if self._scene is None:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(self.vertices),
                                o3d.core.Tensor(self.triangles.astype(np.uint32)))
            self._scene = scene
        return self._scene

    def dsm(self, x0: float, y0: float, x1: float, y1: float, cell: float) -> np.ndarray:
        """Ground-truth surface heights on a north-up grid, by vertical ray casting.

        The grid has ``H = round((y1 - y0) / cell)`` rows and ``W = round((x1 - x0) / cell)``
        columns; cell (row, col) is centred at ``(x0 + (col + 0.5) * cell, y1 - (row + 0.5) * cell)``
        (row 0 is the northern edge, as in a GeoTIFF). Returns (H, W) float32 heights of the
        highest surface; NaN where no surface (outside the town).
        """
        w = int(round((x1 - x0) / cell))
        h = int(round((y1 - y0) / cell))
        xs = x0 + (np.arange(w) + 0.5) * cell
        ys = y1 - (np.arange(h) + 0.5) * cell
        gx, gy = np.meshgrid(xs, ys)
        top = float(self.vertices[:, 2].max()) + 10.0
        rays = np.zeros((h * w, 6), np.float32)
        rays[:, 0], rays[:, 1], rays[:, 2] = gx.ravel(), gy.ravel(), top
        rays[:, 5] = -1.0
        import open3d as o3d

        t = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
        z = np.where(np.isfinite(t), top - t, np.nan)
        return z.reshape(h, w).astype(np.float32)


def _slope_gradient(o: TownOptions) -> tuple[float, float]:
    g = np.tan(np.radians(o.slope_deg))
    a = np.radians(o.slope_azimuth_deg)
    return float(g * np.sin(a)), float(g * np.cos(a))


def _terrain(x, y, coef, gradient=(0.0, 0.0)):
    # coef rows: (amplitude, kx, ky, phase); a sum of a few long-wavelength waves on a plane.
    z = gradient[0] * x + gradient[1] * y + np.zeros(np.broadcast(x, y).shape)
    for a, kx, ky, ph in coef:
        z += a * np.sin(kx * x + ky * y + ph)
    return z


class _MeshBuilder:
    def __init__(self):
        self.v, self.t, self.mat, self.rgb, self.uax, self.sp = [], [], [], [], [], []
        self.nv = 0

    def add(self, verts, tris, material, rgb, u_axis=(1.0, 0.0), spacing=1.0):
        verts = np.asarray(verts, np.float64)
        tris = np.asarray(tris, np.int64)
        self.v.append(verts)
        self.t.append(tris + self.nv)
        self.nv += len(verts)
        n = len(tris)
        self.mat.append(np.full(n, material, np.uint8))
        self.rgb.append(np.broadcast_to(np.asarray(rgb, np.float32), (n, 3)))
        self.uax.append(np.broadcast_to(np.asarray(u_axis, np.float32), (n, 2)))
        self.sp.append(np.full(n, spacing, np.float32))

    def arrays(self):
        return (np.concatenate(self.v).astype(np.float32), np.concatenate(self.t).astype(np.int32),
                np.concatenate(self.mat), np.concatenate(self.rgb).astype(np.float32),
                np.concatenate(self.uax).astype(np.float32), np.concatenate(self.sp))


def _quad(a, b, c, d):
    """Two triangles of the quad a-b-c-d (counter-clockwise seen from outside)."""
    return [a, b, c, d], [[0, 1, 2], [0, 2, 3]]


def _add_building(mb, rng, x0, y0, x1, y1, zb, ze, gable, roof_rgb, facade_rgb):
    """Box from base zb to eaves ze on footprint [x0,x1]x[y0,y1]; flat or gable roof."""
    window = float(rng.uniform(2.4, 4.0))
    along_x = (x1 - x0) >= (y1 - y0)
    ridge = float(rng.uniform(2.0, 5.0)) if gable else 0.0
    xm, ym = (x0 + x1) / 2, (y0 + y1) / 2
    # Walls, outward normals: south (-y), east (+x), north (+y), west (-x).
    walls = [((x0, y0), (x1, y0), (1, 0)), ((x1, y0), (x1, y1), (0, 1)),
             ((x1, y1), (x0, y1), (-1, 0)), ((x0, y1), (x0, y0), (0, -1))]
    for (ax, ay), (bx, by), u in walls:
        v, t = _quad((ax, ay, zb), (bx, by, zb), (bx, by, ze), (ax, ay, ze))
        mb.add(v, t, FACADE, facade_rgb, u, window)
        gable_end = gable and ((not along_x and ay == by) or (along_x and ax == bx))
        if gable_end:  # triangular gable wall up to the ridge
            mx, my = (ax + bx) / 2, (ay + by) / 2
            mb.add([(ax, ay, ze), (bx, by, ze), (mx, my, ze + ridge)], [[0, 1, 2]], FACADE,
                   facade_rgb, u, window)
    if not gable:
        v, t = _quad((x0, y0, ze), (x1, y0, ze), (x1, y1, ze), (x0, y1, ze))
        mb.add(v, t, ROOF_FLAT, roof_rgb, (1, 0), 1.0)
        return
    zr = ze + ridge
    tile = float(rng.uniform(0.28, 0.4))
    if along_x:  # ridge along x at y = ym
        v, t = _quad((x0, y0, ze), (x1, y0, ze), (x1, ym, zr), (x0, ym, zr))
        mb.add(v, t, ROOF_GABLE, roof_rgb, (0, -1), tile)
        v, t = _quad((x1, y1, ze), (x0, y1, ze), (x0, ym, zr), (x1, ym, zr))
        mb.add(v, t, ROOF_GABLE, roof_rgb, (0, 1), tile)
    else:  # ridge along y at x = xm
        v, t = _quad((x1, y0, ze), (x1, y1, ze), (xm, y1, zr), (xm, y0, zr))
        mb.add(v, t, ROOF_GABLE, roof_rgb, (1, 0), tile)
        v, t = _quad((x0, y1, ze), (x0, y0, ze), (xm, y0, zr), (xm, y1, zr))
        mb.add(v, t, ROOF_GABLE, roof_rgb, (-1, 0), tile)


def icosphere(subdiv: int = 1):
    """Unit icosphere: (V, 3) vertices, (F, 3) outward triangles; 1 subdivision: 42 / 80."""
    p = (1 + 5 ** 0.5) / 2
    v = [np.array(x, float) / np.linalg.norm(x) for x in
         [(-1, p, 0), (1, p, 0), (-1, -p, 0), (1, -p, 0), (0, -1, p), (0, 1, p), (0, -1, -p), (0, 1, -p),
          (p, 0, -1), (p, 0, 1), (-p, 0, -1), (-p, 0, 1)]]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
         (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    for _ in range(subdiv):
        cache, nf = {}, []

        def mid(i, j):
            key = (min(i, j), max(i, j))
            if key not in cache:
                m = v[i] + v[j]
                v.append(m / np.linalg.norm(m))
                cache[key] = len(v) - 1
            return cache[key]

        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        f = nf
    return np.array(v), np.array(f)


_SPHERE_V, _SPHERE_F = icosphere(1)


def _smooth_noise(rng, shape, scale_px):
    """Low-frequency noise in [0, 1] on a raster: coarse random grid, bicubic upsampled."""
    import cv2

    gh = max(2, int(shape[0] / scale_px) + 2)
    gw = max(2, int(shape[1] / scale_px) + 2)
    coarse = rng.random((gh, gw)).astype(np.float32)
    up = cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.clip(up, 0, 1)


def _terrain_waves(rng, o: TownOptions) -> np.ndarray:
    """(4, 4) rows (amplitude, kx, ky, phase): long waves, amplitudes summing to ~relief / 2."""
    n_waves = 4
    coef = np.zeros((n_waves, 4))
    for i in range(n_waves):
        k = 2 * np.pi / (rng.uniform(0.8, 2.5) * o.size)
        ang = rng.uniform(0, 2 * np.pi)
        coef[i] = (o.terrain_relief / (2 * n_waves) * rng.uniform(0.5, 1.5),
                   k * np.cos(ang), k * np.sin(ang), rng.uniform(0, 2 * np.pi))
    return coef


def _road_grid(rng, o: TownOptions) -> list:
    """Axis-aligned roads (axis, centre, width) with random spacing and widths."""
    half, roads = o.size / 2, []
    for axis in (0, 1):
        c = -half + rng.uniform(10, o.road_spacing[0])
        while c < half - 10:
            roads.append((axis, float(c), float(rng.uniform(*o.road_width))))
            c += rng.uniform(*o.road_spacing)
    return roads


def _terrain_mesh(mb: _MeshBuilder, o: TownOptions, coef: np.ndarray) -> None:
    m = int(round(o.size / o.terrain_cell)) + 1
    g = np.linspace(-o.size / 2, o.size / 2, m)
    gx, gy = np.meshgrid(g, g)
    idx = np.arange(m * m).reshape(m, m)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mb.add(np.stack([gx, gy, _terrain(gx, gy, coef, _slope_gradient(o))], -1).reshape(-1, 3), tris, GROUND,
           (1, 1, 1))


def _place_buildings(mb, rng, o: TownOptions, coef, blocked: np.ndarray) -> np.ndarray:
    """Rejection-sample buildings off the ``blocked`` raster; returns their footprint raster."""
    half, cell = o.size / 2, o.ground_raster_cell
    n = blocked.shape[0]
    built = np.zeros_like(blocked)

    def to_px(v):
        return int(np.clip(np.floor((v + half) / cell), 0, n))

    target = o.building_fill * (~blocked).sum() * cell * cell
    area, tries, margin = 0.0, 0, 12.0
    while area < target and tries < 4000:
        tries += 1
        # Drawn only when towers are on, so towns without them stay as they were.
        tower = o.tower_fraction > 0 and rng.random() < o.tower_fraction
        size = o.tower_size if tower else o.building_size
        w = rng.uniform(*size)
        d = rng.uniform(size[0], min(size[1], 1.6 * w))
        cx, cy = rng.uniform(-half + margin, half - margin, 2)
        x0, x1, y0, y1 = cx - w / 2, cx + w / 2, cy - d / 2, cy + d / 2
        # Keep 1.5 m between buildings and stay off (the surroundings of) roads.
        px0, px1 = to_px(x0 - 1.5), to_px(x1 + 1.5)
        py0, py1 = to_px(y0 - 1.5), to_px(y1 + 1.5)
        if blocked[py0:py1, px0:px1].any() or built[py0:py1, px0:px1].any():
            continue
        built[to_px(y0):to_px(y1), to_px(x0):to_px(x1)] = True
        corners_z = _terrain(np.array([x0, x1, x1, x0]), np.array([y0, y0, y1, y1]), coef, _slope_gradient(o))
        zb = corners_z.min() - 0.5          # sunk into the ground: no gap on slopes
        ze = corners_z.max() + rng.uniform(*(o.tower_height if tower else o.building_height))
        gable = not tower and rng.random() < o.gable_fraction
        roof_rgb = (_ROOF_RGB if gable else _FLAT_ROOF_RGB)[rng.integers(0, 5 if gable else 3)]
        roof_rgb = roof_rgb * rng.uniform(0.85, 1.15)
        facade_rgb = _FACADE_RGB[rng.integers(0, 5)] * rng.uniform(0.85, 1.1)
        _add_building(mb, rng, x0, y0, x1, y1, zb, ze, gable, roof_rgb, facade_rgb)
        area += w * d
    return built


def _place_trees(mb, rng, o: TownOptions, coef, free: np.ndarray) -> None:
    """Tree crowns on ``free`` raster cells, clustered into parks by low-frequency noise."""
    half, cell = o.size / 2, o.ground_raster_cell
    n = free.shape[0]
    free = free.copy()
    cluster = _smooth_noise(rng, (n, n), 25.0 / cell)
    for _ in range(int(o.tree_density * free.sum() * cell * cell * 2)):
        i, j = rng.integers(0, n, 2)
        if not free[i, j] or rng.random() > cluster[i, j] ** 2:
            continue
        x, y = -half + (j + 0.5) * cell, -half + (i + 0.5) * cell
        r = rng.uniform(1.8, 4.0)
        rz = r * rng.uniform(0.8, 1.3)
        trunk = rng.uniform(1.5, 4.0)
        z = float(_terrain(np.array(x), np.array(y), coef, _slope_gradient(o))) + trunk + rz
        # Jitter the sphere radius per vertex so crowns are not perfect ellipsoids.
        jit = 1 + 0.12 * rng.standard_normal(len(_SPHERE_V))
        verts = _SPHERE_V * jit[:, None] * np.array([r, r, rz]) + np.array([x, y, z])
        rgb = np.array((0.07, 0.15, 0.05)) * rng.uniform(0.7, 1.4, 3)
        mb.add(verts, _SPHERE_F, TREE, rgb, (1, 0), 1.0)
        px = int(np.ceil(r / cell))
        free[max(0, i - px):i + px, max(0, j - px):j + px] = False


def _dilate(mask: np.ndarray, size: int) -> np.ndarray:
    import cv2

    return cv2.dilate(mask.astype(np.uint8), np.ones((size, size), np.uint8)).astype(bool)


def make_town(seed: int, options: TownOptions | None = None) -> Town:
    """Generate a town deterministically from ``seed`` (see the module docstring)."""
    import cv2

    o = options or TownOptions()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x70E1]))
    coef = _terrain_waves(rng, o)
    roads = _road_grid(rng, o)

    # Rasters over the town at the ground raster resolution; row 0 at y = -size/2.
    cell = o.ground_raster_cell
    n = int(round(o.size / cell))
    coords = -o.size / 2 + (np.arange(n) + 0.5) * cell
    road_mask = np.zeros((n, n), bool)
    for axis, c, w in roads:
        sel = np.abs(coords - c) <= w / 2
        if axis == 0:
            road_mask[:, sel] = True
        else:
            road_mask[sel, :] = True

    mb = _MeshBuilder()
    _terrain_mesh(mb, o, coef)
    built = _place_buildings(mb, rng, o, coef, blocked=_dilate(road_mask, 9))

    # Ground classes: grass / soil patches, pavement around buildings, roads.
    field_noise = _smooth_noise(rng, (n, n), 40.0 / cell)
    classes = np.where(field_noise > 0.62, SOIL, GRASS).astype(np.uint8)
    classes[_dilate(built, 13)] = PAVEMENT
    classes[road_mask] = ROAD

    _place_trees(mb, rng, o, coef, free=~(road_mask | _dilate(built, 17)))

    # Ground colour raster: class colour x low-frequency variation; detail amplitude per class.
    base = np.zeros((n, n, 3), np.float32)
    for k, rgb in _GROUND_RGB.items():
        base[classes == k] = rgb
    variation = 0.75 + 0.5 * _smooth_noise(rng, (n, n), 8.0 / cell)
    not_road = classes != ROAD  # asphalt stays nearly uniform: a weakly textured surface
    base[not_road] *= variation[not_road][:, None]
    base = cv2.GaussianBlur(base, (0, 0), 0.6)
    detail_amp = np.array([0.45, 0.35, 0.25, 0.05], np.float32)[classes]

    sun_el = np.radians(rng.uniform(*o.sun_elevation_deg))
    sun_az = rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(sun_el) * np.sin(sun_az), np.cos(sun_el) * np.cos(sun_az), np.sin(sun_el)])

    v, t, mat, rgb, uax, sp = mb.arrays()
    return Town(options=o, seed=int(seed), vertices=v, triangles=t, material=mat, albedo=rgb,
                u_axis=uax, spacing=sp, ground_rgb=base, ground_detail=detail_amp, roads=roads,
                sun_dir=sun, _terrain_coef=coef)


def add_target(town: Town, x: float, y: float, size: float = 1.2) -> np.ndarray:
    """Lay a flat square ground-control target (material MARKER, pure white) centred at
    (x, y), just above the terrain; returns its centre (3,), the surveyed point."""
    h = size / 2
    cx, cy = np.array([-h, h, h, -h]) + x, np.array([-h, -h, h, h]) + y
    # 5 cm above the highest terrain under it: the terrain mesh interpolates between nodes.
    z = float(np.max(town.ground_height(np.r_[cx, x], np.r_[cy, y]))) + 0.05
    _add_triangles(town, np.c_[cx, cy, np.full(4, z)], np.array([[0, 1, 2], [0, 2, 3]]))
    return np.array([x, y, z])


def _add_triangles(town: Town, corners: np.ndarray, faces: np.ndarray) -> None:
    nv = len(town.vertices)
    k = len(faces)
    town.vertices = np.concatenate([town.vertices, corners.astype(np.float32)])
    town.triangles = np.concatenate([town.triangles, (faces + nv).astype(np.int32)])
    town.material = np.concatenate([town.material, np.full(k, MARKER, np.uint8)])
    town.albedo = np.concatenate([town.albedo, np.ones((k, 3), np.float32)])
    town.u_axis = np.concatenate([town.u_axis, np.tile(np.float32([1, 0]), (k, 1))])
    town.spacing = np.concatenate([town.spacing, np.ones(k, np.float32)])
    town._scene = None


def add_marker(town: Town, centre, size: float = 0.3) -> None:
    """Add a small axis-aligned cube of material MARKER (rendered pure white, unshaded).

    Used to check the renderer's pixel convention; invalidates the cached ray-casting scene.
    """
    c = np.asarray(centre, np.float64)
    h = size / 2
    corners = np.array([[x, y, z] for z in (-h, h) for y in (-h, h) for x in (-h, h)]) + c
    faces = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                      [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    _add_triangles(town, corners, faces)
