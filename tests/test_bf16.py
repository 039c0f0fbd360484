"""bf16 autocast on the CPU: the shipped networks give the fp32 depths, gradients agree.

Tolerances. bf16 keeps 8 mantissa bits (relative rounding 2^-9 = 0.2 %) in the feature
maps, the 3D U-Net and the logits; sampling coordinates, the softmax and the expected depth
stay float32. A logit error spreads over the probability of neighbouring planes, so the
depth error is a small fraction of the plane spacing, not of the depth: on the validation
crops of the training set the median difference is 2-3 mm and the 99th percentile 0.02-0.1 m
on a 30 m range. We require median |d_bf16 - d_fp32| <= 0.2 % and the 99th percentile
<= 1 % of the depth range (1 % of the range is 3 depth intervals, the paper's
<3-interval threshold), and confidence within 0.01 on average.
"""
import numpy as np
import pytest
import torch

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.model import SDLMVSConfig, load_model
from sdlmvs_colmap.model.data import DataOptions, WhuDataset
from sdlmvs_colmap.model.layers import Conv3d, cpu_has_fast_bf16
from sdlmvs_colmap.train import autocast, resolve_precision, train_step

CPU = torch.device("cpu")


def _batch(tiny_whu, views=3, crop=(256, 128)):
    item = WhuDataset(tiny_whu, DataOptions(views=views, crop=crop))[0]
    return {k: v[None] for k, v in item.items() if torch.is_tensor(v)}


def _run(model, b, precision):
    with torch.no_grad(), autocast(CPU, precision):
        return model(b["images"], b["intrinsics"], b["cam_from_world"], b["depth_min"], b["depth_max"])


@pytest.mark.parametrize("name", ["default", "baseline"])
def test_bf16_depth_matches_fp32(tiny_whu, name):
    model = load_model(name)
    b = _batch(tiny_whu, views=5)
    ref, low = _run(model, b, "fp32"), _run(model, b, "bf16")
    assert low["depth"].dtype == torch.float32
    span = float(b["depth_max"][0] - b["depth_min"][0])
    diff = (low["depth"] - ref["depth"]).abs().flatten().numpy()
    assert np.median(diff) <= 0.002 * span, np.median(diff)
    assert np.percentile(diff, 99) <= 0.01 * span, np.percentile(diff, 99)
    assert (low["confidence"] - ref["confidence"]).abs().mean() <= 0.01


def test_bf16_training_gradients_follow_fp32(tiny_whu):
    b = _batch(tiny_whu, crop=(128, 64))
    grads = {}
    for precision in ("fp32", "bf16"):
        model = load_model("default").train()
        opt = torch.optim.SGD(model.parameters(), lr=0.0)  # lr 0: only the gradients matter
        scaler = torch.amp.GradScaler("cpu", enabled=False)
        train_step(model, opt, scaler, b, CPU, precision)
        grads[precision] = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
    cos = torch.nn.functional.cosine_similarity(grads["fp32"], grads["bf16"], dim=0)
    assert cos > 0.98, float(cos)


def test_conv3d_bf16_path_matches_fp32():
    torch.manual_seed(0)
    conv = Conv3d(4, 8, 3, padding=1, bias=False)
    x = torch.randn(1, 4, 8, 16, 16, requires_grad=True)
    ref = conv(x)
    ref.square().sum().backward()
    g_ref = conv.weight.grad.clone()
    conv.weight.grad = None
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = conv(x)
    assert low.dtype == torch.bfloat16
    low.float().square().sum().backward()
    assert torch.allclose(low.float(), ref, rtol=0.02, atol=0.02 * ref.abs().max().item())
    assert torch.allclose(conv.weight.grad, g_ref, rtol=0.05, atol=0.02 * g_ref.abs().max().item())


def test_resolve_precision():
    assert resolve_precision("auto", CPU) == ("bf16" if cpu_has_fast_bf16() else "fp32")
    assert resolve_precision("fp32", CPU) == "fp32"
    with pytest.raises(SdlmvsError):
        resolve_precision("fp16", CPU)
    with pytest.raises(SdlmvsError):
        resolve_precision("half", CPU)


def test_random_init_bf16_forward_is_finite():
    model = load_model(None, config=SDLMVSConfig(planes=(8, 8, 4)))
    torch.manual_seed(0)
    K = torch.tensor([[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]]).expand(1, 3, 3, 3).clone()
    T = torch.eye(4).expand(1, 3, 4, 4).clone()
    T[0, 1, 0, 3], T[0, 2, 0, 3] = -1.0, 1.0
    b = {"images": torch.rand(1, 3, 3, 32, 48), "intrinsics": K, "cam_from_world": T,
         "depth_min": torch.tensor([8.0]), "depth_max": torch.tensor([16.0])}
    out = _run(model, b, "bf16")
    assert all(torch.isfinite(out[k]).all() for k in ("depth", "confidence", "sigma"))


def test_densify_infer_depth_bf16_option(tiny_whu):
    from sdlmvs_colmap.densify import infer_depth
    from sdlmvs_colmap.io import whu

    sample = whu.list_samples(tiny_whu, 3)[0]
    cams = [whu.read_camera(p) for p in sample.cams]
    rgbs = [whu.read_image(p) for p in sample.images]
    args = (rgbs, [c.K for c in cams], [c.cam_from_world for c in cams], (256, 128),
            (cams[0].depth_min, cams[0].depth_max))
    model = load_model("default")
    ref, low = (infer_depth(model, "cpu", *args, precision=p)[0] for p in ("fp32", "bf16"))
    span = cams[0].depth_max - cams[0].depth_min
    assert low.dtype == np.float32 and np.median(np.abs(low - ref)) <= 0.002 * span
    with pytest.raises(SdlmvsError):
        infer_depth(model, "cpu", *args, precision="fp16")


def test_densify_precision_auto_is_bf16_only_where_it_is_fast():
    from sdlmvs_colmap.densify import DensifyOptions, inference_precision

    assert DensifyOptions().precision == "auto"
    assert inference_precision("auto", "cpu") == ("bf16" if cpu_has_fast_bf16() else "fp32")
    assert inference_precision("auto", "cuda") == "fp32"
    assert inference_precision("fp32", "cpu") == "fp32" and inference_precision("bf16", "cuda") == "bf16"
    with pytest.raises(SdlmvsError, match="precision"):
        inference_precision("fp16", "cpu")


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # training runs one thread per net
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("shape", [(1, 4, 2, 32, 64), (1, 8, 2, 16, 32), (1, 16, 2, 8, 16)])
def test_conv3d_bf16_weight_gradient_of_two_plane_volumes(shape, one_thread):
    # torch 2.13's single-threaded oneDNN bf16 weight gradient of depth-2 volumes came out NaN
    # or 1e36 on an AVX-512-BF16 CPU without AMX (AMD EPYC); stage 3's U-Net bottom is one
    torch.manual_seed(0)
    conv = Conv3d(shape[1], 16, 3, padding=1, bias=False)
    for _ in range(4):
        x = torch.randn(shape).abs().requires_grad_()  # as inside the net: input grads too
        g = torch.randn(1, 16, *shape[2:]) * 1e-3
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = conv(x)
        low.backward(g.to(low.dtype))
        grad = conv.weight.grad.clone()
        conv.weight.grad = None
        conv(x).backward(g)
        assert torch.isfinite(grad).all()
        assert torch.allclose(grad, conv.weight.grad, rtol=0.05, atol=0.02 * conv.weight.grad.abs().max().item())
        conv.weight.grad = None
