"""Progressive Space deformable Sampling (PSS), paper Section III-B.

Reading of the paper used here (its equations leave the tensor shapes open):

1. The source feature ``F_i`` is warped to the reference at the stage's *centre* depth (the
   previous stage's estimate; mid-range in stage 1) and concatenated with ``F_1``. A small 2D
   conv head on that pair predicts, per reference pixel: the 3D frustum offset
   ``(du, dv, dd)`` (pixels, pixels, local plane spacings), ``N`` 2D offsets with softmax
   weights, and a view-weight logit. Predicting from the centre-aligned pair (instead of the
   unaligned ``cat(F_1, F_i)``) keeps the two features in correspondence, and one prediction
   per pixel (instead of per plane) keeps the cost linear in the planes.
2. Every frustum point ``(u + du, v + dv, R_j + dd)`` is mapped by ``H_i = K_i T_i T_1^-1 K_1^-1``
   into source ``i``; the ``N`` 2D offsets are added there, each point is sampled bilinearly
   and the samples are summed with their weights: ``Y_i`` (B, C, D, h, w).
3. The new reference feature is ``F^_1 = sum_i w_i Y_i`` with ``Y_1 = F_1`` and per-pixel view
   weights ``w`` (softmax over the views). The cost volume is the variance of
   ``{F^_1, Y_2, ..., Y_N}``.

Group-wise correlation (``SDLMVSConfig.cost = "gwc"``, our addition for issue 12's design
question; the cost of GwcNet, Guo et al. 2019, as later MVS networks use it): the C channels are split into
G groups and the cost is the mean over sources of the per-group mean of ``F^_1 * Y_i``,
(B, G, D, h, w). Each source is compared with the reference mixed *without* it,
``(F^_1 - w_i Y_i) / (1 - w_i)``: otherwise ``w_i |Y_i|^2`` would reward bright samples, not
matching ones. A sample outside its source is zero and so correlates to zero ("no evidence"),
where variance reads it as a feature.

Visibility (``SDLMVSConfig.visibility``, our addition; off in the paper and in the stage-1-5
weights): a source counts only where the frustum point projects inside it. The variance and
the view weights of ``F^_1`` are then taken over the views that see each (plane, pixel),
instead of treating a zero-padded sample as a feature: on an oblique survey a quarter of a
photo's pixels lie in one source or none, and the in/out boundary of a source moves with the
plane, which a zero-padded variance turns into false minima. Flipping it on a network trained
without it makes depth worse (the 3D U-Net learned the zero-padded statistics): it is trained.

Where it runs: ``SDLMVSConfig.pss_stages`` lists the cascade stages with PSS, the others
warp plainly. The paper uses it at every stage and leaves the number of 2D points open; the
shipped ``default`` runs 2 points at stages 1 and 2 only, for CPU speed: at full resolution
the deformable samples cost more than the rest of the network, and removing stage 3's PSS
from a network trained with it moved validation MAE by only 0.01-0.02 m before retraining
(``docs/MODEL_CARD.md``).

Offsets are bounded by ``tanh`` and their last layer starts at zero, so training starts from
plain homography warping (2D points start at fixed random spots within ``point_init_px``,
the paper's "random point" initialisation; with ``pss="off"`` the module is exactly the
Cas-MVSNet variance volume). With zero offsets and uniform weights, ``Y_i`` equals
:func:`~sdlmvs_colmap.model.warping.homography_warp` (tested).
"""
from __future__ import annotations


import torch
import torch.nn as nn

from .warping import homography_warp, pixel_grid, project, sample, warp_points


