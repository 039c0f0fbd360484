"""refine: the ZNCC search inside the DHD range, on scenes rendered independently of it."""
import json

import cv2
import numpy as np
import pytest

from sdlmvs_colmap.densify import DensifyOptions, densify
from sdlmvs_colmap.io.colmap_bin import read_array
from sdlmvs_colmap.refine import RefineOptions, to_grey, zncc_refine
from test_densify import GRID, OracleModel, build_workspace, checker, colmap_backproject, plane_height, plane_raycast

FX, DEPTH, BASE = 500.0, 10.0, 1.0  # a wall 10 m ahead; sources 1 m left and right: 50 px disparity


def _wall(texture):
    """Reference and two sources of a fronto-parallel plane at DEPTH, rendered by the closed-form
    disparity of a sideways baseline (not by refine's own projection)."""
    h, w = texture.shape[:2]
    K = np.array([[FX, 0, (w - 1) / 2], [0, FX, (h - 1) / 2], [0, 0, 1]])
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    srcs, Ts = [], []
    for b in (BASE, -BASE):
        T = np.eye(4)
        T[0, 3] = -b  # camera centre at x = b
        # a source pixel u sees the plane point the reference sees at u + FX b / DEPTH
        srcs.append(cv2.remap(texture, xs + np.float32(FX * b / DEPTH), ys, cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REFLECT))
        Ts.append(T)
    return K, np.eye(4), srcs, Ts


def _noise(h=64, w=320, seed=0):
    rng = np.random.default_rng(seed)
    grey = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 1.5)
    rgb = np.repeat(np.clip((grey - grey.mean()) * 3 + 128, 0, 255)[..., None], 3, -1)
    return rgb.astype(np.uint8)


def test_a_biased_depth_moves_to_the_wall():
    rgb = _noise()
    K, T, srcs, Ts = _wall(rgb)
    h, w = rgb.shape[:2]
    biased = np.full((h, w), DEPTH + 0.3, np.float32)  # 1.5 px of disparity off
    sigma = np.full((h, w), 0.2, np.float32)
    opts = RefineOptions(max_half_range=0.05)  # d ± 0.4 m, 0.1 m (0.5 px) a step
    out, moved = zncc_refine(biased, sigma, to_grey(rgb), [to_grey(s) for s in srcs], K, T, [K, K], Ts, opts)
    both = np.zeros((h, w), bool)
    both[8:-8, 60:-60] = True  # both sources see the whole window
    assert moved[both].mean() > 0.95
    err = np.abs(out[both] - DEPTH)
    assert np.median(err) < 0.03 and np.mean(err < 0.1) > 0.9
    # the true depth is already the best match: it stays within a sub-step
    exact, _ = zncc_refine(np.full((h, w), DEPTH, np.float32), sigma, to_grey(rgb), [to_grey(s) for s in srcs],
                           K, T, [K, K], Ts, opts)
    assert np.median(np.abs(exact[both] - DEPTH)) < 0.02


def test_nothing_to_match_keeps_the_networks_depth():
    flat = np.full((64, 320, 3), 128, np.uint8)
    K, T, srcs, Ts = _wall(flat)
    depth = np.full((64, 320), DEPTH + 0.3, np.float32)
    depth[:, :10] = 0  # no depth stays no depth
    out, moved = zncc_refine(depth, np.full_like(depth, 0.2), to_grey(flat), [to_grey(s) for s in srcs],
                             K, T, [K, K], Ts)
    assert not moved.any() and np.array_equal(out, depth)
    with pytest.raises(ValueError, match="odd"):
        zncc_refine(depth, depth, to_grey(flat), [to_grey(flat)], K, T, [K], [T], RefineOptions(hypotheses=8))


def test_densify_refines_a_biased_network_against_the_photos(tmp_path):
    root, cams = build_workspace(tmp_path, plane_raycast, checker, GRID)
    biased = lambda K, T, w, h: plane_raycast(K, T, w, h) * np.float32(1.03)  # noqa: E731, ~1.8 m, 0.7 px
    stereo = root / "dense" / "stereo"

    def heights(opts):
        densify(root, opts, model=OracleModel(biased, sigma=1.0))  # d ± 1.8 m (max_half_range)
        dz = []
        for cam in cams:
            depth = read_array(stereo / "depth_maps" / f"{cam['name']}.photometric.bin")
            P = colmap_backproject(depth, cam)[depth > 0]
            dz.append(P[:, 2] - plane_height(P[:, 0], P[:, 1]))
        return np.abs(np.concatenate(dz))

    unrefined = DensifyOptions(views=3, max_size=160, device="cpu", refine=None)
    raw = heights(unrefined)
    assert json.loads((stereo / "densify.json").read_text())["refine"] is None
    refined = heights(DensifyOptions(views=3, max_size=160, device="cpu"))
    assert json.loads((stereo / "densify.json").read_text())["refine"]["hypotheses"] == 9
    assert np.array_equal(heights(unrefined), raw)  # switched off again: recomputed, not reused
    assert np.median(raw) > 1.5 and np.mean(raw < 0.5) == 0
    # pixels near the image edges, where one of the two sources misses the window, keep it
    assert np.median(refined) < 0.5 and np.mean(refined < 0.5) > 0.5


def test_window_score_takes_the_mean_of_the_best_sources():
    """The streamed top-k of ``_Matcher.score`` equals sorting every source's own score."""
    from sdlmvs_colmap.refine import _Matcher

    rgb = _noise(h=48, w=160, seed=3)
    K, T, srcs, Ts = _wall(rgb)
    grey = [to_grey(s) for s in srcs] + [to_grey(_noise(h=48, w=160, seed=4))]  # a third that does not match
    Ts = Ts + [Ts[0]]
    depth = np.random.default_rng(0).uniform(9, 11, (48, 160)).astype(np.float32)
    own = np.stack([_Matcher(to_grey(rgb), [g], K, T, [K], [t], 7, 1, 1e-4).score(depth) for g, t in zip(grey, Ts)])
    for k in (1, 2, 3):
        streamed = _Matcher(to_grey(rgb), grey, K, T, [K] * 3, Ts, 7, k, 1e-4).score(depth)
        np.testing.assert_allclose(streamed, np.sort(own, 0)[-k:].mean(0), atol=1e-6)  # summation order
    assert (own == -1).any() and (own > 0.5).any()  # both windows outside a source and good matches occur
