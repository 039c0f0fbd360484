"""The cascade's classical prior (model/zncc.py, ``SDLMVSConfig.zncc_weight``)."""
import dataclasses

import numpy as np
import pytest
import torch

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.model import SDLMVSConfig, load_model
from sdlmvs_colmap.model.data import DataOptions, WhuDataset
from sdlmvs_colmap.model.warping import ref_to_src
from sdlmvs_colmap.model import zncc
from sdlmvs_colmap.model.zncc import box_mean, zncc_volume

F_PX, BASELINE = 100.0, 2.0  # disparity f b / d: 4 px at 50 m


def _pair(h=48, w=96, seed=0):
    """A textured reference and a source 2 m to its right seeing a plane at 50 m: the source
    is the reference shifted 4 px left. Returns (ref, src, H) at h x w."""
    g = torch.Generator().manual_seed(seed)
    tex = torch.nn.functional.avg_pool2d(torch.rand(1, 1, h, w + 8, generator=g), 3, 1, 1)[0, 0] - 0.5
    ref, src = tex[None, :, 4:4 + w], tex[None, :, 8:8 + w]  # src(x) = ref(x + 4)
    K = torch.tensor([[[F_PX, 0, w / 2], [0, F_PX, h / 2], [0, 0, 1]]])
    T_src = torch.eye(4)[None].clone()
    T_src[0, 0, 3] = -BASELINE  # the source centre is 2 m along +x
    return ref, src, ref_to_src(K, torch.eye(4)[None], K, T_src)


