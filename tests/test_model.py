"""SDL-MVS network: interface, shapes, loading/exporting weights, the oneDNN 3D conv."""
import json
import os
import subprocess
import sys

import pytest
import torch

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.model import SDLMVS, SDLMVSConfig, export_weights, load_model
from sdlmvs_colmap.model import weights as weights_mod
from sdlmvs_colmap.model.layers import Conv3d


SMALL = dict(planes=(8, 8, 4))


def _inputs(B=1, N=3, H=32, W=48):
    torch.manual_seed(0)
    K = torch.tensor([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]]).expand(B, N, 3, 3).clone()
    T = torch.eye(4).expand(B, N, 4, 4).clone()
    for i in range(N):
        T[:, i, 0, 3] = -1.0 * i
    return torch.rand(B, N, 3, H, W), K, T, torch.full((B,), 8.0), torch.full((B,), 16.0)


@pytest.mark.parametrize("cfg", [dict(), dict(pss="off", dhd_range=False, interval="uniform"),
                                 dict(pss="3d", interval="sid"), dict(pss="2d")])
@pytest.mark.parametrize("N", [2, 4])
def test_forward_shapes_and_ranges(cfg, N):
    model = load_model(None, config=SDLMVSConfig(**SMALL, **cfg))
    images, K, T, dmin, dmax = _inputs(N=N)
    with torch.no_grad():
        out = model(images, K, T, dmin, dmax)
    for key in ("depth", "confidence", "sigma"):
        assert out[key].shape == (1, 32, 48)
        assert torch.isfinite(out[key]).all()
    assert ((out["confidence"] >= 0) & (out["confidence"] <= 1)).all()
    assert (out["sigma"] >= 0).all()
    assert out["sources"].shape == (1, 32, 48) and 0 <= int(out["sources"].min()) <= int(out["sources"].max()) <= N - 1
    assert [s["depth"].shape[-2:] for s in out["stages"]] == [(8, 12), (16, 24), (32, 48)]
    assert out["stages"][0]["hypotheses"].shape == (1, 8, 8, 12)
    assert ((out["stages"][0]["depth"] >= 8.0 - 1e-4) & (out["stages"][0]["depth"] <= 16.0 + 1e-4)).all()


def test_bad_inputs_raise_one_line_errors():
    model = load_model(None, config=SDLMVSConfig(**SMALL))
    images, K, T, dmin, dmax = _inputs()
    with pytest.raises(SdlmvsError, match="multiple of 16"):
        model(images[..., :40], K, T, dmin, dmax)
    with pytest.raises(SdlmvsError, match="at least one source"):
        model(images[:, :1], K[:, :1], T[:, :1], dmin, dmax)
    with pytest.raises(SdlmvsError, match="depth range"):
        model(images, K, T, dmax, dmin)
    with pytest.raises(SdlmvsError, match="multiples of 4"):
        SDLMVSConfig(planes=(48, 30, 8))
    with pytest.raises(SdlmvsError, match="pss must be"):
        SDLMVSConfig(pss="yes")


def test_random_init_is_deterministic():
    a = load_model(None, config=SDLMVSConfig(**SMALL))
    b = load_model(None, config=SDLMVSConfig(**SMALL))
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    assert not a.training and a.stride == 16


