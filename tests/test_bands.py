"""Banded inference (``SDLMVS.forward(volume_mb=...)``): the memory bound of densify.

Bands of rows carry :data:`BAND_HALO` rows of context on each side, more than the PSS head
sees (+-2 rows) but less than the whole 3D U-Net's reach, so a band's depths differ from a
whole-map pass where a far-away row would have tipped a plane. On the shipped weights the
differences are tiny: we require median |d_band - d_whole| <= 0.05 % and the 99th percentile
<= 0.5 % of the depth range (half the bf16 tolerance of ``test_bf16.py``), with every stage
split into many bands, in float32 and under bf16 autocast.
"""
import numpy as np
import pytest
import torch

from sdlmvs_colmap.model import load_model
from sdlmvs_colmap.model.data import DataOptions, WhuDataset
from sdlmvs_colmap.model.network import BAND_HALO, band_rows, bands, shift_rows
from sdlmvs_colmap.model.warping import homography_warp, ref_to_src


def test_bands_cover_the_map_once_with_aligned_halos():
    for h, rows in [(148, 108), (32, 4), (296, 40), (64, 64), (64, 200)]:
        seen = np.zeros(h, int)
        for s0, s1, c0, c1 in bands(h, rows):
            assert s0 <= c0 < c1 <= s1 and all(x % 4 == 0 for x in (s0, s1, c0, c1))
            assert c0 - s0 == min(BAND_HALO, c0) and s1 - c1 == min(BAND_HALO, h - c1)
            seen[c0:c1] += 1
        assert (seen == 1).all()
    assert list(bands(64, None)) == [(0, 64, 0, 64)]
    assert band_rows(16, 48, 200, None) is None
    assert band_rows(16, 48, 200, 0.01) == 4  # never fewer than 4 rows
    assert band_rows(8, 8, 800, 32.0) == 32 * 2**20 // (4 * 8 * 8 * 800) // 4 * 4


def test_shifted_transform_warps_a_band_like_the_whole_map():
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[[40.0, 0, 24], [0, 40, 16], [0, 0, 1]]])
    T_src = torch.eye(4)[None].clone()
    T_src[0, 0, 3] = -2.0
    H = ref_to_src(K, torch.eye(4)[None], K, T_src)
    src = torch.rand(1, 4, 32, 48, generator=g)
    hyps = 20 + 10 * torch.rand(1, 6, 32, 48, generator=g)
    whole = homography_warp(src, H, hyps)
    band = homography_warp(src, shift_rows(H, 12), hyps[:, :, 12:24])
    torch.testing.assert_close(band, whole[..., 12:24, :])


def test_shifted_transform_keeps_float32_under_bf16_autocast():
    # a drone photo's H: focal 800 px, a 20 m baseline at 80 m; a bf16 matmul would round it
    K = torch.tensor([[[800.0, 0, 392], [0, 800, 296], [0, 0, 1]]])
    T_src = torch.eye(4)[None].clone()
    T_src[0, :3, 3] = torch.tensor([-20.0, 3.0, 0.5])
    H = ref_to_src(K, torch.eye(4)[None], K, T_src)
    S = torch.eye(4)[None].double()
    S[0, 1, 2] = 36
    with torch.autocast("cpu", dtype=torch.bfloat16):
        shifted = shift_rows(H, 36)
    assert shifted.dtype == torch.float32
    torch.testing.assert_close(shifted.double(), H.double() @ S, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_banded_depth_matches_the_whole_map(tiny_whu, precision):
    item = WhuDataset(tiny_whu, DataOptions(views=5, crop=(256, 128)))[0]
    b = {k: v[None] for k, v in item.items() if torch.is_tensor(v)}
    model = load_model("default")
    args = (b["images"], b["intrinsics"], b["cam_from_world"], b["depth_min"], b["depth_max"])
    # bf16: both passes in bf16 (densify's "auto" on CPUs with AMX / AVX-512-BF16)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        whole = model(*args)
        banded = model(*args, volume_mb=0.75)  # 4-row bands at stage 1, 12 at stage 3
    span = float(b["depth_max"][0] - b["depth_min"][0])
    diff = (banded["depth"] - whole["depth"]).abs().flatten().numpy()
    assert np.median(diff) <= 0.0005 * span, np.median(diff)
    assert np.percentile(diff, 99) <= 0.005 * span, np.percentile(diff, 99)
    assert (banded["confidence"] - whole["confidence"]).abs().mean() <= 0.005
    for a, c in zip(banded["stages"], whole["stages"]):
        assert a["depth"].shape == c["depth"].shape


def test_eval_feature_pyramid_per_view_equals_batched():
    model = load_model("default")
    x = torch.rand(3, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        batched = model.features(x)
        single = [model.features(x[i:i + 1]) for i in range(3)]
    for k in range(3):
        torch.testing.assert_close(torch.cat([s[k] for s in single]), batched[k], atol=1e-5, rtol=1e-5)
