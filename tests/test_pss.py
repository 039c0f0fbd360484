"""PSS: zero offsets with uniform weights reduce to plain homography warping."""
import numpy as np
import pytest
import torch

from sdlmvs_colmap.model import PSS
from sdlmvs_colmap.model.warping import homography_warp, ref_to_src, sources_seeing


def _stereo_pair(h=16, w=24, baseline=2.0, f=20.0):
    K = torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    T_ref = torch.eye(4)
    T_src = torch.eye(4)
    T_src[0, 3] = -baseline          # source camera centre at x = +baseline
    return K, T_ref, T_src


def test_homography_warp_matches_known_disparity():
    h, w, f, b, depth = 16, 24, 20.0, 2.0, 10.0
    K, T_ref, T_src = _stereo_pair(h, w, b, f)
    H = ref_to_src(K[None], T_ref[None], K[None], T_src[None])
    # a feature that is its own column index: after warping at depth d it reads u - f b / d
    feat = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w).expand(1, 1, h, w).contiguous()
    hyps = torch.full((1, 1, h, w), depth)
    out = homography_warp(feat, H, hyps)[0, 0, 0]
    disparity = f * b / depth
    inside = torch.arange(w) - disparity >= 0
    assert torch.allclose(out[:, inside], (torch.arange(w, dtype=torch.float32) - disparity)[inside].expand(h, -1),
                          atol=1e-4)
    assert torch.all(out[:, ~inside][:, :-1] == 0)     # fully outside the source -> zeros


def test_sources_seeing_counts_frames_at_each_depth():
    h, w, f, b = 16, 24, 20.0, 2.0
    K, T_ref, T_src = _stereo_pair(h, w, b, f)
    T_left = T_src.clone()
    T_left[0, 3] = b                 # a second source at x = -baseline
    Hs = [ref_to_src(K[None], T_ref[None], K[None], T[None]) for T in (T_src, T_left)]
    depth = torch.full((1, h, w), 10.0)
    depth[0, :, 12:] = 1.5           # nearer: disparity 27 px (wider than the map) instead of 4
    u = torch.arange(w, dtype=torch.float32).expand(h, -1)
    d = f * b / depth[0]
    expected = ((u - d >= 0).long() + (u + d <= w - 1).long())[None]
    count = sources_seeing(Hs, depth, (h, w))
    assert count.dtype == torch.int64 and torch.equal(count, expected)
    assert (count == 0).any() and (count == 2).any()   # the case is not trivial
    # a point behind both cameras is seen by neither
    assert int(sources_seeing(Hs, torch.full((1, 1, 1), -5.0), (h, w)).max()) == 0


@pytest.mark.parametrize("mode", ["both", "3d", "2d"])
def test_zero_offsets_uniform_weights_equal_plain_warp(mode):
    torch.manual_seed(0)
    h, w, C, D = 16, 24, 5, 4
    K, T_ref, T_src = _stereo_pair(h, w)
    R = torch.tensor(np.array([[np.cos(0.05), 0, np.sin(0.05)], [0, 1, 0], [-np.sin(0.05), 0, np.cos(0.05)]]),
                     dtype=torch.float32)
    T_src[:3, :3] = R
    H = ref_to_src(K[None], T_ref[None], K[None], T_src[None])
    pss = PSS(C, mode=mode, points=4)
    with torch.no_grad():
        pss.head[-1].weight.zero_()
        pss.head[-1].bias.zero_()
    ref, src = torch.randn(1, C, h, w), torch.randn(1, C, h, w)
    hyps = torch.linspace(8.0, 14.0, D).view(1, D, 1, 1).expand(1, D, h, w).contiguous()
    y, logit = pss.sample_source(ref, src, H, hyps, hyps.mean(1))
    plain = homography_warp(src, H, hyps)
    assert y.shape == (1, C, D, h, w)
    assert torch.allclose(y, plain, atol=1e-5)
    assert torch.all(logit == 0)


