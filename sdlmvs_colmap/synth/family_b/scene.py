"""Family-B scenes: steep terrain, diagonal roads, rotated buildings of five shapes, conifers
and lobed broadleaf crowns, parked cars. See the package docstring for what differs from
family A.

World frame as family A: local metres, x east, y north, z up, the scene covers
``[-size/2, size/2]^2``. Deterministic in the seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..town import icosphere
from . import textures as tx

# Per-triangle material ids (shading classes).
GROUND, ROOF, FACADE, TREE, CAR = 0, 1, 2, 3, 4
# uv mappings: planar world xy rotated by the triangle's angle, or wall (along u_axis, z).
UV_PLANAR, UV_WALL = 0, 1


@dataclass
class SceneOptions:
    """Parameters of a family-B scene (metres and degrees unless stated)."""

    size: float = 400.0
    terrain_cell: float = 1.5
    slope: tuple[float, float] = (0.03, 0.15)        # regional gradient (rise / run)
    hills: tuple[int, int] = (3, 7)                   # Gaussian hills and hollows
    hill_height: tuple[float, float] = (3.0, 14.0)
    hill_sigma: tuple[float, float] = (22.0, 70.0)
    roads: tuple[int, int] = (3, 5)                   # straight roads at random angles
    road_width: tuple[float, float] = (5.0, 11.0)
    building_fill: float = 0.22
    shapes: tuple[float, ...] = (0.32, 0.25, 0.10, 0.15, 0.18)  # hip, L, pyramid, tower, shed
    house_height: tuple[float, float] = (3.0, 9.0)
    tower_height: tuple[float, float] = (25.0, 60.0)
    groves: tuple[int, int] = (4, 9)
    trees_per_grove: tuple[int, int] = (8, 35)
    street_tree_spacing: float = 14.0
    cars: int = 40
    ground_raster_cell: float = 0.25
    sun_elevation_deg: tuple[float, float] = (18.0, 68.0)
    cloud_cover: tuple[float, float] = (0.0, 0.5)     # fraction of the sky with cloud
    wind: tuple[float, float] = (3.0, 12.0)           # cloud drift, m/s
    photo_dir: str | None = field(default_factory=lambda: str(tx.default_photo_dir()))


@dataclass
class Scene:
    """A family-B scene, duck-compatible with family A's ``Town`` where renderers and flight
    writers use it (``scene``, ``half``, ``dsm``, ``sun_dir``, ``ground_height``).

    Attributes:
        vertices (V, 3) float32; triangles (T, 3) int32; material (T,) uint8;
        tile (T,) int16 texture tile id; tint (T, 3) float32 linear albedo;
        uv_mode (T,) uint8; angle (T,) float32 planar texture rotation (radians);
        u_axis (T, 2) float32 wall direction; specular (T, 2) float32 (strength, exponent);
        road_cover (Hg, Wg) float32 and soil_mix (Hg, Wg) float32 ground rasters, row 0 at
        y = -size/2; ground_tint (3, 3) float32 tints of grass, soil, road;
        sun_dir (3,) unit vector to the sun; sun_rgb (3,); cloud: dict of the cloud field.
    """

    options: SceneOptions
    seed: int
    vertices: np.ndarray
    triangles: np.ndarray
    material: np.ndarray
    tile: np.ndarray
    tint: np.ndarray
    uv_mode: np.ndarray
    angle: np.ndarray
    u_axis: np.ndarray
    specular: np.ndarray
    road_cover: np.ndarray
    soil_mix: np.ndarray
    ground_tint: np.ndarray
    sun_dir: np.ndarray
    sun_rgb: np.ndarray
    cloud: dict
    _terrain: dict = field(repr=False)
    _scene: object = field(default=None, repr=False)
    _tiles: object = field(default=None, repr=False)

    @property
    def half(self) -> float:
        return self.options.size / 2

    def ground_height(self, x, y) -> np.ndarray:
        """Terrain height z(x, y) (the mesh interpolates it linearly between nodes)."""
        return _terrain_z(np.asarray(x, np.float64), np.asarray(y, np.float64), self._terrain)

    @property
    def tiles(self) -> tx.TileSet:
        if self._tiles is None:
            self._tiles = tx.TileSet(self.seed, self.options.photo_dir)
        return self._tiles

    @property
    def scene(self):
        """Open3D ``RaycastingScene`` of the mesh (built on first use)."""
        if self._scene is None:
            import open3d as o3d

            s = o3d.t.geometry.RaycastingScene()
            s.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles.astype(np.uint32)))
            self._scene = s
        return self._scene

    def dsm(self, x0: float, y0: float, x1: float, y1: float, cell: float) -> np.ndarray:
        """Highest-surface heights on a north-up grid, as ``Town.dsm`` (row 0 = northern edge)."""
        import open3d as o3d

        w, h = int(round((x1 - x0) / cell)), int(round((y1 - y0) / cell))
        gx, gy = np.meshgrid(x0 + (np.arange(w) + 0.5) * cell, y1 - (np.arange(h) + 0.5) * cell)
        top = float(self.vertices[:, 2].max()) + 10.0
        rays = np.zeros((h * w, 6), np.float32)
        rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = gx.ravel(), gy.ravel(), top, -1.0
        t = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
        return np.where(np.isfinite(t), top - t, np.nan).reshape(h, w).astype(np.float32)


def _terrain_z(x, y, p):
    z = p["gx"] * x + p["gy"] * y
    for cx, cy, a, s in p["hills"]:
        z = z + a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    return z


class _Mesh:
    def __init__(self):
        self.parts = []
        self.nv = 0

    def add(self, verts, tris, material, tile, tint, uv_mode=UV_PLANAR, angle=0.0, u_axis=(1.0, 0.0),
            specular=(0.0, 1.0)):
        verts = np.asarray(verts, np.float64)
        tris = np.asarray(tris, np.int64) + self.nv
        self.nv += len(verts)
        self.parts.append((verts, tris, material, tile, tint, uv_mode, angle, u_axis, specular))

    def arrays(self):
        v = np.concatenate([p[0] for p in self.parts]).astype(np.float32)
        t = np.concatenate([p[1] for p in self.parts]).astype(np.int32)
        counts = [len(p[1]) for p in self.parts]

        def per_tri(k, dtype, width=None):
            rows = [np.broadcast_to(np.asarray(p[k], dtype), (n,) if width is None else (n, width))
                    for p, n in zip(self.parts, counts)]
            return np.concatenate(rows)

        return (v, t, per_tri(2, np.uint8), per_tri(3, np.int16), per_tri(4, np.float32, 3),
                per_tri(5, np.uint8), per_tri(6, np.float32), per_tri(7, np.float32, 2),
                per_tri(8, np.float32, 2))


_SPHERE = icosphere(2)  # a mesh primitive, not scene statistics: shared with family A


def _cone(segments: int = 14):
    """Unit cone: apex (0, 0, 1), base circle of radius 1 at z = 0 (closed)."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    v = np.concatenate([[[0, 0, 1], [0, 0, 0]], np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)])
    i = np.arange(segments)
    side = np.stack([np.zeros_like(i), 2 + i, 2 + (i + 1) % segments], 1)
    base = np.stack([np.ones_like(i), 2 + (i + 1) % segments, 2 + i], 1)
    return v, np.concatenate([side, base])


