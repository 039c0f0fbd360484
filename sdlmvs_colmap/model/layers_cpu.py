"""The 3D U-Net's upsampling on a CPU without autograd, compiled (numba).

torch's trilinear interpolation took 0.4 s of a 4.3 s densify forward pass on this CPU
(about 6 ns an output element, bf16 or float32). :func:`upsample2_add` does the U-Net's
exact 2x case as three separable linear passes, the last one adding into the skip volume,
in float32 (torch rounds a bf16 input's interpolation to bf16; this does not). Planes of the
channels run in parallel on torch's thread count (:mod:`.cpu_threads`).
"""
from __future__ import annotations

import numba
import numpy as np
import torch

from .cpu_threads import run_threads, thread_slices


@numba.njit(cache=True, nogil=True)
def _taps(n):  # pragma: no cover
    """The two input indices and the second's weight of each of 2n outputs of a 2x linear
    upsampling with align_corners=False (source x = o / 2 - 0.25, clamped at 0, as torch)."""
    i0, i1 = np.empty(2 * n, np.int32), np.empty(2 * n, np.int32)
    w1 = np.empty(2 * n, np.float32)
    for o in range(2 * n):
        src = max(np.float32(0.5) * (np.float32(o) + np.float32(0.5)) - np.float32(0.5), np.float32(0))
        k = np.int32(src)
        i0[o], i1[o], w1[o] = k, min(k + 1, n - 1), src - np.float32(k)
    return i0, i1, w1


@numba.njit(cache=True, nogil=True)
def upsample2_add_channels(x, out):  # pragma: no cover
    """out (C, 2D, 2h, 2w) += the trilinear 2x upsampling of x (C, D, h, w), float32."""
    C, D, h, w = x.shape
    di0, di1, dw1 = _taps(D)
    hi0, hi1, hw1 = _taps(h)
    wi0, wi1, ww1 = _taps(w)
    one = np.float32(1)
    rows = np.empty((h, 2 * w), np.float32)
    planes = np.empty((D, 2 * h, 2 * w), np.float32)
    for c in range(C):
        for d in range(D):
            for y in range(h):
                for o in range(2 * w):
                    a, b = x[c, d, y, wi0[o]], x[c, d, y, wi1[o]]
                    rows[y, o] = a + ww1[o] * (b - a)
            for o in range(2 * h):
                r0, r1, t = hi0[o], hi1[o], hw1[o]
                for q in range(2 * w):
                    planes[d, o, q] = rows[r0, q] * (one - t) + rows[r1, q] * t
        for o in range(2 * D):
            p0, p1, t = di0[o], di1[o], dw1[o]
            for y in range(2 * h):
                for q in range(2 * w):
                    out[c, o, y, q] += planes[p0, y, q] * (one - t) + planes[p1, y, q] * t


def upsample2_add(base: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``base + F.interpolate(x, size=base.shape[2:], mode="trilinear", align_corners=False)``
    for base (B, C, 2D, 2h, 2w) and x (B, C, D, h, w) CPU tensors: a new float32 tensor."""
    out = base.detach().to(torch.float32, memory_format=torch.contiguous_format, copy=True)  # one copy
    src = x.detach().float().contiguous()
    B, C = x.shape[:2]
    run_threads(upsample2_add_channels,
                [(src[b, s].numpy(), out[b, s].numpy()) for b in range(B) for s in thread_slices(C)])
    return out