def _two_sources(seed, h, w, C, D):
    """Random features of a reference and two sources on a stereo rig, their transforms and
    D planes from 8 to 12 m."""
    torch.manual_seed(seed)
    K, T_ref, T_src = _stereo_pair(h, w)
    T2 = T_src.clone()
    T2[0, 3] = 1.5
    Hs = [ref_to_src(K[None], T_ref[None], K[None], T[None]) for T in (T_src, T2)]
    ref, s1, s2 = (torch.randn(1, C, h, w) for _ in range(3))
    hyps = torch.linspace(8.0, 12.0, D).view(1, D, 1, 1).expand(1, D, h, w)
    return ref, s1, s2, Hs, hyps


def test_pss_off_is_variance_of_plain_warps():
    h, w, C, D = 16, 16, 3, 4
    ref, s1, s2, Hs, hyps = _two_sources(1, h, w, C, D)
    vol = PSS(C, mode="off")(ref, [s1, s2], Hs, hyps, hyps.mean(1))
    stack = torch.stack([ref[:, :, None].expand(-1, -1, D, -1, -1),
                         homography_warp(s1, Hs[0], hyps), homography_warp(s2, Hs[1], hyps)])
    assert torch.allclose(vol, stack.var(0, unbiased=False), atol=1e-5)


def test_pss_offsets_receive_gradient():
    torch.manual_seed(2)
    h, w, C, D = 16, 16, 4, 4
    K, T_ref, T_src = _stereo_pair(h, w)
    H = ref_to_src(K[None], T_ref[None], K[None], T_src[None])
    pss = PSS(C, mode="both")
    ref, src = torch.randn(1, C, h, w), torch.randn(1, C, h, w)
    hyps = torch.linspace(8.0, 12.0, D).view(1, D, 1, 1).expand(1, D, h, w)
    pss(ref, [src], [H], hyps, hyps.mean(1)).sum().backward()
    grad = pss.head[-1].weight.grad
    assert grad is not None and grad.abs().sum() > 0


def test_pss_stages_not_listed_warp_plainly():
    from sdlmvs_colmap.errors import SdlmvsError
    from sdlmvs_colmap.model import SDLMVS, SDLMVSConfig

    net = SDLMVS(SDLMVSConfig(pss_stages=(1, 2)))
    assert [p.mode for p in net.pss] == ["both", "both", "off"]
    assert not list(net.pss[2].parameters())
    with pytest.raises(SdlmvsError):
        SDLMVSConfig(pss_stages=(0, 3))


def test_reduce_pss_keeps_the_output_when_dropped_points_carry_no_weight():
    from sdlmvs_colmap.model import SDLMVS, SDLMVSConfig
    from sdlmvs_colmap.model.weights import reduce_pss

    torch.manual_seed(3)
    config = SDLMVSConfig(planes=(8, 8, 4), pss_points=4)
    net = SDLMVS(config).eval()
    with torch.no_grad():
        for p in net.pss:   # live offsets; points 2 and 3 get ~zero softmax weight
            last = p.head[-1]
            last.weight.normal_(0, 0.05)
            last.bias[3 + 2 * 4 + 2:3 + 3 * 4] = -1e4
    state, reduced = reduce_pss(net.state_dict(), config, points=2, stages=(1, 2, 3))
    small = SDLMVS(reduced).eval()
    small.load_state_dict(state)
    K, T_ref, T_src = _stereo_pair(32, 48)
    args = (torch.rand(1, 2, 3, 32, 48), K.expand(1, 2, 3, 3), torch.stack([T_ref, T_src])[None],
            torch.tensor([8.0]), torch.tensor([14.0]))
    with torch.no_grad():
        a, b = net(*args)["depth"], small(*args)["depth"]
    assert torch.allclose(a, b, atol=1e-4)
    # dropping a stage removes its PSS parameters, and it cannot add any back
    state3, cfg3 = reduce_pss(state, reduced, points=2, stages=(1, 2))
    assert not any(k.startswith("pss.2.") for k in state3) and cfg3.pss_stages == (1, 2)
    with pytest.raises(Exception):
        reduce_pss(state3, cfg3, points=4, stages=(1, 2))


