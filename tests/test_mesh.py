"""Meshing: TSDF on exact depth maps lands on the surface; Poisson; PLY/OBJ/GLB export."""
import subprocess
import sys

import numpy as np
import open3d as o3d
import pytest
import trimesh

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.fusion import fuse
from sdlmvs_colmap.mesh import MeshOptions, mesh

from _dense_fixture import BOX, write_dense_workspace


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return write_dense_workspace(tmp_path_factory.mktemp("ws"), depth_scale=0.5)


def test_tsdf_mesh_lies_on_the_surface_and_glb_is_y_up(ws, tmp_path):
    res = mesh(ws, tmp_path / "mesh.ply", MeshOptions(voxel_size=0.5))
    assert res.method == "tsdf" and res.voxel_size == 0.5 and res.n_triangles > 1000
    m = o3d.io.read_triangle_mesh(str(res.path))
    v = np.asarray(m.vertices)
    x0, y0, x1, y1, h = BOX
    inner_roof = (v[:, 0] > x0 + 1) & (v[:, 0] < x1 - 1) & (v[:, 1] > y0 + 1) & (v[:, 1] < y1 - 1)
    far_ground = (np.abs(v[:, 0]) > 14) | (np.abs(v[:, 1]) > 12)
    assert inner_roof.sum() > 50 and far_ground.sum() > 500
    np.testing.assert_allclose(v[inner_roof, 2], h, atol=0.25)  # half a voxel
    np.testing.assert_allclose(v[far_ground, 2], 0.0, atol=0.25)
    assert m.has_vertex_colors()
    glb = trimesh.load(res.glb, force="mesh")
    assert len(glb.faces) == res.n_triangles
    # glTF is y-up: the 10 m building is the y extent, the ground's north-south the z extent.
    assert glb.bounds[1, 1] == pytest.approx(h, abs=0.3) and glb.bounds[0, 1] == pytest.approx(0, abs=0.3)


def test_default_voxel_comes_from_the_gsd(ws, tmp_path):
    res = mesh(ws, tmp_path / "m.glb", MeshOptions(voxel_gsd_factor=2.0))
    assert res.voxel_size == pytest.approx(2.0)  # half-res maps: 60 m / 60 px = 1 m GSD
    assert res.glb is None and len(trimesh.load(res.path, force="mesh").faces) == res.n_triangles


def test_poisson_from_fused_points_to_obj(ws, tmp_path):
    fused = fuse(ws, tmp_path / "fused.ply")
    res = mesh(ws, tmp_path / "p.obj", MeshOptions(method="poisson", poisson_depth=7, points=fused.ply))
    tm = trimesh.load(res.path, force="mesh")
    assert len(tm.faces) == res.n_triangles > 1000
    lo, hi = tm.bounds
    assert lo[2] > -1.5 and hi[2] < BOX[4] + 1.5  # cropped to the cloud, trimmed balloons gone


def test_bad_options(ws, tmp_path):
    with pytest.raises(SdlmvsError, match="must end in"):
        mesh(ws, tmp_path / "m.stl")
    with pytest.raises(SdlmvsError, match="tsdf or poisson"):
        mesh(ws, tmp_path / "m.ply", MeshOptions(method="delaunay"))


def test_open3d_legacy_scalable_tsdf_is_empty_here():
    """Why mesh.py uses the tensor VoxelBlockGrid: Open3D 0.20's legacy ScalableTSDFVolume
    extracts nothing even from a plane seen five times (UniformTSDFVolume and the tensor
    grid work). If this starts failing, the legacy API works again on this build."""
    intr = o3d.camera.PinholeCameraIntrinsic(80, 60, 60, 60, 39.5, 29.5)
    depth = o3d.geometry.Image(np.full((60, 80), 2.0, np.float32))
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.zeros((60, 80, 3), np.uint8)), depth, depth_scale=1.0, depth_trunc=10.0,
        convert_rgb_to_intensity=False)
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=0.02, sdf_trunc=0.08, color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    for _ in range(5):
        vol.integrate(rgbd, intr, np.eye(4))
    assert len(vol.extract_triangle_mesh().triangles) == 0


def test_cli(ws, tmp_path):
    out = tmp_path / "cli.ply"
    p = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "mesh", str(ws), "-o", str(out), "--voxel", "1.0"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert out.exists() and (tmp_path / "cli.glb").exists()
    bad = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "mesh", str(ws), "-o", str(tmp_path / "m.stl")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "must end in" in bad.stderr


def test_a_nearly_empty_depth_map_is_skipped_not_fatal(tmp_path):
    """Open3D's TSDF samples every few pixels and raises "No block is touched" for a map
    whose few depths all fall between its samples (an oblique photo the filter emptied)."""
    from sdlmvs_colmap.io.colmap_bin import read_array, write_array

    root = write_dense_workspace(tmp_path / "ws", depth_scale=0.5)
    maps = sorted((root / "dense" / "stereo" / "depth_maps").glob("*.bin"))
    for m in maps[:2]:  # both depth types of the first image: one depth at an odd pixel
        d = read_array(m)
        one = np.zeros_like(d)
        one[1, 1] = d[1, 1] if d[1, 1] > 0 else 20.0
        write_array(m, one)
    res = mesh(root, tmp_path / "mesh.ply", MeshOptions(voxel_size=0.5))
    assert res.n_triangles > 1000
