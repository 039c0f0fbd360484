"""The densified workspace is a real COLMAP dense workspace: Debian's ``colmap stereo_fusion``
and ``pycolmap.stereo_fusion`` fuse it into the same cloud, and that cloud is the scene.

Depth comes from an oracle with the network's interface (exact ray-cast depth, see
test_densify.py), so this pins the plumbing: writer, K scaling, normals, cfg files. The
accuracy of the trained network itself is measured by a bench, not here.
"""
import shutil
import subprocess

import numpy as np
import pycolmap
import pytest
from scipy.spatial import cKDTree

from _dense_fixture import BOX, gt_height, raycast, texture
from sdlmvs_colmap.densify import DensifyOptions, densify
from test_densify import OracleModel, build_workspace


def box_depth(K, T, w, h):
    return raycast(K, T, w, h)[0]


def read_ply_points(path):
    import open3d as o3d

    return np.asarray(o3d.io.read_point_cloud(str(path)).points)


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    root = tmp_path_factory.mktemp("fusion")
    centres = [(x, y) for y in (-8.0, 0.0, 8.0) for x in (-12.0, 0.0, 12.0)]
    build_workspace(root, box_depth, texture, centres, n_points=900)
    res = densify(root, DensifyOptions(views=5, max_size=160, device="cpu"), model=OracleModel(box_depth))
    assert len(res.computed) == 9
    dense = root / "dense"
    out = {}
    assert shutil.which("colmap"), "Debian's colmap CLI is a test dependency (apt install colmap)"
    subprocess.run(["colmap", "stereo_fusion", "--workspace_path", str(dense), "--input_type", "geometric",
                    "--output_path", str(root / "fused_cli.ply")], check=True, capture_output=True, timeout=120)
    out["cli"] = read_ply_points(root / "fused_cli.ply")
    pycolmap.stereo_fusion(root / "fused_py.ply", dense, input_type="geometric", output_type="ply")
    out["py"] = read_ply_points(root / "fused_py.ply")
    return out


def test_pycolmap_fusion_matches_the_ground_truth_surface(fused):
    pts = fused["py"]
    assert len(pts) > 5000
    err = np.abs(pts[:, 2] - gt_height(pts[:, 0], pts[:, 1]))
    assert np.median(err) <= 0.3
    assert np.mean(err < 0.3) > 0.95
    # the footprint is covered: roof and ground both present
    roof = (pts[:, 0] > BOX[0] + 1) & (pts[:, 0] < BOX[2] - 1) & (pts[:, 1] > BOX[1] + 1) & (pts[:, 1] < BOX[3] - 1)
    assert roof.sum() > 200 and np.median(pts[roof, 2]) == pytest.approx(BOX[4], abs=0.05)


def test_colmap_cli_fusion_gives_the_same_cloud(fused):
    cli, py = fused["cli"], fused["py"]
    assert len(cli) == pytest.approx(len(py), rel=0.05)
    d_cli = cKDTree(py).query(cli)[0]
    d_py = cKDTree(cli).query(py)[0]
    assert np.median(d_cli) < 0.02 and np.median(d_py) < 0.02
    err = np.abs(cli[:, 2] - gt_height(cli[:, 0], cli[:, 1]))
    assert np.median(err) <= 0.3