def _planes(disparities, h, w, f=1):
    d = F_PX * BASELINE / torch.tensor(disparities, dtype=torch.float32)
    return d.view(1, -1, 1, 1).expand(1, len(disparities), h // f, w // f).contiguous()


def test_box_mean_is_the_clipped_window_mean():
    x = torch.randn(2, 9, 11, generator=torch.Generator().manual_seed(3))
    m = box_mean(x, 5)
    assert torch.allclose(m[0, 4, 5], x[0, 2:7, 3:8].mean(), atol=1e-6)
    assert torch.allclose(m[1, 0, 0], x[1, 0:3, 0:3].mean(), atol=1e-6)  # corner: 3 x 3 inside
    # the CPU's OpenCV sums and the pooling other devices use agree, maps smaller than a window too
    for shape, window in (((2, 9, 11), 5), ((1, 3, 40), 7), ((3, 1, 1), 7)):
        y = torch.randn(*shape, generator=torch.Generator().manual_seed(4))
        torch.testing.assert_close(box_mean(y, window), zncc._box_mean_pool(y, window), atol=1e-6, rtol=0)


def _torch_volume(ref, sources, Hs, hyps, window=7, eps=1e-2):
    """zncc_volume's torch path (other devices), on the CPU."""
    mu, var = zncc.reference_stats(ref, window)
    return zncc._zncc_volume_torch(ref, mu[:, None], var[:, None], sources, Hs, hyps, window, eps)


def test_chunks_of_planes_change_nothing(monkeypatch):
    ref, src, H = _pair()
    hyps = _planes([2, 3, 4, 5, 6], 48, 96, f=2)
    whole = _torch_volume(ref, [src, src.flip(-1)], [H, H], hyps)
    monkeypatch.setattr(zncc, "_CHUNK_PIXELS", 2 * 48 * 96)  # two planes a chunk: 2 + 2 + 1
    torch.testing.assert_close(_torch_volume(ref, [src, src.flip(-1)], [H, H], hyps), whole, atol=0, rtol=0)


@pytest.mark.parametrize("f,window", [(1, 7), (2, 5), (4, 7)])
def test_the_compiled_cpu_volume_is_the_torch_volume(f, window):
    """model/zncc_cpu.py against the torch path: two batch elements, sources that see part of
    the reference, one behind whose camera some planes fall, per-pixel depths, image edges."""
    g = torch.Generator().manual_seed(5)
    B, h, w = 2, 40, 56
    ref = torch.rand(B, h, w, generator=g) - 0.5
    sources = [torch.rand(B, h + 4, w - 6, generator=g) - 0.5 for _ in range(3)]  # other sizes
    K = torch.tensor([[[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]]]).expand(B, 3, 3)
    Hs = []
    for shift in ((12.0, 0.5, 0.0), (16.0, 2.0, 1.0), (1.0, -1.0, -30.0)):  # the last: z < 0 near
        T = torch.eye(4).repeat(B, 1, 1)
        T[:, :3, 3] = torch.tensor(shift)
        T[1, :3, 3] *= 0.5
        Hs.append(ref_to_src(K, torch.eye(4).repeat(B, 1, 1), K, T))
    hyps = 20 + 15 * torch.rand(B, 6, h // f, w // f, generator=g)
    cpu = zncc_volume(ref, sources, Hs, hyps, window)
    ref_volume = _torch_volume(ref, sources, Hs, hyps, window)
    assert (ref_volume == 0).float().mean() > 0.05 and (ref_volume != 0).float().mean() > 0.5  # both cases met
    torch.testing.assert_close(cpu, ref_volume, atol=2e-4, rtol=0)


def test_zncc_peaks_at_the_true_plane_and_ignores_gain_and_offset():
    ref, src, H = _pair()
    hyps = _planes([2, 3, 4, 5, 6], 48, 96)
    score = zncc_volume(ref, [src], [H], hyps)
    inner = score[0, :, 4:-4, 8:-4]  # the true plane's windows wholly inside both images
    assert (inner.argmax(0) == 2).float().mean() > 0.99
    assert inner[2].mean() > 0.97 and inner[[0, 4]].mean() < 0.5
    brighter = zncc_volume(ref, [0.8 * src + 0.2], [H], hyps)  # every plane's windows inside:
    torch.testing.assert_close(brighter[0, :, 4:-4, 10:-4], score[0, :, 4:-4, 10:-4], atol=0.02, rtol=0)


def test_zncc_pools_full_resolution_scores_to_the_stage_and_skips_unseen_pixels():
    ref, src, H = _pair()
    coarse = zncc_volume(ref, [src], [H], _planes([2, 4, 6], 48, 96, f=4))
    assert coarse.shape == (1, 3, 12, 24)
    assert (coarse[0, :, 1:-1, 2:-1].argmax(0) == 1).all()
    # a source that sees nothing: score 0, not a vote
    far = H.clone()
    far[0, 0, 3] += 1e4
    assert zncc_volume(ref, [src], [far], _planes([4], 48, 96)).abs().max() == 0
    with pytest.raises(ValueError, match="integer multiple"):
        zncc_volume(ref, [src], [H], _planes([4], 48, 96)[..., :47, :])


def test_config_checks_and_old_checkpoints_load_without_the_prior():
    shipped = load_model("default").config  # session 28: the prior ships on, stage 1 at half resolution
    assert (shipped.zncc_weight, shipped.zncc_stages, shipped.zncc_upsample) == (10.0, (1, 2), 2)
    assert load_model("baseline").config.zncc_weight == 0  # written before the prior existed
    with pytest.raises(SdlmvsError, match="zncc"):
        SDLMVSConfig(zncc_weight=-1)
    with pytest.raises(SdlmvsError, match="zncc"):
        SDLMVSConfig(zncc_window=4)
    with pytest.raises(SdlmvsError, match="zncc_stages"):
        SDLMVSConfig(zncc_stages=(0,))


def _forward(model, item, **kw):
    b = {k: v[None] for k, v in item.items() if torch.is_tensor(v)}
    with torch.no_grad():
        return model(b["images"], b["intrinsics"], b["cam_from_world"], b["depth_min"], b["depth_max"], **kw)


def test_prior_moves_the_depth_towards_the_truth_and_bands_agree(tiny_whu):
    item = WhuDataset(tiny_whu, DataOptions(views=3, crop=(256, 128)))[0]
    model = load_model("default")
    model.config = dataclasses.replace(model.config, zncc_weight=0.0)
    plain = _forward(model, item)
    model.config = dataclasses.replace(model.config, zncc_weight=10.0, zncc_upsample=4)
    prior = _forward(model, item)
    gt = item["depth"].numpy()
    valid = gt > 0
    err_plain = np.abs(plain["depth"][0].numpy() - gt)[valid]
    err_prior = np.abs(prior["depth"][0].numpy() - gt)[valid]
    assert not np.allclose(err_plain, err_prior)  # the prior is applied
    # on textured crops of the training family it must not hurt: mean error within 5 %
    assert err_prior.mean() <= 1.05 * err_plain.mean(), (err_prior.mean(), err_plain.mean())
    banded = _forward(model, item, volume_mb=0.75)
    span = float(item["depth_max"] - item["depth_min"])
    diff = (banded["depth"] - prior["depth"]).abs().flatten().numpy()
    assert np.median(diff) <= 0.0005 * span and np.percentile(diff, 99) <= 0.005 * span
