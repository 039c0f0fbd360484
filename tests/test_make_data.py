"""training/make_data.py: every training set's cameras fit its towns."""
from __future__ import annotations

import numpy as np

from sdlmvs_colmap.synth.cameras import ground_footprint
from sdlmvs_colmap.synth.whu_writer import sample_cameras, town_options


def test_every_set_sees_only_its_town(training):
    for key, (_, _, seed, o) in sorted(training("make_data").SETS.items()):
        half = town_options(o, 5).size / 2
        rng = np.random.default_rng(seed)
        for _ in range(20):
            for K, T in sample_cameras(rng, o, 5, half):
                assert np.abs(ground_footprint(K, T, o.width, o.height)).max() < half, key
