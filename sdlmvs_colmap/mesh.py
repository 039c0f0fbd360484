"""Surface mesh of a dense workspace: Open3D TSDF integration (default) or Poisson.

* ``tsdf``: every depth map (pixels below the fusion confidence threshold dropped) and its
  image are integrated into a scalable TSDF volume with voxels of ``voxel_size`` metres
  (default ``voxel_gsd_factor`` x the depth maps' GSD, truncation ``sdf_trunc_voxels`` voxels);
  the zero level set of voxels seen by at least ``min_weight`` views is extracted with
  marching cubes.
* ``poisson``: screened Poisson reconstruction of the fused cloud (its normals face the
  cameras), then the vertices of lowest density (``density_quantile``) are trimmed -- they
  are the surface Poisson invents far from the data -- and the mesh is cropped to the
  cloud's bounding box.

Coordinates are the workspace's local frame (z up). The output format follows the suffix of
``out``: .ply (Open3D) or .obj / .glb (trimesh). A .ply also gets a .glb beside it unless
``also_glb`` is off. GLB is y-up by the glTF spec, so it is written rotated (x, z, -y).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import logger
from .atomic import atomic_path
from .errors import SdlmvsError
from .fusion import FusionOptions, primary_cloud, read_ply, read_reliable_depth
from .workspace import open_workspace

SUFFIXES = (".ply", ".obj", ".glb")


@dataclass
class MeshOptions:
    method: str = "tsdf"  # "tsdf" or "poisson"
    voxel_size: float | None = None  # TSDF voxel in metres; None = voxel_gsd_factor x GSD
    voxel_gsd_factor: float = 3.0  # 20 images of 1600 x 1200: ~2.5 M triangles
    sdf_trunc_voxels: float = 4.0
    min_weight: float = 1.5  # TSDF: voxels need this many integrated views (weight 1 each)
    poisson_depth: int = 10
    density_quantile: float = 0.05  # Poisson: trim this fraction of lowest-density vertices
    points: Path | None = None  # Poisson input cloud; None = fuse the workspace now
    fusion: FusionOptions = field(default_factory=FusionOptions)
    also_glb: bool = True


@dataclass
class MeshResult:
    path: Path
    glb: Path | None
    method: str
    n_vertices: int
    n_triangles: int
    voxel_size: float | None


def _tsdf(ws, opts: MeshOptions):
    import open3d as o3d
    import open3d.core as o3c

    from .dsm import estimate_gsd

    voxel = opts.voxel_size if opts.voxel_size is not None else opts.voxel_gsd_factor * estimate_gsd(ws)
    if voxel <= 0:
        raise SdlmvsError(f"voxel size must be positive, got {voxel}")
    # Open3D's tensor VoxelBlockGrid (the legacy ScalableTSDFVolume of Open3D 0.20 extracts
    # empty meshes on this build, even for a single plane: pinned by tests/test_mesh.py).
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=voxel, block_resolution=8, block_count=50000,
        device=o3c.Device("CPU:0"))
    trunc = opts.sdf_trunc_voxels
    for view in ws.views:
        depth = read_reliable_depth(ws, view, opts.fusion)
        if not (depth > 0).any():
            continue
        h, w = depth.shape
        # Open3D reads depth at integer pixels = pixel centres, so the centre K is right.
        K = o3c.Tensor(view.K_at(w, h), o3c.float64)
        extrinsic = o3c.Tensor(view.cam_from_world, o3c.float64)
        depth_max = float(depth.max()) * 1.01
        d_img = o3d.t.geometry.Image(o3c.Tensor(depth))
        c_img = o3d.t.geometry.Image(o3c.Tensor(ws.read_image(view, depth.shape).astype(np.float32) / 255.0))
        try:
            blocks = grid.compute_unique_block_coordinates(d_img, K, extrinsic, 1.0, depth_max, trunc)
        except RuntimeError as e:  # Open3D samples every few pixels: a sparse map may touch no block
            if "No block is touched" not in str(e):
                raise
            logger.debug("%s: its few depths touch no TSDF block; not integrated", view.name)
            continue
        grid.integrate(blocks, d_img, c_img, K, K, extrinsic, 1.0, depth_max, trunc)
    tri = grid.extract_triangle_mesh(weight_threshold=opts.min_weight).to_legacy()
    if tri.has_vertex_colors():  # trilinear colour interpolation overshoots [0, 1] slightly
        tri.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(tri.vertex_colors), 0, 1))
    return tri, voxel


def _poisson(ws, opts: MeshOptions):
    import open3d as o3d

    if opts.points is not None:  # the primary points: the further samples add no surface
        points = read_ply(opts.points).primaries()
    else:
        points = primary_cloud(ws, opts.fusion)
    if not np.any(points.normal):
        raise SdlmvsError("Poisson meshing needs a point cloud with normals")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.xyz))
    pcd.normals = o3d.utility.Vector3dVector(points.normal.astype(np.float64))
    pcd.colors = o3d.utility.Vector3dVector(points.rgb / 255.0)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=opts.poisson_depth)
    density = np.asarray(density)
    mesh.remove_vertices_by_mask(density < np.quantile(density, opts.density_quantile))
    return mesh.crop(pcd.get_axis_aligned_bounding_box()), None


def export_mesh(mesh, path: Path) -> Path:
    """Write an Open3D TriangleMesh as .ply (Open3D) or .obj/.glb (trimesh; GLB rotated to y-up)."""
    import open3d as o3d

    suffix = path.suffix.lower()
    with atomic_path(path) as tmp:
        if suffix == ".ply":
            if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
                raise SdlmvsError(f"{path}: Open3D could not write the mesh")
            return path
        import trimesh

        vertices = np.asarray(mesh.vertices)
        if suffix == ".glb":
            vertices = np.column_stack([vertices[:, 0], vertices[:, 2], -vertices[:, 1]])
        colours = None
        if mesh.has_vertex_colors():
            colours = np.clip(np.asarray(mesh.vertex_colors) * 255, 0, 255).astype(np.uint8)
        tm = trimesh.Trimesh(vertices=vertices, faces=np.asarray(mesh.triangles), vertex_colors=colours,
                             process=False)
        tm.export(str(tmp), file_type=suffix[1:])
    return path


def mesh(ws: str | Path, out: str | Path, opts: MeshOptions | None = None) -> MeshResult:
    """Mesh a dense workspace (``WS`` or ``WS/dense``) into ``out`` (.ply, .obj or .glb)."""
    opts = opts or MeshOptions()
    out = Path(out)
    if out.suffix.lower() not in SUFFIXES:
        raise SdlmvsError(f"{out}: mesh output must end in one of {', '.join(SUFFIXES)}")
    if opts.method not in ("tsdf", "poisson"):
        raise SdlmvsError(f"mesh method must be tsdf or poisson, not {opts.method!r}")
    # TSDF integrates the maps as they are: it needs the geometrically filtered ones
    workspace = open_workspace(ws, opts.fusion.depth_type, filtered=opts.method == "tsdf")
    tri, voxel = _tsdf(workspace, opts) if opts.method == "tsdf" else _poisson(workspace, opts)
    tri.remove_degenerate_triangles()
    tri.remove_unreferenced_vertices()
    if len(tri.triangles) == 0:
        raise SdlmvsError(f"{workspace.dense}: the {opts.method} mesh is empty; check the depth maps")
    tri.compute_vertex_normals()
    export_mesh(tri, out)
    glb = None
    if opts.also_glb and out.suffix.lower() == ".ply":
        glb = export_mesh(tri, out.with_suffix(".glb"))
    logger.info("%s mesh: %d vertices, %d triangles -> %s", opts.method, len(tri.vertices), len(tri.triangles), out)
    return MeshResult(path=out, glb=glb, method=opts.method, n_vertices=len(tri.vertices),
                      n_triangles=len(tri.triangles), voxel_size=voxel)