def test_hand_written_backwards_match_autograd():
    """The variance, point-mix, view-mix and group-correlation functions have their own
    backward passes (speed)."""
    from sdlmvs_colmap.model.pss import _GroupCorrelation, _PointMix, _Variance, _ViewMix

    torch.manual_seed(3)
    d = dict(dtype=torch.double, requires_grad=True)
    ys = [torch.randn(1, 2, 4, 5, 6, **d) for _ in range(2)]
    for first in (torch.randn(1, 2, 1, 5, 6, **d), torch.randn(1, 2, 4, 5, 6, **d)):
        assert torch.autograd.gradcheck(_Variance.apply, (first, *ys))
    assert torch.autograd.gradcheck(_PointMix.apply, (torch.randn(1, 2, 3, 4, 5, 6, **d), torch.rand(1, 3, 5, 6, **d)))
    assert torch.autograd.gradcheck(_ViewMix.apply, (torch.rand(1, 3, 5, 6, **d), torch.randn(1, 2, 5, 6, **d), *ys))
    ys = [torch.randn(1, 4, 3, 5, 6, **d) for _ in range(2)]
    for first in (torch.randn(1, 4, 1, 5, 6, **d), torch.randn(1, 4, 3, 5, 6, **d)):
        for weights in (None, torch.rand(1, 2, 5, 6, **d) * 0.5):
            assert torch.autograd.gradcheck(_GroupCorrelation.apply, (2, first, weights, *ys))


@pytest.mark.parametrize("mode,visibility", [("both", False), ("3d", False), ("2d", False),
                                             ("off", False), ("both", True), ("off", True)])