class PSS(nn.Module):
    """Deformable source sampling and view aggregation for one stage; returns the cost volume."""

    def __init__(self, channels: int, mode: str = "both", points: int = 4, max_shift_px: float = 2.0,
                 max_shift_planes: float = 1.0, max_offset_px: float = 2.0, point_init_px: float = 1.0,
                 seed: int = 0, visibility: bool = False, groups: int | None = None):
        super().__init__()
        self.mode = mode
        self.visibility = visibility
        self.groups = groups  # None: variance cost; else group-wise correlation with this many groups
        self.use_3d = mode in ("3d", "both")
        self.use_2d = mode in ("2d", "both")
        self.points = points if self.use_2d else 1
        self.max_shift_px = max_shift_px
        self.max_shift_planes = max_shift_planes
        self.max_offset_px = max_offset_px
        if mode == "off":
            return
        n_out = (3 if self.use_3d else 0) + (3 * self.points if self.use_2d else 0) + 1
        self.head = nn.Sequential(
            nn.Conv2d(2 * channels, channels, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(channels, n_out, 3, padding=1))
        self.ref_logit = nn.Conv2d(channels, 1, 1)
        last = self.head[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        if self.use_2d:
            g = torch.Generator().manual_seed(seed)
            start = (torch.rand(2 * self.points, generator=g) * 2 - 1) * point_init_px
            lo = 3 if self.use_3d else 0
            with torch.no_grad():
                last.bias[lo:lo + 2 * self.points] = torch.atanh((start / max_offset_px).clamp(-0.99, 0.99))

    def forward(self, ref: torch.Tensor, srcs: list[torch.Tensor], Hs: list[torch.Tensor],
                hyps: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
        """Cost volume: variance (B, C, D, h, w), or with ``groups`` the group-wise
        correlation (B, G, D, h, w).

        ref: (B, C, h, w) reference feature; srcs: N-1 source features (B, C, h, w);
        Hs: N-1 reference-to-source transforms (B, 4, 4) at this stage's resolution;
        hyps: (B, D, h, w) depth hypotheses; centre: (B, h, w) depth the offsets are
        predicted at.
        """
        n_views = len(srcs) + 1
        if self.groups is None and not torch.is_grad_enabled():
            return self._streamed(ref, srcs, Hs, hyps, centre)
        if self.visibility:
            return self._visible(ref, srcs, Hs, hyps, centre)
        if self.mode == "off":
            ys = (homography_warp(src, H, hyps) for src, H in zip(srcs, Hs))
            if self.groups is not None:
                return group_correlation(ref[:, :, None], list(ys), self.groups)
            return _variance(ref[:, :, None], ys, n_views)
        logits = [self.ref_logit(ref)[:, 0]]
        ys = []
        for src, H in zip(srcs, Hs):
            y, logit = self.sample_source(ref, src, H, hyps, centre)
            ys.append(y)
            logits.append(logit)
        w = torch.softmax(torch.stack(logits, 1), 1)
        fused = _ViewMix.apply(w, ref, *ys)
        if self.groups is not None:
            return group_correlation(fused, ys, self.groups, w[:, 1:])
        return _variance(fused, ys, n_views)

    def _source(self, ref, src, H, hyps, centre, raw=None):
        """``Y_i`` (B, C, D, h, w), its view logit (B, h, w) or None (plain warping), and with
        ``visibility`` where the frustum points land inside the source (B, 1, D, h, w), 1.0 /
        0.0 (else None). ``raw``: the head's output if already predicted."""
        if self.mode != "off" and raw is None:
            raw = self.predict(ref, src, H, centre)
        u, v, depth, off, pw = self.frustum_points(raw, hyps)
        vol = warp_points(src, H, u, v, depth, off, pw)
        seen = None
        if self.visibility:
            h, w = src.shape[-2:]
            x, y = project(H, u[:, None], v[:, None], depth)
            seen = ((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)).to(vol.dtype)[:, None]
        return vol, None if raw is None else raw[:, -1], seen

    def _weights(self, ref, logits):
        """Softmax view weights (B, N, h, w) of ``F^_1``, or None for plain warping."""
        if logits[0] is None:
            return None
        return torch.softmax(torch.stack([self.ref_logit(ref)[:, 0]] + logits, 1), 1)

    def _visible(self, ref, srcs, Hs, hyps, centre) -> torch.Tensor:
        """The training path with ``visibility`` (plain autograd: masks, renormalised weights)."""
        vols, logits, seens = zip(*(self._source(ref, src, H, hyps, centre) for src, H in zip(srcs, Hs)))
        w = self._weights(ref, list(logits))
        ys = [v * m for v, m in zip(vols, seens)]
        count = 1 + sum(seens)
        if w is None:
            fused = ref[:, :, None]
        else:
            ws = [w[:, i + 1, None, None] * m for i, m in enumerate(seens)]
            fused = (ref[:, :, None] * w[:, 0, None, None] + sum(y * wi for y, wi in zip(ys, ws))) \
                / (w[:, 0, None, None] + sum(ws))
        mean = (fused + sum(ys)) / count
        return (fused * fused + sum(y * y for y in ys)) / count - mean * mean

    def _streamed(self, ref, srcs, Hs, hyps, centre) -> torch.Tensor:
        """:meth:`forward` without autograd, holding 5 volumes instead of N + 3: the view
        weights need only the (2D) heads, so ``F^_1``, the sum and the sum of squares of the
        ``Y_i`` are accumulated one source at a time (with ``visibility``, the count of the
        views that see each point and the sum of their weights too)."""
        raws = [None if self.mode == "off" else self.predict(ref, src, H, centre) for src, H in zip(srcs, Hs)]
        w = self._weights(ref, [None if r is None else r[:, -1] for r in raws])
        if ref.device.type == "cpu" and not self.visibility:
            return self._accumulated(ref, srcs, Hs, hyps, raws, w)
        if self.mode == "off" and not self.visibility:  # plain warping: nothing to stream
            return _variance(ref[:, :, None], (homography_warp(src, H, hyps) for src, H in zip(srcs, Hs)),
                             len(srcs) + 1)
        fused = total = sq = count = wsum = None
        for i, (src, H) in enumerate(zip(srcs, Hs), start=1):
            vol, _, seen = self._source(ref, src, H, hyps, centre, raws[i - 1])
            if self.visibility:
                vol.mul_(seen)
                count = seen + 1 if count is None else count.add_(seen)
                if w is not None:
                    wi = seen * w[:, i, None, None]
                    wsum = wi.add_(w[:, 0, None, None]) if wsum is None else wsum.add_(wi)
            if fused is None:
                fused = ref[:, :, None].expand_as(vol).clone() if w is None else \
                    (vol * w[:, i, None, None]).addcmul_(ref[:, :, None], w[:, 0, None, None])
                total, sq = vol.clone(), vol * vol
            else:
                if w is not None:
                    fused.addcmul_(vol, w[:, i, None, None])
                total.add_(vol)
                sq.addcmul_(vol, vol)
            del vol
        if wsum is not None:
            fused.div_(wsum)  # renormalised over the views that see the point
        return _variance_of_sums(total, sq, fused, count if count is not None else len(srcs) + 1)

    def _accumulated(self, ref, srcs, Hs, hyps, raws, w) -> torch.Tensor:
        """:meth:`_streamed` on a CPU without visibility: each source's samples go straight
        into the sums (``warping_cpu.accumulate_points_cpu``), no ``Y_i`` volume is written.
        raws: the heads' outputs (None: plain warping); w: the view weights or None."""
        from .warping_cpu import accumulate_points_cpu

        B, C = ref.shape[:2]
        shape = (B, C, *hyps.shape[1:])
        total, sq = torch.zeros(shape), torch.zeros(shape)
        fused = None if w is None else (ref.float()[:, :, None] * w[:, 0, None, None]).expand(shape).contiguous()
        for i, (src, H, raw) in enumerate(zip(srcs, Hs, raws), start=1):
            accumulate_points_cpu(src, H, *self.frustum_points(raw, hyps), total, sq,
                                  fused, None if w is None else w[:, i])
        return _variance_of_sums(total, sq, ref.float()[:, :, None] if fused is None else fused, len(srcs) + 1)

    def predict(self, ref: torch.Tensor, src: torch.Tensor, H: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
        """Raw head output (B, n_out, h, w) from the source aligned at ``centre``; the last
        channel is the view logit."""
        aligned = homography_warp(src, H, centre[:, None])[:, :, 0]
        return self.head(torch.cat([ref, aligned], 1)).float()

    def frustum_points(self, raw: torch.Tensor | None, hyps: torch.Tensor):
        """The frustum points of the head output ``raw``: reference coordinates u, v (B, h, w)
        (or :func:`pixel_grid`'s without 3D offsets) and depths (B, D, h, w), and with 2D points
        their source offsets (B, P, 2, h, w) and softmax weights (B, P, h, w) (else None, None).
        With ``mode`` "off" (plain warping) ``raw`` is unused: None."""
        B, D, h, w = hyps.shape
        u, v = pixel_grid(h, w, hyps.device)
        depth = hyps.float()
        k = 0
        if self.use_3d:
            shift = torch.tanh(raw[:, 0:3])
            spacing = (depth[:, -1] - depth[:, 0]) / max(D - 1, 1)
            u = u + self.max_shift_px * shift[:, 0]
            v = v + self.max_shift_px * shift[:, 1]
            depth = (depth + (self.max_shift_planes * shift[:, 2] * spacing)[:, None]).clamp(min=1e-3)
            k = 3
        if not self.use_2d:
            return u, v, depth, None, None
        P = self.points
        off = self.max_offset_px * torch.tanh(raw[:, k:k + 2 * P]).view(B, P, 2, h, w)
        return u, v, depth, off, torch.softmax(raw[:, k + 2 * P:k + 3 * P], 1)

    def sample_points(self, raw: torch.Tensor, H: torch.Tensor, hyps: torch.Tensor):
        """Source coordinates of the frustum points: x, y (B, D, h, w), and with 2D points
        their offsets (B, P, 2, h, w) and softmax weights (B, P, h, w) (else None, None)."""
        u, v, depth, off, weights = self.frustum_points(raw, hyps)
        x, y = project(H, u[:, None], v[:, None], depth)  # (B, D, h, w)
        return x, y, off, weights

    def sample_source(self, ref: torch.Tensor, src: torch.Tensor, H: torch.Tensor, hyps: torch.Tensor,
                      centre: torch.Tensor):
        """Deformably sampled source volume ``Y_i`` (B, C, D, h, w) and its view logit (B, h, w)."""
        raw = self.predict(ref, src, H, centre)
        x, y, off, weights = self.sample_points(raw, H, hyps)
        if off is None:
            return sample(src, x, y), raw[:, -1]
        # points as a leading axis: (B, P, D, h, w) coordinates, one grid_sample for all of them
        vol = sample(src, x[:, None] + off[:, :, 0, None], y[:, None] + off[:, :, 1, None])  # (B, C, P, D, h, w)
        return _PointMix.apply(vol, weights), raw[:, -1]


class _PointMix(torch.autograd.Function):
    """``sum_p vol[:, :, p] * weights[:, p]``: vol (B, C, P, D, h, w), weights (B, P, h, w) ->
    (B, C, D, h, w). Hand-written backward: autograd's broadcast product and reduction
    (or per-point slices, each with a zero-filled full-size gradient) cost twice as much."""

    @staticmethod
    def forward(ctx, vol, weights):
        ctx.save_for_backward(vol, weights)
        w = weights[:, :, None, None]  # (B, P, 1, 1, h, w)
        out = vol[:, :, 0] * w[:, 0]
        for p in range(1, vol.shape[2]):
            out = out.addcmul_(vol[:, :, p], w[:, p])
        return out

    @staticmethod
    def backward(ctx, grad):
        vol, weights = ctx.saved_tensors
        B, C, P, D, h, w = vol.shape
        g_vol = g_w = None
        if ctx.needs_input_grad[0]:  # written in place: a stack would copy the volume once more
            g_vol = grad.new_empty(vol.shape)
            for p in range(P):
                torch.mul(grad, weights[:, p, None, None], out=g_vol[:, :, p])
        if ctx.needs_input_grad[1]:
            g_w = torch.stack([(grad * vol[:, :, p]).view(B, C * D, h, w).sum(1) for p in range(P)], 1)
        return g_vol, g_w


class _ViewMix(torch.autograd.Function):
    """``F^_1 = w_1 F_1 + sum_i w_i Y_i``: weights (B, N, h, w), ref ``F_1`` (B, C, h, w), the
    same at every plane, and N-1 volumes ``Y_i`` (B, C, D, h, w) -> (B, C, D, h, w). Like
    :class:`_PointMix`, the backward reduces over contiguous axes instead of broadcasting."""

    @staticmethod
    def forward(ctx, weights, ref, *ys):
        ctx.save_for_backward(weights, ref, *ys)
        w = weights[:, :, None, None]  # (B, N, 1, 1, h, w)
        out = (ys[0] * w[:, 1]).addcmul_(ref[:, :, None], w[:, 0])
        for i, y in enumerate(ys[1:], start=2):
            out = out.addcmul_(y, w[:, i])
        return out

    @staticmethod
    def backward(ctx, grad):
        weights, ref, *ys = ctx.saved_tensors
        B, C, D, h, w = grad.shape
        plane_sum = grad.sum(2)  # (B, C, h, w): ref enters every plane
        g_w = g_ref = None
        if ctx.needs_input_grad[0]:
            g_w = torch.stack([(plane_sum * ref).sum(1)]
                              + [(grad * y).view(B, C * D, h, w).sum(1) for y in ys], 1)
        if ctx.needs_input_grad[1]:
            g_ref = plane_sum * weights[:, 0, None]
        g_ys = [grad * weights[:, i, None, None] if ctx.needs_input_grad[i + 1] else None
                for i in range(1, len(ys) + 1)]
        return (g_w, g_ref, *g_ys)


def group_correlation(ref: torch.Tensor, ys: list[torch.Tensor], groups: int,
                      weights: torch.Tensor | None = None) -> torch.Tensor:
    """Group-wise correlation cost (B, G, D, h, w): the mean over the sources of
    ``mean_{c in group g} ref_c * y_c``.

    ref: (B, C, D or 1, h, w) reference feature (``F_1``, or PSS's mixed ``F^_1``); ys: the
    N-1 source volumes (B, C, D, h, w); groups: G, a divisor of C. weights: (B, N-1, h, w),
    the sources' shares of ``F^_1``; each source is then compared with
    ``(F^_1 - w_i Y_i) / (1 - w_i)``, the reference mixed without it.
    """
    return _GroupCorrelation.apply(groups, ref, weights, *ys)


class _GroupCorrelation(torch.autograd.Function):
    """:func:`group_correlation` with a hand-written backward (autograd's chain of broadcast
    products, divisions and group means costs several times the variance volume). Per source,
    ``c_i = (a_i - w_i b_i) / (1 - w_i)`` with ``a_i = gmean(ref * y_i)`` and
    ``b_i = gmean(y_i^2)`` (just ``a_i`` without weights); ``d c_i / d w_i = (a_i - b_i) / (1 - w_i)^2``.
    Group sums run in at least float32 (bf16 features under autocast)."""

    @staticmethod
    def forward(ctx, groups, ref, weights, *ys):
        dt = torch.promote_types(ref.dtype, torch.float32)
        total, diffs = None, []
        for i, y in enumerate(ys):
            c = _group_mean(ref * y, groups).to(dt)
            if weights is not None:
                b = _group_mean(y * y, groups).to(dt)
                if ctx.needs_input_grad[2]:
                    diffs.append(c - b)  # a_i - b_i, for the weights' gradient
                wi = weights[:, i, None, None].to(dt)
                c = c.sub_(b.mul_(wi)).div_((1 - wi).clamp(min=1e-3))
            total = c if total is None else total.add_(c)
        ctx.groups, ctx.n = groups, len(ys)
        ctx.save_for_backward(ref, weights, *ys, *diffs)
        return total.div_(len(ys)).to(ref.dtype)

    @staticmethod
    def backward(ctx, grad):
        ref, weights, *rest = ctx.saved_tensors
        G, n = ctx.groups, ctx.n
        ys, diffs = rest[:n], rest[n:]
        k = ref.shape[1] // G
        dt = torch.promote_types(ref.dtype, torch.float32)
        grad = grad.to(dt)
        ref_g = ref.unflatten(1, (G, k))  # (B, G, k, D or 1, h, w): grads broadcast over a group
        g_ref, g_w, g_ys = None, [], []
        for i, y in enumerate(ys):
            y_g = y.unflatten(1, (G, k))
            if weights is None:
                gi = (grad / (n * k))[:, :, None]
            else:
                wi = weights[:, i, None, None].to(dt)
                s = 1.0 / (1 - wi).clamp(min=1e-3)
                gi = (grad * (s / (n * k)))[:, :, None]   # (B, G, 1, D, h, w)
            if ctx.needs_input_grad[1]:
                term = gi * y_g
                if ref.shape[2] != y.shape[2]:            # a one-plane ref meets every plane
                    term = term.sum(3, keepdim=True)
                g_ref = term if g_ref is None else g_ref.add_(term)
            if ctx.needs_input_grad[3 + i]:
                g = gi * ref_g if weights is None else gi * (ref_g - 2 * wi[:, :, None] * y_g)
                g_ys.append(g.flatten(1, 2).to(y.dtype))
            else:
                g_ys.append(None)
            if weights is not None and ctx.needs_input_grad[2]:
                unclamped = ((1 - wi) > 1e-3)[:, 0, 0]
                g_w.append((grad * diffs[i]).flatten(1, 2).sum(1) * (s * s / n)[:, 0, 0] * unclamped)
        g_w = torch.stack(g_w, 1).to(weights.dtype) if g_w else None
        g_ref = None if g_ref is None else g_ref.flatten(1, 2).to(ref.dtype)
        return (None, g_ref, g_w, *g_ys)


def _group_mean(x: torch.Tensor, groups: int) -> torch.Tensor:
    """(B, C, ...) -> (B, G, ...): the mean over each group of C / G channels."""
    return x.unflatten(1, (groups, -1)).mean(2)


def _variance_of_sums(total: torch.Tensor, sq: torch.Tensor, fused: torch.Tensor, n) -> torch.Tensor:
    """Variance over ``n`` views (a number or a per-point count) from the sum and the sum of
    squares of the source volumes and the mixed reference ``fused``; total and sq are reused."""
    mean = total.add_(fused).div_(n)
    return sq.addcmul_(fused, fused).div_(n).addcmul_(mean, mean, value=-1)


def _variance(first: torch.Tensor, ys, n: int) -> torch.Tensor:
    """Variance over ``n`` feature volumes: ``first`` (B, C, D or 1, h, w) and the (B, C, D, h, w)
    volumes of the iterable ``ys``. Without autograd the sums are accumulated in place (no
    stacked copy, one volume alive at a time); with it, :class:`_Variance` gives the gradient
    in one pass per view instead of autograd's chain of products."""
    if torch.is_grad_enabled():
        return _Variance.apply(first, *ys)
    return _accumulate(first, ys, n)[0]


def _accumulate(first: torch.Tensor, ys, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(variance, mean) of ``first`` and ``ys``, accumulated in place."""
    total = sq = None
    for y in ys:
        if total is None:
            total, sq = y + first, y * y
        else:
            total, sq = total.add_(y), sq.addcmul_(y, y)
    mean = total.div_(n)
    return sq.addcmul_(first, first).div_(n).addcmul_(mean, mean, value=-1), mean


class _Variance(torch.autograd.Function):
    """``var = mean_i x_i^2 - mean^2`` over ``(first, *ys)``; ``d var / d x_i = 2 (x_i - mean) / n``
    (summed over the broadcast plane axis for a one-plane ``first``)."""

    @staticmethod
    def forward(ctx, first, *ys):
        var, ctx.mean = _accumulate(first, ys, len(ys) + 1)
        ctx.save_for_backward(first, *ys)
        return var

    @staticmethod
    def backward(ctx, grad):
        first, *ys = ctx.saved_tensors
        g = grad * (2.0 / (len(ys) + 1))
        neg_gm = g.mul(ctx.mean).neg_()
        grads = [torch.addcmul(neg_gm, x, g) if ctx.needs_input_grad[i] else None
                 for i, x in enumerate([first, *ys])]
        if grads[0] is not None and first.shape != grad.shape:
            grads[0] = grads[0].sum(2, keepdim=True)
        return tuple(grads)
