"""Synthetic family B (held-out test family): WHU-format output, depth/camera agreement,
oblique sources, determinism."""
from __future__ import annotations

import numpy as np
import pytest

from sdlmvs_colmap.geometry import backproject, project
from sdlmvs_colmap.io import whu
from sdlmvs_colmap.synth.family_b import SceneOptions, WhuBOptions, write_whu_dataset_b
from sdlmvs_colmap.synth.family_b.textures import default_photo_dir
from sdlmvs_colmap.synth.family_b.writer import scene_options


def _options(**kw) -> WhuBOptions:
    o = WhuBOptions(width=256, height=128, **kw)
    photos = str(default_photo_dir()) if default_photo_dir().is_dir() else None
    o.scene = SceneOptions(size=scene_options(o).size, photo_dir=photos)
    return o


@pytest.fixture(scope="module")
def tiny_b(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_b")
    write_whu_dataset_b(root, scenes=1, views=5, seed=3, options=_options(samples_per_scene=2))
    return root


def test_writes_valid_whu_samples(tiny_b):
    samples = whu.list_samples(tiny_b, n_views=5)
    assert len(samples) == 10  # 2 groups x 5 reference views
    assert (tiny_b / "index.txt").read_text().split() == ["b3_000"]
    for s in samples:
        cam, depth = whu.read_camera(s.cams[0]), whu.read_depth(s.depth)
        assert whu.read_image(s.images[0]).shape == (128, 256, 3)
        valid = depth[depth > 0]
        assert valid.size == depth.size  # aerial views: every ray hits the scene
        assert cam.depth_min <= valid.min() and valid.max() <= cam.depth_max
        assert (cam.width, cam.height, cam.depth_interval) == (256, 128, 0.1)


def test_depth_agrees_with_cameras_and_sources_are_oblique(tiny_b):
    samples = [s for s in whu.list_samples(tiny_b, n_views=5) if s.views[0] == 0]
    rng = np.random.default_rng(0)
    for s in samples:
        ref, ref_depth = whu.read_camera(s.cams[0]), whu.read_depth(s.depths[0]).astype(np.float64)
        rows, cols = rng.integers(0, 128, 200), rng.integers(0, 256, 200)
        pts = backproject(ref_depth, ref.K, ref.cam_from_world)[rows, cols]
        agree = []
        for cam_p, dep_p in zip(s.cams[1:], s.depths[1:]):
            cam, depth = whu.read_camera(cam_p), whu.read_depth(dep_p)
            u, v, z = project(pts, cam.K, cam.cam_from_world)
            ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
            inside = (ui >= 0) & (vi >= 0) & (ui < 256) & (vi < 128)
            d = depth[vi[inside], ui[inside]]
            agree.append(np.abs(z[inside] - d) < 0.02 * d + 0.05)  # occlusions disagree
        agree = np.concatenate(agree)
        assert agree.size > 200 and agree.mean() > 0.8
        # Views 3 and 4 look obliquely back at the reference's ground point.
        for cam_p in s.cams[3:]:
            axis_z = -whu.read_camera(cam_p).cam_from_world[2, 2]  # optical axis . down
            assert axis_z < np.cos(np.radians(15))


def test_deterministic(tiny_b, tmp_path):
    # Sample 0 does not depend on how many samples or views follow it.
    write_whu_dataset_b(tmp_path, scenes=1, views=3, seed=3, options=_options(samples_per_scene=1))
    for v in range(3):
        for kind, ext in (("Images", "png"), ("Depths", "png"), ("Cams", "txt")):
            a = (tiny_b / kind / "b3_000" / str(v) / f"000.{ext}").read_bytes()
            assert a == (tmp_path / kind / "b3_000" / str(v) / f"000.{ext}").read_bytes()
