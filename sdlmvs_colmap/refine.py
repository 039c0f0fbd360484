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
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([xs, ys, np.ones_like(xs)]).reshape(3, -1)
    a = (M @ pix).reshape(3, h, w).astype(np.float32)
    return a, (K_src @ rel[:3, 3]).astype(np.float32)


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
    win = (o.window, o.window)
    box = lambda x: cv2.blur(x, win, borderType=cv2.BORDER_REFLECT)  # noqa: E731 (window means)
    mu_r = box(ref)
    var_r = np.maximum(box(ref * ref) - mu_r * mu_r, 0)
    d = depth.astype(np.float32)
    has_depth = d > 0
    half = np.clip(o.sigmas * np.nan_to_num(sigma.astype(np.float32)), o.min_half_range * d, o.max_half_range * d)
    steps = np.linspace(-1, 1, o.hypotheses, dtype=np.float32)
    rays = [source_rays(K_ref, T_ref, K, T, (h, w)) for K, T in zip(K_srcs, T_srcs)]
    k = min(o.top_k, len(sources))
    scores = np.empty((o.hypotheses, h, w), np.float32)
    for i, t in enumerate(steps):
        dk = d + t * half
        per = np.empty((len(sources), h, w), np.float32)
        for j, (src, (a, b)) in enumerate(zip(sources, rays)):
            z = a[2] * dk + b[2]
            front = z > 1e-6
            zs = np.where(front, z, 1)
            mx = (a[0] * dk + b[0]) / zs
            my = (a[1] * dk + b[1]) / zs
            sh, sw = src.shape
            inside = front & has_depth & (mx >= -0.5) & (mx <= sw - 0.5) & (my >= -0.5) & (my <= sh - 0.5)
            warped = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            mu_s = box(warped)
            var_s = np.maximum(box(warped * warped) - mu_s * mu_s, 0)
            cov = box(ref * warped) - mu_r * mu_s
            zncc = cov / np.sqrt(var_r * var_s + o.eps * o.eps)
            whole = box(inside.astype(np.float32)) > 0.999  # the whole window lands in the source
            per[j] = np.where(whole, zncc, -1)
        scores[i] = np.partition(per, len(sources) - k, axis=0)[-k:].mean(0)
    best = scores.argmax(0)
    s_best = np.take_along_axis(scores, best[None], 0)[0]
    s_lo = np.take_along_axis(scores, np.maximum(best - 1, 0)[None], 0)[0]
    s_hi = np.take_along_axis(scores, np.minimum(best + 1, o.hypotheses - 1)[None], 0)[0]
    curv = s_lo - 2 * s_best + s_hi
    inner = (best > 0) & (best < o.hypotheses - 1) & (curv < -1e-6)
    sub = np.where(inner, 0.5 * (s_lo - s_hi) / np.where(inner, curv, -1), 0)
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
