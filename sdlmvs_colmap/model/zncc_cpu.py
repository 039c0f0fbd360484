""":func:`~.zncc.zncc_volume` on a CPU as one compiled pass (numba), row by row.

The torch version makes some thirty passes over every warped plane (project, sample, three
window means, the score), each through memory; here each row of a plane is warped, summed
and scored while it is in cache. The scores are the torch version's to float32 rounding
(``tests/test_zncc.py``). Loops are written for LLVM to vectorise: float32 throughout, the
division and index arithmetic in one loop, the gathers in another, masks as 0/1 floats (as
one branchy, mixed-precision loop the warp stayed scalar and ran 3x slower). Sources of one
size only (zncc_volume falls back to torch otherwise). Planes run in parallel on
torch's thread count (:mod:`.cpu_threads`).
"""
from __future__ import annotations

import math
import numba
import numpy as np
import torch
import torch.nn.functional as F

from .cpu_threads import run_threads, thread_slices
from .cpu_threads import to_numpy as _np
from .warping import pixel_grid, rays

_F0, _F1 = np.float32(0), np.float32(1)


@numba.njit(cache=True, nogil=True)
def _warp_row(src, Hs, Ws, r0, r1, r2, t, depth, row, inside, idx, wx, wy, near):  # pragma: no cover
    """Bilinear samples of ``src`` ((Hs + 2) x (Ws + 2) flat, a zero border) along one row of
    rays at per-pixel depths into ``row`` (zeros outside, as grid_sample's zero padding), and
    ``inside`` 1 where the warp lands on the image. idx, wx, wy, near: scratch."""
    lo, wmax, hmax = np.float32(-1), np.float32(Ws), np.float32(Hs)
    stride = np.int32(Ws + 2)
    for x in range(row.shape[0]):
        z = t[2] + r2[x] * depth[x]
        ok = z > np.float32(1e-6)
        zs = z if ok else _F1
        px = (t[0] + r0[x] * depth[x]) / zs if ok else lo
        py = (t[1] + r1[x] * depth[x]) / zs if ok else lo
        inside[x] = _F1 if (px >= _F0) & (px <= wmax - _F1) & (py >= _F0) & (py <= hmax - _F1) else _F0
        near[x] = _F1 if (px > lo) & (px < wmax) & (py > lo) & (py < hmax) else _F0
        qx = min(max(px + _F1, _F0), wmax + _F1)  # in the bordered image; clamped, so that far
        qy = min(max(py + _F1, _F0), hmax + _F1)  # warps (near 0) still index inside it
        x0, y0 = min(np.int32(qx), np.int32(Ws)), min(np.int32(qy), np.int32(Hs))
        wx[x], wy[x] = qx - np.float32(x0), qy - np.float32(y0)
        idx[x] = y0 * stride + x0
    for x in range(row.shape[0]):
        i = idx[x]
        a, b, c, d = src[i], src[i + 1], src[i + stride], src[i + stride + 1]
        top = a + wx[x] * (b - a)
        bottom = c + wx[x] * (d - c)
        row[x] = near[x] * (top + wy[x] * (bottom - top))


@numba.njit(cache=True, nogil=True)
def _row_sums(padded, ref_padded, window, out):  # pragma: no cover
    """Window sums along a row of s, s * s and s * ref into out (3, W); padded: the row with
    window // 2 zeros at each end."""
    out[:] = 0
    W = out.shape[1]
    for k in range(window):
        for x in range(W):
            v = padded[x + k]
            out[0, x] += v
            out[1, x] += v * v
            out[2, x] += v * ref_padded[x + k]


