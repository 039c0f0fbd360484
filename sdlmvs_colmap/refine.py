"""Photometric refinement of a network depth map: a ZNCC search inside the DHD range.

Not in the paper. SDL-MVS's last stage spreads 8 planes over D ± 2σ (DHD), so its expected
depth is as precise as its probability distribution, which on photos unlike the training
set is blurred. Here each pixel tries ``hypotheses`` depths evenly spaced over d ± k·σ
(k = ``sigmas``, the half-range kept between ``min_half_range`` and ``max_half_range`` times
d) and keeps the one whose window matches the sources best, by ZNCC at full map
resolution, with a parabola through the best score and its neighbours for the sub-step.
The network chooses the basin; classical matching sharpens it within. A pixel keeps the
network's depth where nothing in the range matches (best ZNCC below ``min_zncc``: no
texture, or occluded in every source) or where the network's own depth already matches best.

Every map is (h, w) at the depth map's size; K are pixel-centre intrinsics at that size,
``cam_from_world`` 4x4 (OpenCV axes: x right, y down, z forward); depth is camera z in metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_GREY = np.float32([0.299, 0.587, 0.114])


@dataclass
class RefineOptions:
    """hypotheses: depths tried per pixel (odd, so the network's own is one of them).
    sigmas: half-range in DHD σ; min_half_range / max_half_range: its bounds as fractions of
    the depth (σ can be ~0 or metres). window: ZNCC window side (odd). top_k: the score of a
    depth is the mean of its best ``top_k`` sources' ZNCC (a source that does not see the
    pixel should not veto it). min_zncc: below this best score the network's depth stays.
    eps: floor of the ZNCC denominator (grey levels in [0, 1])."""

    hypotheses: int = 9
    sigmas: float = 2.0
    min_half_range: float = 0.002
    max_half_range: float = 0.03
    window: int = 7
    top_k: int = 2
    min_zncc: float = 0.3
    eps: float = 1e-4


def to_grey(rgb: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8 RGB -> (h, w) float32 grey in [-0.5, 0.5] (centred: less float32
    cancellation in the window variances)."""
    return (rgb.astype(np.float32) @ _GREY) / np.float32(255) - np.float32(0.5)


