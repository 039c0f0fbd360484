"""Test-time flips and scales (model/tta.py, ``SDLMVSConfig.test_passes``, ``test_scales``)."""
import dataclasses

import pytest
import torch

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.model import SDLMVSConfig, load_model
from sdlmvs_colmap.model.tta import (FLIPS, flip_views, lowest_sigma, scale_views, scaled_size, unflip_maps,
                                     unscale_maps)
from sdlmvs_colmap.model.warping import ref_to_src
from sdlmvs_colmap.model.zncc import zncc_volume


def _cameras(n=3, seed=0):
    """n pixel-centre cameras (1, n, 3, 3) / (1, n, 4, 4) looking down at a scene near z = 0."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[80.0, 0, 30.2], [0, 82.0, 21.7], [0, 0, 1]]).repeat(1, n, 1, 1)
    Ts = []
    for _ in range(n):
        a = (torch.rand(3, generator=g) - 0.5) * 0.3
        Rx = torch.tensor([[1, 0, 0], [0, a[0].cos(), -a[0].sin()], [0, a[0].sin(), a[0].cos()]])
        Rz = torch.tensor([[a[1].cos(), -a[1].sin(), 0], [a[1].sin(), a[1].cos(), 0], [0, 0, 1]])
        T = torch.eye(4)
        T[:3, :3] = Rz @ Rx
        T[:3, 3] = torch.tensor([a[2] * 10, -a[2] * 5, 50.0])
        Ts.append(T)
    return K, torch.stack(Ts)[None]


def _project(K, T, X):
    x = T[:3, :3] @ X + T[:3, 3]
    return (K @ x)[:2] / x[2], x[2]


@pytest.mark.parametrize("flip_x,flip_y", FLIPS[1:])
def test_a_flipped_camera_sees_each_point_at_the_flipped_pixel_and_depth(flip_x, flip_y):
    H, W = 44, 60
    K, T = _cameras()
    images = torch.rand(1, 3, 3, H, W, generator=torch.Generator().manual_seed(1))
    dmin = torch.full((1, H, W), 40.0)
    dmin[0, 0, 0] = 41.0
    imgs, K2, T2, dmin2, _ = flip_views(images, K, T, dmin, dmin + 20, flip_x, flip_y)
    X = torch.tensor([3.0, -2.0, 1.5])
    for i in range(3):
        (u, v), z = _project(K[0, i], T[0, i], X)
        (u2, v2), z2 = _project(K2[0, i], T2[0, i], X)
        torch.testing.assert_close(torch.stack([u2, v2, z2]),
                                   torch.stack([W - 1 - u if flip_x else u, H - 1 - v if flip_y else v, z]))
    # pixel (0, 0) of the images and of the per-pixel range moves to the flipped corner
    r, c = (H - 1 if flip_y else 0), (W - 1 if flip_x else 0)
    assert torch.equal(imgs[..., r, c], images[..., 0, 0]) and dmin2[0, r, c] == 41.0
    # the turn is a rotation about the optical axis, a mirror a reflection
    assert torch.linalg.det(T2[0, 0, :3, :3]).sign() == (1 if flip_x == flip_y else -1)


@pytest.mark.parametrize("flip_x,flip_y", FLIPS[1:])
def test_the_plane_sweep_of_flipped_views_is_the_flipped_sweep(flip_x, flip_y):
    """The warps follow the flipped cameras: a ZNCC sweep (symmetric window, bilinear samples)
    over the flipped views, flipped back, is the sweep as shot."""
    H, W = 44, 60
    K, T = _cameras()
    grey = torch.nn.functional.avg_pool2d(torch.rand(3, 1, H, W, generator=torch.Generator().manual_seed(2)),
                                          3, 1, 1)[:, 0][None] - 0.5  # (1, 3, H, W)
    hyps = torch.linspace(45, 55, 8).view(1, -1, 1, 1).expand(1, 8, H, W).contiguous()
    d0 = torch.tensor([45.0])

    def sweep(g, K, T):
        Hs = [ref_to_src(K[:, 0], T[:, 0], K[:, i], T[:, i]) for i in (1, 2)]
        return zncc_volume(g[:, 0], [g[:, 1], g[:, 2]], Hs, hyps)

    shot = sweep(grey, K, T)
    images = grey[:, :, None].expand(1, 3, 3, H, W)
    imgs, K2, T2, _, _ = flip_views(images, K, T, d0, d0 + 10, flip_x, flip_y)
    dims = [d for d, f in ((-1, flip_x), (-2, flip_y)) if f]
    torch.testing.assert_close(sweep(imgs[:, :, 0], K2, T2).flip(dims), shot, atol=1e-4, rtol=0)


def test_lowest_sigma_takes_each_pixel_from_its_surest_pass():
    a = {"depth": torch.tensor([[1.0, 2.0]]), "sigma": torch.tensor([[0.1, 0.5]]),
         "confidence": torch.tensor([[0.9, 0.2]]), "sources": torch.tensor([[2, 1]])}
    b = {"depth": torch.tensor([[5.0, 6.0]]), "sigma": torch.tensor([[0.1, 0.3]]),
         "confidence": torch.tensor([[0.5, 0.6]]), "sources": torch.tensor([[0, 2]])}
    best = lowest_sigma([a, b])
    assert best["depth"].tolist() == [[1.0, 6.0]]  # a tie keeps the first pass
    assert torch.equal(best["sigma"], torch.tensor([[0.1, 0.3]])) and best["sources"].tolist() == [[2, 2]]
    assert torch.equal(best["confidence"], torch.tensor([[0.9, 0.6]]))


def _network_and_views():
    """A seeded random network in eval mode and a (1, 3, 3, 64, 96) view set with its cameras
    and depth range: the arguments of ``SDLMVS.forward``."""
    torch.manual_seed(0)
    model = load_model(None).eval()
    K, T = _cameras()
    images = torch.rand(1, 3, 3, 64, 96, generator=torch.Generator().manual_seed(3))
    K[..., 0, 2], K[..., 1, 2] = 47.5, 31.5
    return model, (images, K, T, torch.tensor([40.0]), torch.tensor([60.0]))


def test_the_network_keeps_each_pixels_lowest_sigma_pass_in_eval_only():
    model, args = _network_and_views()
    with torch.inference_mode():
        one = model(*args)
        passes = [unflip_maps(model(*flip_views(*args, fx, fy)), fx, fy) for fx, fy in FLIPS[:2]]
        model.config = dataclasses.replace(model.config, test_passes=2)
        two = model(*args)
    torch.testing.assert_close(passes[0]["depth"], one["depth"], atol=0, rtol=0)
    assert not torch.equal(passes[1]["depth"], one["depth"])  # a second opinion
    for k in ("depth", "sigma", "confidence"):
        torch.testing.assert_close(two[k], lowest_sigma(passes)[k], atol=0, rtol=0)
    assert bool((two["sigma"] <= one["sigma"]).all())
    assert two["stages"][-1]["depth"].shape == (1, 64, 96)
    model.train()  # training runs the views as shot
    flipped = model(*args)["depth"]
    model.config = dataclasses.replace(model.config, test_passes=1)
    torch.testing.assert_close(flipped, model(*args)["depth"], atol=0, rtol=0)


def test_test_passes_are_checked():
    with pytest.raises(SdlmvsError, match="test_passes"):
        SDLMVSConfig(test_passes=5)
    assert SDLMVSConfig.from_dict({k: v for k, v in SDLMVSConfig().to_dict().items()
                                   if k != "test_passes"}).test_passes == 1  # older weights files


def test_a_resized_camera_sees_each_point_at_the_resized_pixel():
    K, T = _cameras(2)
    images = torch.rand(1, 2, 3, 48, 64)
    dmin = torch.full((1, 48, 64), 40.0)
    dmin[:, :24] = 30.0
    size = scaled_size(48, 64, 0.5, 16)
    assert size == (32, 32)  # 24 x 32 rounded to the stride: the two axes scale apart
    im, K2, lo, hi = scale_views(images, K, dmin, dmin + 20, size)
    assert im.shape == (1, 2, 3, 32, 32) and lo.shape == hi.shape == (1, 32, 32)
    assert float(lo[0, 0, 0]) == 30.0 and float(lo[0, -1, 0]) == 40.0
    X = torch.tensor([3.0, -2.0, 1.5])
    for i in range(2):
        (u, v), z = _project(K[0, i], T[0, i], X)
        (u2, v2), z2 = _project(K2[0, i], T[0, i], X)
        torch.testing.assert_close(torch.stack([u2, v2]), torch.stack([(u + 0.5) * 32 / 64 - 0.5,
                                                                        (v + 0.5) * 32 / 48 - 0.5]))
        assert float(z2) == float(z)
    same = scale_views(images, K, dmin, dmin + 20, (48, 64))
    assert same[0] is images and same[1] is K  # scale 1: nothing resized


def test_unscaled_maps_keep_the_pass_values_and_types():
    out = {"depth": torch.tensor([[[1.0, 2.0], [3.0, 4.0]]]), "sigma": torch.ones(1, 2, 2),
           "confidence": torch.zeros(1, 2, 2), "sources": torch.tensor([[[0, 1], [2, 1]]]), "stages": []}
    up = unscale_maps(out, (4, 4))
    assert up["sources"].dtype == torch.int64 and up["depth"].shape == (1, 4, 4)
    assert up["depth"][0, :2, :2].unique().tolist() == [1.0] and up["sources"][0, 2:, :2].unique().tolist() == [2]
    assert "stages" not in up


def test_the_network_keeps_each_pixels_lowest_sigma_scale_in_eval_only():
    model, (images, K, T, dmin, dmax) = _network_and_views()
    with torch.inference_mode():
        one = model(images, K, T, dmin, dmax)
        im, K2, lo, hi = scale_views(images, K, dmin, dmax, (32, 48))
        half = unscale_maps(model(im, K2, T, lo, hi), (64, 96))
        model.config = dataclasses.replace(model.config, test_scales=(1.0, 0.5))
        both = model(images, K, T, dmin, dmax)
    assert not torch.equal(half["depth"], one["depth"])  # a second opinion
    for k in ("depth", "sigma", "confidence", "sources"):
        torch.testing.assert_close(both[k], lowest_sigma([one, half])[k], atol=0, rtol=0)
    assert both["depth"].shape == (1, 64, 96) and both["stages"][-1]["depth"].shape == (1, 64, 96)
    model.train()  # training runs the views as given
    scaled = model(images, K, T, dmin, dmax)["depth"]
    model.config = dataclasses.replace(model.config, test_scales=(1.0,))
    torch.testing.assert_close(scaled, model(images, K, T, dmin, dmax)["depth"], atol=0, rtol=0)


def test_test_scales_are_checked():
    for bad in ((), (0.1,), (1.0, 5.0)):
        with pytest.raises(SdlmvsError, match="test_scales"):
            SDLMVSConfig(test_scales=bad)
    assert SDLMVSConfig(test_scales=[1, 0.75]).test_scales == (1.0, 0.75)
    assert SDLMVSConfig.from_dict({k: v for k, v in SDLMVSConfig().to_dict().items()
                                   if k != "test_scales"}).test_scales == (1.0,)  # older weights files


def test_test_scales_on_the_command_line():
    import argparse

    from sdlmvs_colmap.cli.densify import scales_arg

    assert scales_arg("1,0.75,1.5") == (1.0, 0.75, 1.5)
    with pytest.raises(argparse.ArgumentTypeError, match="commas"):
        scales_arg("1;0.75")