_CONE = _cone()


def _rot(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _footprint(rng, shape: str) -> np.ndarray:
    """Local (N, 2) counter-clockwise footprint polygon, centred near the origin."""
    if shape == "L":
        a, b = rng.uniform(14, 32, 2)
        w1, w2 = rng.uniform(7, 12, 2)
        poly = np.array([(0, 0), (a, 0), (a, w1), (w2, w1), (w2, b), (0, b)], float)
    elif shape == "pyramid":
        s = rng.uniform(7, 14)
        poly = np.array([(0, 0), (s, 0), (s, s), (0, s)], float)
    elif shape == "tower":
        w, d = rng.uniform(12, 26), rng.uniform(12, 22)
        poly = np.array([(0, 0), (w, 0), (w, d), (0, d)], float)
    else:  # hip, shed: long side along local x
        w = rng.uniform(9, 22)
        d = rng.uniform(7, min(14, w))
        poly = np.array([(0, 0), (w, 0), (w, d), (0, d)], float)
    return poly - poly.mean(0)


def _building(mesh, rng, shape, poly_local, theta, centre, zb, ze):
    """Walls from zb to the roof edge, and the roof of ``shape``, on the rotated footprint."""
    R = _rot(theta)
    poly = poly_local @ R.T + centre
    n = len(poly)
    facade = tx.GLASS if shape == "tower" else tx.BRICK
    wall_tint = (np.array([0.14, 0.17, 0.2]) if shape == "tower"
                 else np.array([0.6, 0.45, 0.38]) * rng.uniform(0.55, 1.2) * rng.uniform(0.9, 1.1, 3))
    wall_spec = (0.5, 300.0) if shape == "tower" else (0.02, 8.0)
    roof_z = np.full(n, ze)
    if shape == "shed":  # one slope rising across local y
        pitch = np.tan(np.radians(rng.uniform(8, 20)))
        roof_z = ze + (poly_local[:, 1] - poly_local[:, 1].min()) * pitch
    for i in range(n):
        j = (i + 1) % n
        (ax, ay), (bx, by) = poly[i], poly[j]
        u = np.array([bx - ax, by - ay]) / np.hypot(bx - ax, by - ay)
        mesh.add([(ax, ay, zb), (bx, by, zb), (bx, by, roof_z[j]), (ax, ay, roof_z[i])], [[0, 1, 2], [0, 2, 3]],
                 FACADE, facade, wall_tint, UV_WALL, 0.0, u, wall_spec)
    metal = rng.random() < 0.45
    if shape in ("L", "tower"):
        tint = np.array([0.35, 0.34, 0.33]) * rng.uniform(0.6, 1.4)
        tris = [[3, 4, 5], [3, 5, 0], [3, 0, 1], [3, 1, 2]] if shape == "L" else [[0, 1, 2], [0, 2, 3]]
        spec = (0.25, 40.0) if metal else (0.0, 1.0)
        mesh.add(np.c_[poly, roof_z], tris, ROOF, tx.METAL if metal else tx.GRAVEL, tint, UV_PLANAR, theta,
                 specular=spec)
        return
    tint = (np.array([0.3, 0.33, 0.36]) * rng.uniform(0.7, 1.5) if metal
            else np.array([0.38, 0.2, 0.15]) * rng.uniform(0.5, 1.3) * rng.uniform(0.85, 1.15, 3))
    tile, spec = (tx.METAL, (0.6, float(rng.uniform(40, 200)))) if metal else (tx.SHINGLE, (0.05, 10.0))
    c3 = np.c_[poly, roof_z]
    if shape == "shed":
        mesh.add(c3, [[0, 1, 2], [0, 2, 3]], ROOF, tile, tint, UV_PLANAR, theta + np.pi / 2, specular=spec)
        return
    x0, y0 = poly_local.min(0)
    x1, y1 = poly_local.max(0)
    d = y1 - y0
    rise = d / 2 * np.tan(np.radians(rng.uniform(22, 40)))
    if shape == "pyramid":
        apex = np.r_[centre, ze + rise]
        mesh.add(np.vstack([c3, apex]), [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]], ROOF, tile, tint,
                 UV_PLANAR, theta, specular=spec)
        return
    # Hip roof: ridge along local x, inset by half the depth at both ends.
    ridge = np.array([(x0 + d / 2, 0.0), (x1 - d / 2, 0.0)]) @ R.T + centre
    r3 = np.c_[ridge, [ze + rise, ze + rise]]
    v = np.vstack([c3, r3])  # 0..3 eaves (ccw from local (x0, y0)), 4, 5 ridge ends
    mesh.add(v, [[0, 1, 5], [0, 5, 4]], ROOF, tile, tint, UV_PLANAR, theta, specular=spec)
    mesh.add(v, [[2, 3, 4], [2, 4, 5]], ROOF, tile, tint, UV_PLANAR, theta + np.pi, specular=spec)
    mesh.add(v, [[1, 2, 5]], ROOF, tile, tint, UV_PLANAR, theta + np.pi / 2, specular=spec)
    mesh.add(v, [[3, 0, 4]], ROOF, tile, tint, UV_PLANAR, theta - np.pi / 2, specular=spec)


