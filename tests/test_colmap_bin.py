"""COLMAP .bin maps: our writer against pycolmap's reader (an independent implementation)."""
import numpy as np
import pycolmap
import pytest

from sdlmvs_colmap.densify import normals_from_depth
from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.io.colmap_bin import read_array, write_array


def test_depth_round_trip_through_pycolmap(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(5, 50, (7, 11)).astype(np.float32)  # W != H catches a transposed header
    depth[2, 3] = 0.0
    write_array(tmp_path / "d.bin", depth)
    dm = pycolmap.DepthMap()
    dm.read(tmp_path / "d.bin")
    assert (dm.width, dm.height) == (11, 7)
    np.testing.assert_array_equal(dm.to_array(), depth)
    np.testing.assert_array_equal(read_array(tmp_path / "d.bin"), depth)
    # and the other direction: a file pycolmap wrote reads back with our reader
    pycolmap.DepthMap.from_array(depth, 5.0, 50.0).write(tmp_path / "p.bin")
    np.testing.assert_array_equal(read_array(tmp_path / "p.bin"), depth)


def test_normal_map_is_channel_planar(tmp_path):
    h, w = 4, 6
    n = np.zeros((h, w, 3), np.float32)
    n[..., 0] = np.arange(w)[None, :] * 0.01        # x varies with column
    n[..., 1] = np.arange(h)[:, None] * 0.1         # y varies with row
    n[..., 2] = -1.0
    write_array(tmp_path / "n.bin", n)
    raw = (tmp_path / "n.bin").read_bytes()
    header = f"{w}&{h}&3&".encode()
    assert raw.startswith(header)
    vals = np.frombuffer(raw[len(header):], "<f4")
    # planar: all x values (row-major), then all y, then all z
    np.testing.assert_array_equal(vals[: w * h], n[..., 0].ravel())
    np.testing.assert_array_equal(vals[w * h: 2 * w * h], n[..., 1].ravel())
    np.testing.assert_array_equal(vals[2 * w * h:], np.full(w * h, -1.0, np.float32))
    np.testing.assert_array_equal(read_array(tmp_path / "n.bin"), n)


def test_pycolmap_normal_map_arrays_are_interleaved_views_of_the_planar_file(tmp_path):
    """Pins the pitfall in formats.md: pycolmap 4.2.1's NormalMap.to_array/from_array treat
    the buffer as interleaved (H, W, 3) although COLMAP's Mat stores it planar, so they must
    not be used to write or read normals (COLMAP itself is checked in test_colmap_fusion)."""
    h, w = 4, 6
    n = np.random.default_rng(1).normal(size=(h, w, 3)).astype(np.float32)
    write_array(tmp_path / "n.bin", n)
    nm = pycolmap.NormalMap()
    nm.read(tmp_path / "n.bin")
    planar = n.transpose(2, 0, 1).ravel()
    np.testing.assert_array_equal(nm.to_array(), planar.reshape(h, w, 3))
    pycolmap.NormalMap.from_array(n).write(tmp_path / "p.bin")
    np.testing.assert_array_equal(read_array(tmp_path / "p.bin"), n.ravel().reshape(3, h, w).transpose(1, 2, 0))


def test_truncated_map_is_a_clear_error(tmp_path):
    write_array(tmp_path / "d.bin", np.ones((5, 5), np.float32))
    data = (tmp_path / "d.bin").read_bytes()
    (tmp_path / "t.bin").write_bytes(data[:-8])
    with pytest.raises(SdlmvsError, match="truncated"):
        read_array(tmp_path / "t.bin")


def test_written_normals_face_the_camera(tmp_path):
    # a fronto-parallel plane at z = 10 seen by a centred camera: normal (0, 0, -1) everywhere
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 9.5], [0, 0, 1]])
    n = normals_from_depth(np.full((20, 32), 10.0, np.float32), K)
    write_array(tmp_path / "n.bin", n)
    np.testing.assert_allclose(read_array(tmp_path / "n.bin"), np.broadcast_to([0, 0, -1], (20, 32, 3)), atol=1e-6)
