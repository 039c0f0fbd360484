"""WHU-MVS / LuoJia-MVS I/O: camera files, depth PNGs, pair.txt, sample lists."""
from __future__ import annotations

import logging
import shutil

import cv2
import numpy as np
import pytest

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.geometry import camera_centre, project
from sdlmvs_colmap.io import whu
from sdlmvs_colmap.synth.cameras import aerial_camera, rotation_from_vector

# A camera file in the WHU layout: camera->world, camera y up / z backwards. This one looks
# straight down from (100, 200, 500): camera x = world x, camera y (up in the image) = world y,
# camera z (backwards, out of the lens) = world z (up).
WHU_NADIR = """extrinsic
1 0 0 100
0 1 0 200
0 0 1 500
0 0 0 1

2000.0 383.5 191.5

300.0 520.0 0.1
7 0 0 0 0 768 384
"""


def test_reader_converts_photogrammetric_axes_to_opencv(tmp_path):
    p = tmp_path / "cam.txt"
    p.write_text(WHU_NADIR)
    cam = whu.read_camera(p)
    assert np.allclose(camera_centre(cam.cam_from_world), [100, 200, 500])
    # OpenCV axes: z looks down (world -z), y points down the image = world -y.
    assert np.allclose(cam.cam_from_world[2, :3], [0, 0, -1])
    assert np.allclose(cam.cam_from_world[1, :3], [0, -1, 0])
    assert np.allclose(cam.K, [[2000, 0, 383.5], [0, 2000, 191.5], [0, 0, 1]])
    assert (cam.depth_min, cam.depth_max, cam.depth_interval) == (300.0, 520.0, 0.1)
    assert (cam.width, cam.height, cam.index) == (768, 384, 7)
    # A ground point 10 m north of the nadir point lies above the image centre (smaller row).
    u, v, z = project(np.array([100.0, 210.0, 0.0]), cam.K, cam.cam_from_world)
    assert z == pytest.approx(500.0)
    assert u == pytest.approx(383.5) and v == pytest.approx(191.5 - 2000 * 10 / 500)


def test_camera_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    for i in range(5):
        T = aerial_camera(rng.uniform(-50, 50, 3) + [0, 0, 300], rng.uniform(0, 360),
                          rng.uniform(0, 40), rng.uniform(0, 360), rng.normal(0, 0.05, 3))
        K = np.array([[1234.5, 0, 300.25], [0, 1234.5, 150.75], [0, 0, 1]])
        cam = whu.WhuCamera(K=K, cam_from_world=T, depth_min=250.0, depth_max=360.3,
                            depth_interval=0.1, width=601, height=302, index=i)
        p = tmp_path / f"{i}.txt"
        whu.write_camera(p, cam)
        back = whu.read_camera(p)
        assert np.allclose(back.cam_from_world, T, atol=1e-12)
        assert np.allclose(back.K, K, atol=1e-12)
        assert (back.depth_min, back.depth_max, back.depth_interval) == (250.0, 360.3, 0.1)
        assert (back.width, back.height, back.index) == (601, 302, i)
        # On disk the rotation is the photogrammetric camera->world: R_opencv diag(1,-1,-1).
        tokens = p.read_text().split()
        assert tokens[0] == "extrinsic" and len(tokens) == 30
        R_file = np.array(tokens[1:17], float).reshape(4, 4)[:3, :3]
        assert np.allclose(R_file, T[:3, :3].T @ np.diag([1, -1, -1]))


@pytest.mark.parametrize("text, message", [
    ("", "expected 'extrinsic'"),
    ("intrinsic 1 2 3", "line 1: expected 'extrinsic'"),
    (WHU_NADIR.replace("2000.0", "2000,0"), "line 7: token 18 '2000,0' is not a number"),
    (WHU_NADIR.replace("7 0 0 0 0 768 384", "7 0 0 0 0 768"), "expected 29"),
    (WHU_NADIR.replace("0 1 0 200", "0 2 0 200"), "not a proper rotation"),
    (WHU_NADIR.replace("300.0 520.0", "520.0 300.0"), "line 9: bad depth range"),
    (WHU_NADIR.replace("768 384", "768 -4"), "line 10: bad image size"),
])
def test_malformed_camera_names_file_and_line(tmp_path, text, message):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(SdlmvsError) as e:
        whu.read_camera(p)
    assert str(p) in str(e.value) and message in str(e.value)