def _road_distance(x, y, roads):
    """Distance (..) to the nearest road edge (negative inside a road)."""
    d = np.full(np.broadcast(x, y).shape, np.inf)
    for px, py, ang, w in roads:
        d = np.minimum(d, np.abs(-(x - px) * np.sin(ang) + (y - py) * np.cos(ang)) - w / 2)
    return d


def make_scene(seed: int, options: SceneOptions | None = None) -> Scene:
    """Generate a family-B scene deterministically from ``seed``."""
    import cv2

    o = options or SceneOptions()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB5CE]))
    half = o.size / 2
    slope, slope_dir = rng.uniform(*o.slope), rng.uniform(0, 2 * np.pi)
    hills = [(*rng.uniform(-half, half, 2), rng.choice([-1, 1]) * rng.uniform(*o.hill_height),
              rng.uniform(*o.hill_sigma)) for _ in range(int(rng.integers(o.hills[0], o.hills[1] + 1)))]
    terrain = {"gx": slope * np.cos(slope_dir), "gy": slope * np.sin(slope_dir), "hills": hills}

    mesh = _Mesh()
    m = int(round(o.size / o.terrain_cell)) + 1
    g = np.linspace(-half, half, m)
    gx, gy = np.meshgrid(g, g)
    idx = np.arange(m * m).reshape(m, m)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    mesh.add(np.stack([gx, gy, _terrain_z(gx, gy, terrain)], -1).reshape(-1, 3), tris, GROUND, -1, (1, 1, 1))

    roads = [(*rng.uniform(-half * 0.6, half * 0.6, 2), rng.uniform(0, np.pi), rng.uniform(*o.road_width))
             for _ in range(int(rng.integers(o.roads[0], o.roads[1] + 1)))]
    cell = o.ground_raster_cell
    n = int(round(o.size / cell))
    coords = -half + (np.arange(n) + 0.5) * cell
    rx, ry = np.meshgrid(coords, coords)
    road_d = _road_distance(rx, ry, roads).astype(np.float32)
    road_cover = np.clip(0.5 - road_d / cell, 0, 1).astype(np.float32)
    occupied = road_d < 2.5  # keep buildings and trees off roads and their verges

    # Buildings: rejection sampling of rotated footprints on the occupancy raster.
    shapes = ("hip", "L", "pyramid", "tower", "shed")
    probs = np.asarray(o.shapes, float) / np.sum(o.shapes)
    area, target, tries = 0.0, o.building_fill * (~occupied).sum() * cell * cell, 0
    while area < target and tries < 6000:
        tries += 1
        shape = shapes[int(rng.choice(5, p=probs))]
        poly = _footprint(rng, shape)
        theta = rng.uniform(0, 2 * np.pi)
        centre = rng.uniform(-half + 20, half - 20, 2)
        world = poly @ _rot(theta).T + centre
        px = np.floor((world + half) / cell).astype(np.int32)
        lo = np.maximum(px.min(0) - 5, 0)
        hi = np.minimum(px.max(0) + 6, n)
        mask = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)  # a local window of the raster
        cv2.fillPoly(mask, [px - lo], 1)
        grown = cv2.dilate(mask, np.ones((9, 9), np.uint8)).astype(bool)  # 1 m apart at least
        window = occupied[lo[1]:hi[1], lo[0]:hi[0]]
        if (grown & window).any():
            continue
        window |= mask.astype(bool)
        zc = _terrain_z(world[:, 0], world[:, 1], terrain)
        height = rng.uniform(*(o.tower_height if shape == "tower" else o.house_height))
        _building(mesh, rng, shape, poly, theta, centre, zc.min() - 1.0, zc.max() + height)
        area += float(mask.sum()) * cell * cell

    def free(x, y):
        i, j = int((y + half) / cell), int((x + half) / cell)
        return 0 <= i < n and 0 <= j < n and not occupied[i, j]

    # Trees: groves (Gaussian clusters) and rows along roads; conifers and lobed broadleaf crowns.
    spots = []
    for _ in range(int(rng.integers(o.groves[0], o.groves[1] + 1))):
        cx, cy, s = *rng.uniform(-half, half, 2), rng.uniform(8, 30)
        spots += [tuple(rng.normal((cx, cy), s)) for _ in range(int(rng.integers(*o.trees_per_grove)))]
    for px0, py0, ang, w in roads:
        for t in np.arange(-o.size, o.size, o.street_tree_spacing):
            for side in (-1, 1):
                off = side * (w / 2 + 3.5)
                spots.append((px0 + t * np.cos(ang) - off * np.sin(ang), py0 + t * np.sin(ang) + off * np.cos(ang)))
    for x, y in spots:
        if not free(x, y):
            continue
        z0 = float(_terrain_z(np.array(x), np.array(y), terrain))
        green = np.array([0.08, 0.16, 0.06]) * rng.uniform(0.6, 1.5) * rng.uniform(0.85, 1.15, 3)
        if rng.random() < 0.4:  # conifer
            r, h = rng.uniform(1.4, 3.2), rng.uniform(6, 14)
            verts = _CONE[0] * np.array([r, r, h]) + np.array([x, y, z0 + rng.uniform(0.5, 1.5)])
            mesh.add(verts, _CONE[1], TREE, tx.PHOTO_FOLIAGE, green * 0.7, UV_PLANAR, rng.uniform(0, 6.3))
            r_block = r
        else:  # 2-4 overlapping round lobes
            r = rng.uniform(1.6, 3.6)
            top = z0 + rng.uniform(2.5, 5) + r
            for _ in range(int(rng.integers(2, 5))):
                c3 = np.array([x, y, top]) + rng.normal(0, [0.5 * r, 0.5 * r, 0.3 * r])
                rr = r * rng.uniform(0.6, 1.0)
                mesh.add(_SPHERE[0] * rr + c3, _SPHERE[1], TREE, tx.PHOTO_FOLIAGE, green, UV_PLANAR,
                         rng.uniform(0, 6.3))
            r_block = 1.5 * r
        i, j, k = int((y + half) / cell), int((x + half) / cell), int(np.ceil(r_block / cell))
        occupied[max(0, i - k):i + k, max(0, j - k):j + k] = True

    # Parked cars along road edges: glossy painted boxes.
    box = np.array([(x, y, z) for z in (0, 1) for y in (-0.5, 0.5) for x in (-0.5, 0.5)])
    box_tris = [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7],
                [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]
    for _ in range(o.cars):
        px0, py0, ang, w = roads[int(rng.integers(len(roads)))]
        t, off = rng.uniform(-half, half), rng.choice([-1, 1]) * (w / 2 - 1.3)
        x, y = px0 + t * np.cos(ang) - off * np.sin(ang), py0 + t * np.sin(ang) + off * np.cos(ang)
        if abs(x) > half - 5 or abs(y) > half - 5:
            continue
        local = box * np.array([4.4, 1.8, 1.45])
        xy = local[:, :2] @ _rot(ang).T + (x, y)
        z = float(_terrain_z(np.array(x), np.array(y), terrain)) + local[:, 2] - 0.2
        paint = rng.choice([(0.6, 0.6, 0.62), (0.05, 0.05, 0.06), (0.5, 0.06, 0.05), (0.1, 0.15, 0.35)])
        mesh.add(np.c_[xy, z], box_tris, CAR, tx.METAL, np.asarray(paint) * 0.6, UV_PLANAR, ang, specular=(0.7, 120.0))

    soil_mix = np.clip(1.6 * _smooth(rng, n, 60.0 / cell) - 0.5, 0, 1)
    ground_tint = np.array([[0.2, 0.2, 0.2], [0.3, 0.24, 0.18], [0.16, 0.16, 0.16]], np.float32)
    ground_tint *= rng.uniform(0.8, 1.2, (3, 1)).astype(np.float32)

    el, az = np.radians(rng.uniform(*o.sun_elevation_deg)), rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
    low = 1 - np.sin(el)  # warmer light when the sun is low
    sun_rgb = np.array([1.0, 0.95 - 0.12 * low, 0.88 - 0.3 * low], np.float32)
    wind_dir = rng.uniform(0, 2 * np.pi)
    cloud = {"cover": float(rng.uniform(*o.cloud_cover)), "height": float(rng.uniform(600, 1500)),
             "scale": float(rng.uniform(150, 400)),
             "wind": rng.uniform(*o.wind) * np.array([np.cos(wind_dir), np.sin(wind_dir)]),
             "density": float(rng.uniform(0.5, 0.85)), "noise": tx.value_noise(rng, 256, 4, 4, 0.55)}

    v, t, mat, tile, tint, uvm, angle, uax, spec = mesh.arrays()
    return Scene(options=o, seed=int(seed), vertices=v, triangles=t, material=mat, tile=tile, tint=tint,
                 uv_mode=uvm, angle=angle, u_axis=uax, specular=spec, road_cover=road_cover,
                 soil_mix=soil_mix.astype(np.float32), ground_tint=ground_tint, sun_dir=sun, sun_rgb=sun_rgb,
                 cloud=cloud, _terrain=terrain)


def _smooth(rng, n, scale_px):
    """Smooth noise in [0, 1] on an (n, n) raster with features of about ``scale_px``."""
    import cv2

    m = max(2, int(n / scale_px) + 2)
    return np.clip(cv2.resize(rng.random((m, m)).astype(np.float32), (n, n), interpolation=cv2.INTER_LINEAR), 0, 1)