def test_export_and_load_with_checksum(tmp_path):
    cfg = SDLMVSConfig(**SMALL, pss="off")
    torch.manual_seed(3)
    model = SDLMVS(cfg)
    ckpt = tmp_path / "last.pt"
    torch.save({"config": cfg.to_dict(), "model": model.state_dict(), "optimizer": {}, "step": 7}, ckpt)
    wdir = tmp_path / "weights"
    out = export_weights(ckpt, "baseline", weights_dir=wdir)
    registry = json.loads((wdir / "weights.json").read_text())
    assert registry["baseline"]["sha256"] == weights_mod.sha256(out) and registry["baseline"]["step"] == 7
    assert weights_mod.resolve_weights("baseline", wdir) == out
    loaded = load_model(out)
    assert loaded.config == cfg
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in loaded.state_dict().items())
    out.write_bytes(out.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(SdlmvsError, match="sha256 mismatch"):
        weights_mod.resolve_weights("baseline", wdir)
    with pytest.raises(SdlmvsError, match="not installed"):
        weights_mod.resolve_weights("default", wdir)


def test_interpolated_weights_lie_between_their_sources(tmp_path):
    cfg = SDLMVSConfig(**SMALL, pss="off")
    paths = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        paths.append(tmp_path / f"w{seed}.pt")
        torch.save({"config": cfg.to_dict(), "model": SDLMVS(cfg).state_dict()}, paths[-1])
    a, b = (torch.load(p, weights_only=True)["model"] for p in paths)
    half = weights_mod.interpolate_weights(*paths, 0.5)
    for k, v in half["model"].items():
        if v.is_floating_point():
            assert torch.allclose(v, (a[k] + b[k]) / 2, atol=1e-6), k
        else:
            assert torch.equal(v, a[k])                       # batch counters from the base
    ends = weights_mod.interpolate_weights(*paths, 1.0)["model"]
    assert all(torch.equal(v, b[k]) for k, v in ends.items() if v.is_floating_point())
    out = tmp_path / "half.pt"
    torch.save(half, out)
    assert load_model(out).config == cfg                      # a weights file --weights reads
    with pytest.raises(SdlmvsError, match="alpha"):
        weights_mod.interpolate_weights(*paths, 1.5)
    other = tmp_path / "other.pt"
    torch.save({"config": SDLMVSConfig(**SMALL).to_dict(), "model": SDLMVS(SDLMVSConfig(**SMALL)).state_dict()}, other)
    with pytest.raises(SdlmvsError, match="different network configs"):
        weights_mod.interpolate_weights(paths[0], other, 0.5)


def test_averaged_weights_are_the_mean_of_their_sources(tmp_path):
    cfg = SDLMVSConfig(**SMALL, pss="off")
    paths = []
    for seed in (1, 2, 3):
        torch.manual_seed(seed)
        paths.append(tmp_path / f"w{seed}.pt")
        torch.save({"config": cfg.to_dict(), "model": SDLMVS(cfg).state_dict(), "step": seed}, paths[-1])
    states = [torch.load(p, weights_only=True)["model"] for p in paths]
    mean = weights_mod.average_weights(paths)
    assert mean["step"] == 3 and mean["averaged"]["coefficients"] == pytest.approx([1 / 3] * 3)
    for k, v in mean["model"].items():
        if v.is_floating_point():
            assert torch.allclose(v, sum(s[k] for s in states) / 3, atol=1e-6), k
        else:
            assert torch.equal(v, states[0][k])               # batch counters from the first
    out = tmp_path / "mean.pt"
    torch.save(mean, out)
    assert load_model(out).config == cfg
    with pytest.raises(SdlmvsError, match="coefficients"):
        weights_mod.average_weights(paths, [0.5, 0.5])
    with pytest.raises(SdlmvsError, match="no weights"):
        weights_mod.average_weights([])


def test_missing_or_corrupt_file(tmp_path):
    with pytest.raises(SdlmvsError, match="not found"):
        load_model(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(SdlmvsError, match="not a readable"):
        load_model(bad)


@pytest.mark.parametrize("k,bias", [(3, False), (1, True)])
def test_onednn_conv3d_matches_reference_gradients(k, bias):
    torch.manual_seed(4)
    conv = Conv3d(3, 2, k, 1, k // 2, bias=bias)
    x = torch.randn(2, 3, 4, 6, 8, requires_grad=True)
    y = conv(x)
    g = torch.randn_like(y)
    params = [x, conv.weight] + ([conv.bias] if bias else [])
    ours = torch.autograd.grad(y, params, g)
    ref_y = torch.nn.functional.conv3d(x, conv.weight, conv.bias, 1, k // 2)
    ref = torch.autograd.grad(ref_y, params, g)
    assert torch.allclose(y, ref_y, atol=1e-5)
    for a, b in zip(ours, ref):
        assert torch.allclose(a, b, atol=1e-4)


_FAULTS = """
import resource, torch
from sdlmvs_colmap.model.memory import reuse_freed_buffers
applied = reuse_freed_buffers()
x = torch.ones(1 << 24)  # 64 MB, far above glibc's default mmap threshold
del x
r = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
y = torch.ones(1 << 23)  # 32 MB: fits in the freed block
print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r)
"""


@pytest.mark.parametrize("tuning", ["1", "0"])
def test_freed_cpu_buffers_are_reused_unless_disabled(tuning):
    env = {**os.environ, "SDLMVS_MALLOC_TUNING": tuning}
    out = subprocess.run([sys.executable, "-c", _FAULTS], capture_output=True, text=True, env=env, check=True)
    applied, faults = out.stdout.split()
    if tuning == "1":   # the 32 MB tensor lands in the pages the 64 MB one left
        assert applied == "True" and int(faults) < 1000
    else:               # glibc maps and zeroes 8 192 fresh pages
        assert applied == "False" and int(faults) > 6000


def test_per_pixel_depth_ranges():
    """(B, H, W) ranges: constant maps give the (B,) result exactly; per-pixel ones bound every
    stage-1 hypothesis of a cell by the min / max of its pixels' ranges."""
    model = load_model(None, config=SDLMVSConfig(**SMALL))
    images, K, T, dmin, dmax = _inputs()
    with torch.no_grad():
        flat = model(images, K, T, dmin, dmax)
        maps = model(images, K, T, dmin[:, None, None].expand(1, 32, 48), dmax[:, None, None].expand(1, 32, 48))
    assert torch.equal(flat["depth"], maps["depth"])
    lo = torch.linspace(6.0, 12.0, 32)[None, :, None].expand(1, 32, 48).contiguous()
    hi = lo + torch.linspace(2.0, 5.0, 48)[None, None, :]
    with torch.no_grad():
        out = model(images, K, T, lo, hi)
    hyps = out["stages"][0]["hypotheses"]  # (1, 8, 8, 12): cells of 4 x 4 pixels
    cell_lo = lo.unflatten(1, (8, 4)).unflatten(3, (12, 4)).amin((2, 4))
    cell_hi = hi.unflatten(1, (8, 4)).unflatten(3, (12, 4)).amax((2, 4))
    assert torch.allclose(hyps[:, 0], cell_lo) and torch.allclose(hyps[:, -1], cell_hi)
    assert ((out["depth"] >= lo.min() - 1e-4) & (out["depth"] <= hi.max() + 1e-4)).all()
    with pytest.raises(SdlmvsError, match=r"\(B,\) or \(B, H, W\)"):
        model(images, K, T, lo[:, :16], hi[:, :16])


@pytest.mark.parametrize("threads", [1, 2])
def test_the_compiled_upsampling_is_torchs(threads):
    """The 3D U-Net's 2x trilinear upsampling without autograd on a CPU (model/layers_cpu.py)
    is torch's, also from a bf16 input (interpolated in float32, where torch rounds to bf16)."""
    import torch.nn.functional as F

    from sdlmvs_colmap.model.layers_cpu import upsample2_add

    g = torch.Generator().manual_seed(5)
    x = torch.randn(2, 3, 4, 6, 10, generator=g)
    base = torch.randn(2, 3, 8, 12, 20, generator=g)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for src in (x, x.bfloat16()):
            expected = base + F.interpolate(src.float(), size=(8, 12, 20), mode="trilinear", align_corners=False)
            got = upsample2_add(base, src)
            assert got.dtype == torch.float32
            torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)
    finally:
        torch.set_num_threads(before)
    assert not torch.equal(base, got)  # a new tensor: base is not written


def test_inference_forward_is_the_autograd_forward():
    """The shipped network's compiled CPU inference kernels (PSS sampling, the U-Net's
    upsampling) give the depth of the torch paths that training runs through. Without the
    ZNCC prior (tests/test_zncc.py pins its kernel): its sharp scores turn float-rounding
    differences of the volumes into a few pixels' plane changes."""
    import dataclasses

    model = load_model("default")
    model.config = dataclasses.replace(model.config, zncc_weight=0.0)
    images, K, T, dmin, dmax = _inputs(N=4, H=64, W=96)
    K[..., :2, :] *= 2
    with torch.enable_grad():
        reference = model(images, K, T, dmin, dmax)
    with torch.no_grad():
        compiled = model(images, K, T, dmin, dmax)
    for key in ("depth", "sigma"):
        torch.testing.assert_close(compiled[key], reference[key].detach(), atol=2e-3, rtol=0)
    torch.testing.assert_close(compiled["confidence"], reference["confidence"].detach(), atol=1e-3, rtol=0)