def source_rays(K_ref: np.ndarray, T_ref: np.ndarray, K_src: np.ndarray, T_src: np.ndarray,
                shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The source projection of every reference pixel as a function of its depth d:
    ``[u·z, v·z, z] = a · d + b``. Returns a (3, h, w) and b (3,), float32."""
    h, w = shape
    rel = T_src @ np.linalg.inv(T_ref)  # source_from_reference
    M = K_src @ rel[:3, :3] @ np.linalg.inv(K_ref)
    xs, ys = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)[:, None]
    a = np.stack([(M[i, 0] * xs + M[i, 1] * ys + M[i, 2]).astype(np.float32) for i in range(3)])
    return a, (K_src @ rel[:3, 3]).astype(np.float32)


class _Matcher:
    """Window ZNCC of a reference against its sources at per-pixel depth hypotheses.

    ref, sources: grey images (:func:`to_grey`); K_ref, K_srcs pixel-centre at the
    reference's map size; ``score(d)`` is the mean ZNCC of the best ``top_k`` sources at
    depth map ``d`` (h, w), -1 where fewer than ``top_k`` sources hold the whole window.
    """

    def __init__(self, ref: np.ndarray, sources: list[np.ndarray], K_ref: np.ndarray, T_ref: np.ndarray,
                 K_srcs: list[np.ndarray], T_srcs: list[np.ndarray], window: int, top_k: int, eps: float):
        self.win, self.eps = (window, window), eps
        self.ref, self.sources = ref, sources
        self.mu_r = self.box(ref)
        self.var_r = np.maximum(self.box(ref * ref) - self.mu_r * self.mu_r, 0)
        self.rays = [source_rays(K_ref, T_ref, K, T, ref.shape) for K, T in zip(K_srcs, T_srcs)]
        self.k = min(top_k, len(sources))
        self.kernel = np.ones((window, window), np.uint8)

    def box(self, x: np.ndarray) -> np.ndarray:  # window means
        return cv2.blur(x, self.win, borderType=cv2.BORDER_REFLECT)

    def score(self, d: np.ndarray) -> np.ndarray:
        h, w = d.shape
        has_depth = d > 0
        # the best top_k sources' scores, kept sorted (best first) as the sources stream by
        top = np.full((self.k, h, w), -np.inf, np.float32)
        for src, (a, b) in zip(self.sources, self.rays):
            z = a[2] * d + b[2]
            front = z > 1e-6
            zs = np.where(front, z, 1)
            mx = (a[0] * d + b[0]) / zs
            my = (a[1] * d + b[1]) / zs
            sh, sw = src.shape
            inside = front & has_depth & (mx >= -0.5) & (mx <= sw - 0.5) & (my >= -0.5) & (my <= sh - 0.5)
            warped = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            mu_s = self.box(warped)
            var_s = np.maximum(self.box(warped * warped) - mu_s * mu_s, 0)
            cov = self.box(self.ref * warped) - self.mu_r * mu_s
            zncc = cov / np.sqrt(self.var_r * var_s + self.eps * self.eps)
            # the whole window lands in the source
            whole = cv2.erode(inside.view(np.uint8), self.kernel, borderType=cv2.BORDER_REFLECT).view(bool)
            x = np.where(whole, zncc, np.float32(-1))
            for i in range(self.k):  # insert x: each slot keeps the larger, passes the smaller on
                top[i], x = np.maximum(top[i], x), np.minimum(top[i], x)
        return top.mean(0) if self.k > 1 else top[0]


def _parabola_peak(scores: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel of scores (n, h, w): the best index, its score and the sub-step offset in
    [-0.5, 0.5] of a parabola through it and its neighbours (0 at the ends or where flat)."""
    n = scores.shape[0]
    best = scores.argmax(0)
    s_best = np.take_along_axis(scores, best[None], 0)[0]
    s_lo = np.take_along_axis(scores, np.maximum(best - 1, 0)[None], 0)[0]
    s_hi = np.take_along_axis(scores, np.minimum(best + 1, n - 1)[None], 0)[0]
    curv = s_lo - 2 * s_best + s_hi
    inner = (best > 0) & (best < n - 1) & (curv < -1e-6)
    sub = np.where(inner, 0.5 * (s_lo - s_hi) / np.where(inner, curv, -1), 0)
    return best, s_best, sub


def zncc_refine(depth: np.ndarray, sigma: np.ndarray, ref: np.ndarray, sources: list[np.ndarray],
                K_ref: np.ndarray, T_ref: np.ndarray, K_srcs: list[np.ndarray], T_srcs: list[np.ndarray],
                options: RefineOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Refined depth (h, w) float32 and the mask of pixels that moved.

    depth, sigma: the network's maps (0 depth = none, left as it is); ref, sources: grey
    images (:func:`to_grey`) at the map's size; K_ref, K_srcs at that size.
    """
    o = options or RefineOptions()
    if o.hypotheses < 3 or o.hypotheses % 2 == 0:
        raise ValueError(f"hypotheses must be odd and at least 3, got {o.hypotheses}")
    h, w = depth.shape
    if not sources:
        return depth.astype(np.float32), np.zeros((h, w), bool)
    m = _Matcher(ref, sources, K_ref, T_ref, K_srcs, T_srcs, o.window, o.top_k, o.eps)
    d = depth.astype(np.float32)
    half = np.clip(o.sigmas * np.nan_to_num(sigma.astype(np.float32)), o.min_half_range * d, o.max_half_range * d)
    has_depth = d > 0
    steps = np.linspace(-1, 1, o.hypotheses, dtype=np.float32)
    scores = np.stack([m.score(np.where(has_depth, d + t * half, 0)) for t in steps])
    best, s_best, sub = _parabola_peak(scores)
    t_best = steps[best] + sub * (steps[1] - steps[0])
    moved = has_depth & (s_best >= o.min_zncc) & (s_best > scores[o.hypotheses // 2])
    out = np.where(moved, d + t_best * half, d).astype(np.float32)
    return out, moved


def refine_with_images(depth: np.ndarray, sigma: np.ndarray, rgbs: list[np.ndarray], Ks: list[np.ndarray],
                       Ts: list[np.ndarray], options: RefineOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`zncc_refine` from RGB uint8 images (h, w, 3) at the map's size, reference first,
    with their pixel-centre K and cam_from_world."""
    grey = [to_grey(rgb) for rgb in rgbs]
    return zncc_refine(depth, sigma, grey[0], grey[1:], Ks[0], Ts[0], Ks[1:], Ts[1:], options)