def test_streamed_inference_volume_equals_the_autograd_path(mode, visibility):
    """Without autograd, PSS accumulates the volume one source and one point at a time
    (memory); it must give the training path's cost volume."""
    torch.manual_seed(2)
    h, w, C, D = 16, 24, 6, 5
    K, T_ref, T_src = _stereo_pair(h, w)
    T2 = T_src.clone()
    T2[1, 3] = 1.0
    Hs = [ref_to_src(K[None], T_ref[None], K[None], T[None]) for T in (T_src, T2, T_src)]
    pss = PSS(C, mode=mode, points=3, seed=4, visibility=visibility)
    if mode != "off":
        with torch.no_grad():  # non-zero offsets and weights, so every term is exercised
            pss.head[-1].weight.normal_(0, 0.3)
            pss.head[-1].bias.normal_(0, 0.3)
    ref, srcs = torch.randn(1, C, h, w), [torch.randn(1, C, h, w) for _ in Hs]
    hyps = torch.linspace(8.0, 14.0, D).view(1, D, 1, 1).expand(1, D, h, w).contiguous()
    centre = hyps.mean(1)
    with torch.enable_grad():
        reference = pss(ref, srcs, Hs, hyps, centre).detach()
    with torch.no_grad():
        streamed = pss(ref, srcs, Hs, hyps, centre)
    assert reference.abs().mean() > 0.05  # unseen (plane, pixel)s are 0 with visibility
    torch.testing.assert_close(streamed, reference, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("mode", ["off", "both"])
def test_visibility_ignores_a_source_that_sees_nothing(mode):
    """With ``visibility`` a source whose frustum points all fall outside it leaves the cost
    volume as if it were not there (without it, its zero samples count as features)."""
    torch.manual_seed(5)
    h, w, C, D = 16, 24, 6, 5
    K, T_ref, T_src = _stereo_pair(h, w)
    T_away = T_src.clone()
    T_away[0, 3] = -500.0  # 500 m to the side: nothing of the reference lands in its image
    H_src, H_away = (ref_to_src(K[None], T_ref[None], K[None], T[None]) for T in (T_src, T_away))
    ref, src, other = torch.randn(1, C, h, w), torch.randn(1, C, h, w), torch.randn(1, C, h, w)
    hyps = torch.linspace(8.0, 14.0, D).view(1, D, 1, 1).expand(1, D, h, w).contiguous()
    centre = hyps.mean(1)
    for grad in (True, False):
        with torch.set_grad_enabled(grad):
            pss = PSS(C, mode=mode, points=2, seed=1, visibility=True)
            alone = pss(ref, [src], [H_src], hyps, centre)
            with_away = pss(ref, [src, other], [H_src, H_away], hyps, centre)
            torch.testing.assert_close(with_away, alone, atol=1e-5, rtol=1e-4)
            pss.visibility = False
            assert (pss(ref, [src, other], [H_src, H_away], hyps, centre) - alone).abs().max() > 0.1


def test_pss_off_group_correlation_is_mean_of_grouped_products():
    """``groups``: the cost is the mean over sources of the per-group mean of ref * Y_i."""
    from sdlmvs_colmap.model.pss import group_correlation

    h, w, C, D, G = 16, 16, 6, 4, 3
    ref, s1, s2, Hs, hyps = _two_sources(6, h, w, C, D)
    vol = PSS(C, mode="off", groups=G)(ref, [s1, s2], Hs, hyps, hyps.mean(1))
    assert vol.shape == (1, G, D, h, w)
    ys = [homography_warp(s, H, hyps) for s, H in zip((s1, s2), Hs)]
    expected = torch.zeros(1, G, D, h, w)
    for y in ys:
        for g in range(G):
            c = slice(g * C // G, (g + 1) * C // G)
            expected[:, g] += (ref[:, c, None] * y[:, c]).mean(1) / len(ys)
    torch.testing.assert_close(vol, expected, atol=1e-5, rtol=1e-4)
    # a source equal to the reference correlates as the group's mean square, whatever D
    self_corr = group_correlation(ref[:, :, None], [ref[:, :, None]], G)
    torch.testing.assert_close(self_corr, (ref ** 2).view(1, G, C // G, h, w).mean(2)[:, :, None])


@pytest.mark.parametrize("grad", [True, False])
def test_group_correlation_compares_each_source_with_the_mix_without_it(grad):
    """With PSS's view mixing, one source is compared with ``(F^_1 - w Y) / (1 - w)`` = ``F_1``:
    the cost must not depend on the view weights (no ``w |Y|^2`` self term)."""
    from sdlmvs_colmap.model.pss import group_correlation

    torch.manual_seed(7)
    h, w, C, D, G = 16, 24, 4, 5, 2
    K, T_ref, T_src = _stereo_pair(h, w)
    H = ref_to_src(K[None], T_ref[None], K[None], T_src[None])
    ref, src = torch.randn(1, C, h, w), torch.randn(1, C, h, w)
    hyps = torch.linspace(8.0, 14.0, D).view(1, D, 1, 1).expand(1, D, h, w).contiguous()
    pss = PSS(C, mode="both", points=2, seed=3, groups=G)
    with torch.no_grad():  # non-zero offsets and view logits
        pss.head[-1].weight.normal_(0, 0.3)
        pss.head[-1].bias.normal_(0, 0.3)
        pss.ref_logit.bias.fill_(-1.0)
    with torch.set_grad_enabled(grad):
        vol = pss(ref, [src], [H], hyps, hyps.mean(1))
        y, _ = pss.sample_source(ref, src, H, hyps, hyps.mean(1))
        expected = group_correlation(ref[:, :, None], [y], G)
    assert vol.shape == (1, G, D, h, w) and expected.abs().mean() > 0.01
    torch.testing.assert_close(vol, expected, atol=1e-5, rtol=1e-4)


def test_group_correlation_network_trains_and_infers():
    """``SDLMVSConfig(cost="gwc")``: the 3D U-Nets take G channels, training and inference
    (with memory bands) run, and the config survives a checkpoint round trip."""
    from sdlmvs_colmap.errors import SdlmvsError
    from sdlmvs_colmap.model import SDLMVS, SDLMVSConfig

    config = SDLMVSConfig(cost="gwc", cost_groups=(4, 2, 2), pss_stages=(1, 2), pss_points=2)
    net = SDLMVS(config)
    assert [r.c0[0].in_channels for r in net.regularization] == [4, 2, 2]
    assert SDLMVSConfig.from_dict(config.to_dict()) == config
    old = {k: v for k, v in config.to_dict().items() if k not in ("cost", "cost_groups")}
    assert SDLMVSConfig.from_dict(old).cost == "variance"   # checkpoints before the option
    B, N, H, W = 1, 3, 64, 96
    K = torch.tensor([[80.0, 0, (W - 1) / 2], [0, 80.0, (H - 1) / 2], [0, 0, 1]]).expand(B, N, 3, 3)
    T = torch.eye(4).repeat(B, N, 1, 1)
    T[:, 1, 0, 3], T[:, 2, 1, 3] = -2.0, 1.5
    images = torch.rand(B, N, 3, H, W)
    dmin, dmax = torch.tensor([8.0]), torch.tensor([20.0])
    out = net(images, K, T, dmin, dmax)
    sum(stage["depth"].mean() for stage in out["stages"]).backward()   # the cascade loss's terms
    assert all(p.grad is not None for p in net.regularization.parameters())
    net.eval()
    with torch.no_grad():
        whole = net(images, K, T, dmin, dmax)["depth"]
        banded = net(images, K, T, dmin, dmax, volume_mb=0.05)["depth"]
    assert torch.isfinite(whole).all() and ((whole >= 8.0) & (whole <= 20.0)).all()
    torch.testing.assert_close(banded, whole, atol=1e-3, rtol=1e-4)
    for bad in (dict(cost="ncc"), dict(cost="gwc", cost_groups=(3, 4, 4)), dict(cost="gwc", visibility=True)):
        with pytest.raises(SdlmvsError):
            SDLMVSConfig(**bad)


@pytest.mark.parametrize("points,threads", [(0, 1), (1, 1), (3, 1), (3, 2)])
def test_the_compiled_cpu_warp_is_the_torch_warp(points, threads):
    """Without autograd on a CPU, warp_points is one numba pass (model/warping_cpu.py); it
    must sample what the torch path samples: two batch elements, a source of another size
    that sees only part of the reference, 2D offsets that leave it, and planes behind the
    source camera (zeros)."""
    from sdlmvs_colmap.model.warping import pixel_grid, warp_points

    g = torch.Generator().manual_seed(3)
    B, C, h, w, D = 2, 5, 14, 19, 6
    feat = torch.randn(B, C, 11, 27, generator=g)
    K = torch.tensor([[18.0, 0.0, 9.0], [0.0, 18.0, 6.5], [0.0, 0.0, 1.0]]).expand(B, 3, 3)
    Ks = torch.tensor([[22.0, 0.0, 13.0], [0.0, 22.0, 5.0], [0.0, 0.0, 1.0]]).expand(B, 3, 3)
    T_src = torch.eye(4).repeat(B, 1, 1)
    T_src[:, 0, 3] = torch.tensor([-2.0, 1.5])
    T_src[1, 2, 3] = -9.0  # source 9 m ahead along z: the nearest planes fall behind it
    H = ref_to_src(K, torch.eye(4).expand(B, 4, 4), Ks, T_src)
    u, v = pixel_grid(h, w, "cpu")
    u = u + 0.7 * torch.randn(B, h, w, generator=g)
    v = v + 0.7 * torch.randn(B, h, w, generator=g)
    depth = torch.linspace(4.0, 16.0, D).view(1, D, 1, 1) + torch.rand(B, D, h, w, generator=g)
    off = wts = None
    if points:
        off = 3 * torch.randn(B, points, 2, h, w, generator=g)
        wts = torch.softmax(torch.randn(B, points, h, w, generator=g), 1)
    with torch.enable_grad():
        reference = warp_points(feat, H, u, v, depth, off, wts)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.no_grad():
            compiled = warp_points(feat, H, u, v, depth, off, wts)
    finally:
        torch.set_num_threads(before)
    assert compiled.shape == (B, C, D, h, w) and compiled.dtype == torch.float32
    zero = reference == 0
    assert 0.05 < zero.float().mean() < 0.8  # both inside and outside the source are tested
    assert (compiled[zero] == 0).float().mean() > 0.85  # outside: zeros (but at the border's rounding)
    torch.testing.assert_close(compiled, reference, atol=2e-4, rtol=0)