@numba.njit(cache=True, nogil=True)
def zncc_planes(ref_padded, mu_r, var_r, inv_n, src, Hs, Ws, ray, t, planes, f, window, eps, out):  # pragma: no cover
    """One batch element of :func:`~.zncc.zncc_volume`.

    ref_padded: (H, W + 2r) grey with r = window // 2 zeros each side; mu_r, var_r: (H, W)
    its window means and variances; inv_n: (H, W) 1 / the inside count of each window; src:
    (N, (Hs + 2) (Ws + 2)) flat grey with a zero border; ray: (N, 3, H, W)
    :func:`~.warping.rays`; t: (N, 3) the translations H[:3, 3]; planes: (D, h, w) depths
    with H = f h, W = f w; out: (D, h, w), written.
    """
    N = src.shape[0]
    H, W = mu_r.shape
    D, h, w = planes.shape
    R = window // 2
    eps2 = np.float32(eps * eps)
    cell = np.float32(1.0 / (f * f))
    for d in range(D):
        depth = np.empty((h, W), np.float32)  # the plane's depth at every pixel column of a cell row
        for cy in range(h):
            for x in range(W):
                depth[cy, x] = planes[d, cy, x // f]
        ring = np.zeros((N, window, 3, W), np.float32)  # row sums of each source's last rows
        inside = np.zeros((N, window, W), np.float32)
        padded = np.zeros(W + 2 * R, np.float32)
        idx = np.empty(W, np.int32)
        wx, wy, near = np.empty(W, np.float32), np.empty(W, np.float32), np.empty(W, np.float32)
        acc = np.empty((3, W), np.float32)
        total, count = np.empty(W, np.float32), np.empty(W, np.float32)
        out[d] = 0
        for yy in range(H + R):  # row yy enters the rings, row y = yy - R is scored
            slot = yy % window
            for i in range(N):
                if yy < H:
                    _warp_row(src[i], Hs, Ws, ray[i, 0, yy], ray[i, 1, yy], ray[i, 2, yy], t[i],
                              depth[yy // f], padded[R:R + W], inside[i, slot], idx, wx, wy, near)
                    _row_sums(padded, ref_padded[yy], window, ring[i, slot])
                else:
                    ring[i, slot] = 0
            y = yy - R
            if y < 0:
                continue
            total[:] = 0
            count[:] = 0
            for i in range(N):
                acc[:] = 0
                for k in range(window):
                    for c in range(3):
                        for x in range(W):
                            acc[c, x] += ring[i, k, c, x]
                m = inside[i, y % window]  # row y entered R rows ago
                for x in range(W):
                    n = inv_n[y, x]
                    mu_s = acc[0, x] * n
                    var_s = max(acc[1, x] * n - mu_s * mu_s, _F0)
                    score = (acc[2, x] * n - mu_r[y, x] * mu_s) / math.sqrt((var_r[y, x] + eps2) * (var_s + eps2))
                    total[x] += m[x] * score
                    count[x] += m[x]
            cy = y // f
            for x in range(W):
                if count[x] > 0:
                    out[d, cy, x // f] += total[x] / count[x] * cell


def zncc_volume_cpu(ref: torch.Tensor, mu_r: torch.Tensor, var_r: torch.Tensor, inv_n: torch.Tensor,
                    sources: list[torch.Tensor], Hs: list[torch.Tensor], hyps: torch.Tensor,
                    window: int, eps: float) -> torch.Tensor:
    """The body of :func:`~.zncc.zncc_volume` on CPU tensors (shapes there); mu_r, var_r:
    (B, H, W) the reference's window means and variances, inv_n (H, W) 1 / inside counts."""
    B, H, W = ref.shape
    D, h, w = hyps.shape[-3:]
    R = window // 2
    u, v = pixel_grid(H, W, ref.device)
    out = torch.empty(B, D, h, w)
    for b in range(B):
        src = F.pad(torch.stack([s[b] for s in sources]).float(), (1, 1, 1, 1))
        ray = torch.stack([torch.stack(rays(Hm[b:b + 1], u, v))[:, 0] for Hm in Hs])
        t = torch.stack([Hm[b, :3, 3] for Hm in Hs]).float()
        args = (_np(F.pad(ref[b].float(), (R, R))), _np(mu_r[b]), _np(var_r[b]), _np(inv_n),
                _np(src.flatten(1)), src.shape[-2] - 2, src.shape[-1] - 2, _np(ray), _np(t))
        planes, dst = _np(hyps[b]), out[b].numpy()
        run_threads(zncc_planes, [(*args, planes[s], H // h, window, eps, dst[s]) for s in thread_slices(D)])
    return out