def test_depth_png_round_trip_is_metres_times_64(tmp_path):
    d = np.array([[0.0, 100.0, 123.4567], [1023.9, -5.0, np.nan]], np.float32)
    p = tmp_path / "d.png"
    whu.write_depth(p, d)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert raw.tolist() == [[0, 6400, round(123.4567 * 64)], [round(1023.9 * 64), 0, 0]]
    back = whu.read_depth(p)
    assert back.dtype == np.float32
    assert np.all(np.abs(back[0, 1:] - d[0, 1:]) <= 0.5 / 64)
    assert back[1, 1] == 0 and back[1, 2] == 0


def test_depth_errors(tmp_path):
    with pytest.raises(SdlmvsError, match="exceeds"):
        whu.write_depth(tmp_path / "big.png", np.full((2, 2), 2000.0))
    p8 = tmp_path / "eight.png"
    cv2.imwrite(str(p8), np.zeros((4, 4), np.uint8))
    with pytest.raises(SdlmvsError, match="uint16"):
        whu.read_depth(p8)
    with pytest.raises(SdlmvsError, match="cannot read"):
        whu.read_depth(tmp_path / "missing.png")


def test_pairs_round_trip_and_errors(tmp_path):
    pairs = {0: [1, 2, 3, 4], 1: [0, 3, 4, 2], 2: [0, 3, 4, 1], 3: [0, 1, 2, 4], 4: [0, 1, 2, 3]}
    p = tmp_path / "pair.txt"
    whu.write_pairs(p, pairs)
    assert p.read_text().splitlines()[:2] == ["5", "0 4 1 2 3 4"]
    assert whu.read_pairs(p) == pairs
    p.write_text("2\n0 1 1\n1 1 x\n")
    with pytest.raises(SdlmvsError, match=r"pair.txt: line 3: expected a source view id, got 'x'"):
        whu.read_pairs(p)
    p.write_text("2\n0 1 1\n")
    with pytest.raises(SdlmvsError, match="ends early"):
        whu.read_pairs(p)


def test_list_samples_five_and_three_views(tiny_whu):
    five = whu.list_samples(tiny_whu, n_views=5)
    # 2 scenes x 5 reference views x 2 names.
    assert len(five) == 20
    pairs = whu.read_pairs(tiny_whu / "pair.txt")
    for s in five:
        assert s.views == [s.views[0], *pairs[s.views[0]]]
        assert all(p.is_file() for p in s.images + s.cams + s.depths)
        assert s.images[0] == tiny_whu / "Images" / s.scene / str(s.views[0]) / f"{s.name}.png"
        assert s.depth == tiny_whu / "Depths" / s.scene / str(s.views[0]) / f"{s.name}.png"
    three = whu.list_samples(tiny_whu, n_views=3)
    assert len(three) == 20
    assert all(s.views == [s.views[0], *pairs[s.views[0]][:2]] for s in three)
    with pytest.raises(SdlmvsError, match="need 5"):
        whu.list_samples(tiny_whu, n_views=6)


def test_list_samples_skips_incomplete_names(tiny_whu, tmp_path, caplog):
    root = tmp_path / "copy"
    shutil.copytree(tiny_whu, root)
    scene = (root / "index.txt").read_text().split()[0]
    (root / "Cams" / scene / "3" / "001.txt").unlink()
    with caplog.at_level(logging.WARNING, logger="sdlmvs_colmap"):
        samples = whu.list_samples(root, n_views=5)
    # Name 001 of that scene is unusable from every reference (view 3 is everyone's source).
    assert len(samples) == 20 - 5
    assert not any(s.scene == scene and s.name == "001" for s in samples)
    assert "skipped" in caplog.text
    with pytest.raises(SdlmvsError, match="no index.txt"):
        whu.list_samples(tmp_path)


def test_luojia_layout_is_listed_like_whu(tmp_path):
    from sdlmvs_colmap.synth import TownOptions, WhuOptions, write_whu_dataset

    opts = WhuOptions(width=96, height=48, samples_per_scene=1, layout="luojia", town=TownOptions(size=120.0))
    names = write_whu_dataset(tmp_path, scenes=1, views=5, seed=4, options=opts)
    assert names == ["strip_s4_000"]
    assert sorted(p.name for p in (tmp_path / "Images" / names[0]).iterdir()) == ["0", "1", "2", "3", "4"]
    assert len(whu.list_samples(tmp_path, n_views=5)) == 5


def test_rotation_from_vector_is_rodrigues():
    R = rotation_from_vector([0, 0, np.pi / 2])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(rotation_from_vector([0, 0, 0]), np.eye(3))
