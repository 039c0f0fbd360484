""":func:`~.warping.warp_points` on a CPU without autograd, as one compiled pass (numba).

The torch path projects every plane (a handful of full-size ops), turns the coordinates into
grid_sample's [-1, 1] grid, samples each 2D point into its own volume and mixes the points:
grid_sample alone was the largest cost of a densify forward pass (1.9 of 6.6 s a map). Here
each row of a plane is projected, offset, sampled from channels-last features (the four
corners' channels are contiguous) and mixed while it is in cache, and only the mixed volume
is written (or, for PSS's streamed variance, only added into its sums:
:func:`accumulate_points_cpu`). The samples are the torch path's to float32 rounding
(``tests/test_pss.py``); the differences come from grid_sample's coordinate normalisation.
Loops are laid out for LLVM to vectorise, as in :mod:`.zncc_cpu`; planes run in parallel on
torch's thread count (:mod:`.cpu_threads`).
"""
from __future__ import annotations

import numba
import numpy as np
import torch
import torch.nn.functional as F

from .cpu_threads import run_threads, thread_slices
from .cpu_threads import to_numpy as _np
from .warping import rays

_F0, _F1 = np.float32(0), np.float32(1)


@numba.njit(cache=True, nogil=True)
def sample_planes(src, Hs, Ws, ray, t, depth, off, weights, out, sq, fused, view, mode):  # pragma: no cover
    """One batch element of :func:`warp_points_cpu` (mode 0) or :func:`accumulate_points_cpu`.

    src: ((Hs + 2) (Ws + 2), C) channels-last features with a zero border, flat over pixels;
    ray: (3, h, w) :func:`~.warping.rays`; t: (3,) the translation H[:3, 3]; depth: (D, h, w);
    off: (P, 2, h, w) 2D offsets in source pixels; weights: (P, h, w); out: (C, D, h, w).
    mode 0: out = the samples Y; 1: out += Y and sq += Y^2; 2: as 1, and fused += view Y with
    view (h, w) (sq, fused: (C, D, h, w) like out). A point behind the source camera samples
    zero, as the torch path's far coordinates do.
    """
    C = src.shape[1]
    D, h, w = depth.shape
    P = weights.shape[0]
    stride = np.int32(Ws + 2)
    xmax, ymax = np.float32(Ws + 1), np.float32(Hs + 1)
    far = np.float32(-1e4)
    bx, by = np.empty(w, np.float32), np.empty(w, np.float32)
    idx = np.empty((P, w), np.int32)
    fx, fy = np.empty((P, w), np.float32), np.empty((P, w), np.float32)
    acc = np.empty((w, C), np.float32)
    for d in range(D):
        for yy in range(h):
            for x in range(w):
                dd = depth[d, yy, x]
                z = t[2] + ray[2, yy, x] * dd
                ok = z > np.float32(1e-6)
                zs = z if ok else _F1
                bx[x] = (t[0] + ray[0, yy, x] * dd) / zs if ok else far
                by[x] = (t[1] + ray[1, yy, x] * dd) / zs if ok else far
            for p in range(P):
                for x in range(w):
                    # in the bordered image; clamped, so that far points land on the zero border
                    qx = min(max(bx[x] + off[p, 0, yy, x] + _F1, _F0), xmax)
                    qy = min(max(by[x] + off[p, 1, yy, x] + _F1, _F0), ymax)
                    x0, y0 = min(np.int32(qx), np.int32(Ws)), min(np.int32(qy), np.int32(Hs))
                    fx[p, x], fy[p, x] = qx - np.float32(x0), qy - np.float32(y0)
                    idx[p, x] = y0 * stride + x0
            acc[:] = 0
            for p in range(P):
                for x in range(w):
                    i, ax, ay, wp = idx[p, x], fx[p, x], fy[p, x], weights[p, yy, x]
                    w11 = ax * ay * wp
                    w10 = ay * wp - w11
                    w01 = ax * wp - w11
                    w00 = wp - w01 - w10 - w11
                    for c in range(C):
                        acc[x, c] += (w00 * src[i, c] + w01 * src[i + 1, c]
                                      + w10 * src[i + stride, c] + w11 * src[i + stride + 1, c])
            if mode == 0:
                for c in range(C):
                    for x in range(w):
                        out[c, d, yy, x] = acc[x, c]
                continue
            for c in range(C):
                for x in range(w):
                    y = acc[x, c]
                    out[c, d, yy, x] += y
                    sq[c, d, yy, x] += y * y
            if mode == 2:
                for c in range(C):
                    for x in range(w):
                        fused[c, d, yy, x] += view[yy, x] * acc[x, c]


def warp_points_cpu(feat: torch.Tensor, H: torch.Tensor, u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor,
                    off: torch.Tensor | None, weights: torch.Tensor | None) -> torch.Tensor:
    """:func:`~.warping.warp_points` on CPU tensors (arguments there). Returns (B, C, D, h, w)
    float32."""
    out = torch.empty(*feat.shape[:2], *depth.shape[-3:])
    _run(feat, H, u, v, depth, off, weights, out, None, None, None)
    return out


def accumulate_points_cpu(feat, H, u, v, depth, off, weights, total: torch.Tensor, sq: torch.Tensor,
                          fused: torch.Tensor | None = None, view: torch.Tensor | None = None) -> None:
    """PSS's streamed variance sums without the volume: ``total += Y``, ``sq += Y^2`` and, with
    ``fused``, ``fused += view Y``, for Y = :func:`warp_points_cpu` of the same arguments.
    total, sq, fused: (B, C, D, h, w) contiguous float32, written in place; view: (B, h, w)."""
    _run(feat, H, u, v, depth, off, weights, total, sq, fused, view)


def _run(feat, H, u, v, depth, off, weights, out, sq, fused, view) -> None:
    B, C = feat.shape[:2]
    D, h, w = depth.shape[-3:]
    mode = 0 if sq is None else 1 if fused is None else 2
    if off is None:
        off, weights = torch.zeros(B, 1, 2, h, w), torch.ones(B, 1, h, w)
    ray = torch.stack([r.expand(B, h, w) for r in rays(H, u, v)], 1)
    t = H[:, :3, 3]
    src = F.pad(feat.detach().float(), (1, 1, 1, 1)).permute(0, 2, 3, 1)  # (B, hs + 2, ws + 2, C)
    Hs, Ws = feat.shape[-2:]
    unused = np.zeros((1, 1, 1, 1), np.float32)  # sq, fused and view in mode 0
    for b in range(B):
        args = (_np(src[b]).reshape(-1, C), Hs, Ws, _np(ray[b]), _np(t[b]))
        planes, o, wts = _np(depth[b].expand(D, h, w)), _np(off[b]), _np(weights[b])
        dst = [a[b].numpy() if a is not None else unused for a in (out, sq, fused)]
        v = _np(view[b]) if view is not None else unused[0, 0]
        run_threads(sample_planes, [(*args, planes[s], o, wts, *(a[:, s] if a is not unused else a for a in dst),
                                     v, mode) for s in thread_slices(D)])
