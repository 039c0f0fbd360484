"""training/make_data.py: every training set's cameras fit its towns."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from sdlmvs_colmap.synth.cameras import ground_footprint
from sdlmvs_colmap.synth.whu_writer import sample_cameras, town_options

_spec = importlib.util.spec_from_file_location(
    "make_data", Path(__file__).resolve().parent.parent / "training" / "make_data.py")
make_data = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_data)


@pytest.mark.parametrize("key", sorted(make_data.SETS))
def test_every_set_sees_only_its_town(key):
    _, _, seed, o = make_data.SETS[key]
    half = town_options(o, 5).size / 2
    rng = np.random.default_rng(seed)
    for _ in range(20):
        for K, T in sample_cameras(rng, o, 5, half):
            assert np.abs(ground_footprint(K, T, o.width, o.height)).max() < half
