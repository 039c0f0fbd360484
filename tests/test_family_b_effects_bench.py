"""bench/family_b_effects.py: the radiometric variants change the pixels and not the geometry,
the geometric ones the scene or the camera. The photo textures' variant needs ``../shared/data``
(family B's photos); without it that check is left out."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sdlmvs_colmap.io import whu
from sdlmvs_colmap.synth.family_b import WhuBOptions, write_whu_dataset_b
from sdlmvs_colmap.synth.family_b.textures import default_photo_dir
from sdlmvs_colmap.synth.family_b.writer import scene_options

HAVE_PHOTOS = default_photo_dir().is_dir()


@pytest.fixture(scope="module")
def variants(bench, tmp_path_factory):
    effects = bench("family_b_effects")
    base = WhuBOptions(width=96, height=48, samples_per_scene=1)
    base = dataclasses.replace(base, scene=dataclasses.replace(
        scene_options(base), photo_dir=str(default_photo_dir()) if HAVE_PHOTOS else None))
    root = tmp_path_factory.mktemp("effects")
    out = {}
    for name in ("as_is", "no_camera", "procedural", "flat", "untilted"):
        write_whu_dataset_b(root / name, scenes=1, views=3, seed=5, options=effects.variant_options(name, base))
        s = whu.list_samples(root / name, n_views=3)[0]
        out[name] = {"image": whu.read_image(s.images[0]).astype(np.int16), "depth": whu.read_depth(s.depth),
                     "T": whu.read_camera(s.cams[0]).cam_from_world}
    return out


def test_radiometric_variants_keep_the_geometry_and_change_the_pixels(variants):
    ref = variants["as_is"]
    names = ["no_camera"] + (["procedural"] if HAVE_PHOTOS else [])
    for name in names:
        v = variants[name]
        np.testing.assert_array_equal(v["depth"], ref["depth"])
        np.testing.assert_array_equal(v["T"], ref["T"])
        assert np.abs(v["image"] - ref["image"]).mean() > 1.0, name


def test_geometric_variants_change_the_scene_or_the_camera(variants):
    ref = variants["as_is"]
    assert np.abs(variants["flat"]["depth"] - ref["depth"]).mean() > 0.5
    # untilted: the reference looks straight down (its optical axis, row 2 of R, is world -z)
    # up to the writer's 1.5-degree attitude jitter; this seed's test-set reference is tilted more
    off_nadir = {k: np.degrees(np.arccos(-variants[k]["T"][2, 2])) for k in ("untilted", "as_is")}
    assert off_nadir["untilted"] < 4.5 < off_nadir["as_is"], off_nadir
