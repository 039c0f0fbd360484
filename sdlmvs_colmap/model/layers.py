"""Feature pyramid and 3D cost regularisation networks."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def _conv2d(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _mkldnn(x: torch.Tensor, w: torch.Tensor, padding: int) -> torch.Tensor:
    return torch.ops.aten.mkldnn_convolution(x, w, None, [padding] * 3, [1] * 3, [1] * 3, 1)


class _OneDnnConv3d(torch.autograd.Function):
    """Stride-1 3D convolution whose forward *and* backward run as oneDNN forward convolutions.

    PyTorch's CPU dispatcher sends batch-1 volumes with ``C * D * H`` <= 20480 (and all their
    backward passes) to the naive ``slow_conv3d`` kernel, 10x slower here. The gradients are
    convolutions too: grad_input = conv(grad_out, flipped transposed weight), and
    grad_weight = conv(input with batch and channels swapped, grad_out likewise).
    """

    @staticmethod
    def forward(ctx, x, weight, bias, padding: int):
        ctx.save_for_backward(x, weight)
        ctx.padding = padding
        ctx.has_bias = bias is not None
        y = _mkldnn(x, weight, padding)
        return y if bias is None else y + bias.view(1, -1, 1, 1, 1)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        p = ctx.padding
        grad = grad.contiguous()
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            k = weight.shape[-1]
            gx = _mkldnn(grad, weight.flip(2, 3, 4).transpose(0, 1).contiguous(), k - 1 - p)
        if ctx.needs_input_grad[1]:
            gw = _mkldnn(x.transpose(0, 1).contiguous(), grad.transpose(0, 1).contiguous(), p).transpose(0, 1)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            gb = grad.sum((0, 2, 3, 4))
        return gx, gw, gb, None


def cpu_has_fast_bf16() -> bool:
    """True on CPUs with AMX or AVX-512-BF16, where oneDNN's bf16 kernels beat float32."""
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def cpu_autocast_bf16() -> bool:
    """True inside ``torch.autocast("cpu", dtype=torch.bfloat16)``."""
    return torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16


class Conv3d(nn.Conv3d):
    """Cubic stride-1 ``nn.Conv3d`` that runs on oneDNN for float32 CPU tensors (forward and
    backward, see :class:`_OneDnnConv3d`). bfloat16 (CPU autocast) and other devices use
    PyTorch's kernels: for bf16 they are oneDNN already, forward and backward, and 2-4x
    faster than the float32 path above (the weight gradient as a forward convolution with a
    volume-sized kernel is slow in bf16). Exception: when training in bf16, volumes of depth
    2 (the bottom of stage 3's U-Net) run in float32, because torch 2.13's single-threaded
    oneDNN bf16 weight gradient of such volumes is NaN or 1e36 on AVX-512-BF16 CPUs without
    AMX (tests/test_bf16.py); they are the smallest volumes of the network."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type != "cpu" or not torch.backends.mkldnn.is_available():
            return super().forward(x)
        bf16 = cpu_autocast_bf16()
        if bf16 and x.shape[2] <= 2 and torch.is_grad_enabled():
            with torch.autocast("cpu", enabled=False):
                return self._onednn(x.float())
        if x.dtype == torch.float32 and not bf16:
            return self._onednn(x)
        return super().forward(x)

    def _onednn(self, x: torch.Tensor) -> torch.Tensor:
        return _OneDnnConv3d.apply(x.contiguous(), self.weight, self.bias, self.padding[0])


def _conv3d(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(Conv3d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm3d(cout), nn.ReLU(inplace=True))


class FeaturePyramid(nn.Module):
    """FPN over three scales: 1/4, 1/2 and 1 of the input side (stages 1, 2, 3).

    (B, 3, H, W) in [0, 1] -> [(B, c1, H/4, W/4), (B, c2, H/2, W/2), (B, c3, H, W)].
    """

    def __init__(self, out_channels: tuple[int, int, int], base: int = 8):
        super().__init__()
        b = base
        self.level0 = nn.Sequential(_conv2d(3, b), _conv2d(b, b))
        self.level1 = nn.Sequential(_conv2d(b, 2 * b, 5, 2), _conv2d(2 * b, 2 * b))
        self.level2 = nn.Sequential(_conv2d(2 * b, 4 * b, 5, 2), _conv2d(4 * b, 4 * b))
        self.top1 = nn.Conv2d(4 * b, 2 * b, 1)
        self.top0 = nn.Conv2d(2 * b, b, 1)
        self.out2 = nn.Conv2d(4 * b, out_channels[0], 1, bias=False)
        self.out1 = nn.Conv2d(2 * b, out_channels[1], 3, padding=1, bias=False)
        self.out0 = nn.Conv2d(b, out_channels[2], 3, padding=1, bias=False)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        # ImageNet-free normalisation: centre the [0, 1] colours
        f0 = self.level0(x - 0.5)
        f1 = self.level1(f0)
        f2 = self.level2(f1)
        i1 = F.interpolate(self.top1(f2), scale_factor=2.0, mode="nearest") + f1
        i0 = F.interpolate(self.top0(i1), scale_factor=2.0, mode="nearest") + f0
        return [self.out2(f2), self.out1(i1), self.out0(i0)]


class CostRegularization(nn.Module):
    """Two-level 3D U-Net: cost volume (B, C, D, h, w) -> logits (B, D, h, w).

    Downsampling is average pooling followed by a stride-1 conv and upsampling is a 1x1x1
    conv plus trilinear interpolation: on the CPU, strided and transposed 3D convolutions
    take PyTorch's slow (non-oneDNN) path and cost several times more. D, h and w must be
    multiples of 4.
    """

    def __init__(self, in_channels: int, base: int):
        super().__init__()
        b = base
        self.c0 = _conv3d(in_channels, b)
        self.c1 = _conv3d(b, 2 * b)
        self.c2 = nn.Sequential(_conv3d(2 * b, 4 * b), _conv3d(4 * b, 4 * b))
        self.u1 = Conv3d(4 * b, 2 * b, 1)
        self.u0 = Conv3d(2 * b, b, 1)
        self.prob = Conv3d(b, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0 = self.c0(x)
        x1 = self.c1(F.avg_pool3d(x0, 2))
        x2 = self.c2(F.avg_pool3d(x1, 2))
        x1 = _upsample2_add(x1, self.u1(x2))
        x0 = _upsample2_add(x0, self.u0(x1))
        return self.prob(x0)[:, 0]


def _upsample2_add(base: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``base`` plus ``x`` upsampled trilinearly to its size (2x: sizes are multiples of 4);
    without autograd on a CPU compiled (:mod:`.layers_cpu`), 3-7x faster than torch's."""
    if x.device.type == "cpu" and not torch.is_grad_enabled():
        from .layers_cpu import upsample2_add  # numba compiles on first use

        return upsample2_add(base, x)
    return base + F.interpolate(x, size=base.shape[2:], mode="trilinear", align_corners=False)
