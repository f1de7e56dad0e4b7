"""Robust multi-scale response (RMSR) loss (paper Sec. III-A3, Eq. 5).

For each labelled point and each scale n in {1, 2, 4, 8}: the source descriptor at ``P_s`` is a
1x1 kernel over the target map ("POI convolution"), i.e. a cosine with every target descriptor.
The loss is the softmax cross-entropy of ``sigma * cos`` at the true target cell, over the cells
inside the target field of view, weighted 1/n and summed over scales. Residual clipping then drops
the lowest ``clip_fraction`` of the per-point losses (per batch, or per group such as a domain).
See docs/model.md for the formulas and the coordinate conventions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from endomix.errors import InputError
from matcher.model import is_channels_last, sample_descriptors


@dataclass(frozen=True)
class LossConfig:
    """RMSR settings. ``scale_weights`` None means 1/n for each scale n (the paper)."""

    sigma: float = 20.0
    scales: tuple[int, ...] = (1, 2, 4, 8)
    scale_weights: tuple[float, ...] | None = None
    clip_fraction: float = 0.2

    def validate(self) -> None:
        """Raise InputError for out-of-range settings."""
        if not 0.0 <= self.clip_fraction < 1.0:
            raise InputError(f"clip_fraction must be in [0, 1), got {self.clip_fraction}")
        if self.sigma <= 0:
            raise InputError(f"sigma must be positive, got {self.sigma}")
        if self.scale_weights is not None and len(self.scale_weights) != len(self.scales):
            raise InputError("scale_weights needs one weight per scale")
        if not self.scales:
            raise InputError("scales must not be empty")
        if any(n < 1 for n in self.scales):
            raise InputError(f"scales must be >= 1, got {list(self.scales)}")
        if self.scale_weights is not None and (any(w < 0 for w in self.scale_weights) or not any(self.scale_weights)):
            raise InputError(f"scale_weights must be >= 0 and not all 0, got {list(self.scale_weights)}")

    def __post_init__(self) -> None:
        self.validate()

    def weights(self) -> dict[int, float]:
        """Scale -> weight."""
        ws = self.scale_weights or tuple(1.0 / n for n in self.scales)
        return dict(zip(self.scales, ws, strict=True))


@dataclass
class LossOutput:
    """Result of :func:`rmsr_loss`.

    loss: scalar, mean of the kept per-point losses (0, still attached to the graph, if none are kept).
    per_point: (B, K) weighted multi-scale loss per point (0 where not valid), differentiable.
    per_sample: (B,) mean over each sample's kept points (0 for a sample with none).
    valid: (B, K) points that entered the loss (labelled, inside both images and the masks).
    kept: (B, K) valid points that survived residual clipping.
    per_scale: scale -> mean unweighted cross-entropy over kept points (detached, for logging).
    per_group: (G,) mean over each group's kept points when ``groups`` was given, else None.
    """

    loss: Tensor
    per_point: Tensor
    per_sample: Tensor
    valid: Tensor
    kept: Tensor
    per_scale: dict[int, Tensor] = field(default_factory=dict)
    per_group: Tensor | None = None


def mask_at_scale(mask: Tensor, n: int) -> Tensor:
    """(B, H, W) bool full-resolution mask -> (B, ceil(H/n), ceil(W/n)): a cell is valid if any of
    its n x n pixels is. So the cell holding a valid pixel is always valid (see :func:`cell_index`)."""
    if n == 1:
        return mask
    return F.max_pool2d(mask[:, None].float(), kernel_size=n, stride=n, ceil_mode=True)[:, 0] > 0.5


def cell_index(xy: Tensor, n: int, hn: int, wn: int) -> tuple[Tensor, Tensor]:
    """Integer (col, row) of the 1/n cell holding full-resolution point ``xy`` (..., 2).

    The cell nearest to the scaled point ``(x + 0.5) / n - 0.5`` is ``floor((x + 0.5) / n)``: the cell
    that contains the full-resolution pixel ``round(x)`` (the authors use ``floor(x / n)``, which is
    off by one cell for x in [n*c - 0.5, n*c))."""
    col = torch.floor((xy[..., 0] + 0.5) / n).long().clamp_(0, wn - 1)
    row = torch.floor((xy[..., 1] + 0.5) / n).long().clamp_(0, hn - 1)
    return col, row


def _inside(xy: Tensor, h: int, w: int) -> Tensor:
    x, y = xy[..., 0], xy[..., 1]
    return (x >= -0.5) & (x < w - 0.5) & (y >= -0.5) & (y < h - 0.5) & torch.isfinite(x) & torch.isfinite(y)


def _at_pixel(mask: Tensor, xy: Tensor) -> Tensor:
    """Mask value at the pixel holding each point (points assumed inside)."""
    h, w = mask.shape[-2:]
    # floor(x + 0.5), not torch.round (half to even): the same pixel cell_index picks at n = 1.
    col = torch.floor(xy[..., 0] + 0.5).long().clamp(0, w - 1)
    row = torch.floor(xy[..., 1] + 0.5).long().clamp(0, h - 1)
    b = torch.arange(mask.shape[0], device=mask.device)[:, None]
    return mask[b, row, col]


def clipped_count(n_valid: int, fraction: float) -> int:
    """How many of a group's ``n_valid`` points residual clipping drops: ``floor(fraction * n_valid)``."""
    return int(fraction * n_valid)


def clip_lowest(per_point: Tensor, valid: Tensor, fraction: float, groups: Tensor | None) -> Tensor:
    """Kept mask: within each group, drop the :func:`clipped_count` lowest valid losses."""
    kept = valid.clone()
    if fraction <= 0:
        return kept
    flat_loss = per_point.detach().flatten()
    flat_valid = valid.flatten()
    if groups is None:
        gids = torch.zeros_like(flat_valid, dtype=torch.long)
    else:
        gids = groups.long()[:, None].expand_as(valid).flatten()
    flat_kept = kept.flatten()
    for g in torch.unique(gids[flat_valid]).tolist():
        idx = torch.nonzero(flat_valid & (gids == g)).flatten()
        n_drop = clipped_count(idx.numel(), fraction)
        if n_drop:
            # topk of the negated losses = the n_drop smallest; exactly n_drop even with ties.
            low = torch.topk(-flat_loss[idx], n_drop).indices
            flat_kept[idx[low]] = False
    return flat_kept.view_as(valid)


def usable_points(
    pts_s: Tensor,
    pts_t: Tensor,
    image_hw: tuple[int, int],
    valid: Tensor | None = None,
    mask_s: Tensor | None = None,
    mask_t: Tensor | None = None,
) -> Tensor:
    """(B, K) bool: the labelled points that enter the loss (both ends inside the image and its field of
    view); what :func:`rmsr_loss` reports as ``valid``. Needs no descriptors."""
    h, w = image_hw
    b, k = pts_s.shape[:2]
    pts_s, pts_t = pts_s.float(), pts_t.float()
    ok = torch.ones(b, k, dtype=torch.bool, device=pts_s.device) if valid is None else valid.bool().clone()
    ok &= _inside(pts_s, h, w) & _inside(pts_t, h, w)
    for m, pts, name in ((mask_t, pts_t, "mask_t"), (mask_s, pts_s, "mask_s")):
        if m is None:
            continue
        if m.shape != (b, h, w):
            raise ValueError(f"{name} must be (B, H, W) = {(b, h, w)}, got {tuple(m.shape)}")
        ok &= _at_pixel(m.bool(), torch.nan_to_num(pts))
    return ok


class _PoiChannelsLast(torch.autograd.Function):
    """``fs @ ft^T``, (B, K, C) x (B, P, C) -> (B, K, P), for a channels-last map ``ft`` flattened to
    (B, P, C) (contiguous). Its backward gives the map's gradient as (B, P, C), the map's own layout:
    autograd's backward of ``bmm`` returns it as (B, C, P), which the decoder's layers behind then
    convert (29-36 ms of copies in a 520 ms tiny step at 128 px). The three products are also the fast
    forms of these shapes (autograd's form of the map's gradient is 10x slower)."""

    @staticmethod
    def forward(ctx, fs: Tensor, ft: Tensor) -> Tensor:
        ctx.save_for_backward(fs, ft)
        return torch.bmm(fs, ft.transpose(1, 2))

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor) -> tuple[Tensor | None, Tensor | None]:
        fs, ft = ctx.saved_tensors
        g = g.contiguous()
        g_fs = torch.bmm(g, ft) if ctx.needs_input_grad[0] else None
        g_ft = torch.bmm(g.transpose(1, 2), fs) if ctx.needs_input_grad[1] else None
        return g_fs, g_ft


def _poi(fs: Tensor, ft: Tensor) -> Tensor:
    """The POI convolution: cosines of the (B, K, C) source descriptors with every cell of the
    (B, C, Hn, Wn) target map, (B, K, Hn*Wn), in the map's layout (see :class:`_PoiChannelsLast`)."""
    b, c = ft.shape[:2]
    if is_channels_last(ft):
        return _PoiChannelsLast.apply(fs, ft.permute(0, 2, 3, 1).reshape(b, -1, c))
    return torch.bmm(fs, ft.flatten(2))


def rmsr_loss(
    desc_s: dict[int, Tensor],
    desc_t: dict[int, Tensor],
    pts_s: Tensor,
    pts_t: Tensor,
    valid: Tensor | None = None,
    mask_t: Tensor | None = None,
    mask_s: Tensor | None = None,
    cfg: LossConfig | None = None,
    groups: Tensor | None = None,
    n_groups: int | None = None,
    kept: Tensor | None = None,
) -> LossOutput:
    """Robust multi-scale response loss for a batch of pairs.

    desc_s, desc_t: {n: (B, C, H/n, W/n)} L2-normalised maps (the model's outputs). A source entry
      may instead be (B, K, C): the descriptors already sampled at ``pts_s`` as
      :func:`sample_descriptors` samples a map (the model's ``pts_s`` path, for n = 1; only the values
      at usable points matter, those elsewhere must be finite).
    pts_s, pts_t: (B, K, 2) (x, y) float pixels of the full-resolution input, integer centres.
    valid: (B, K) bool, False for padding (pairs with fewer than K labels); None = all labelled.
    mask_t, mask_s: (B, H, W) bool fields of view, or None. Target cells outside ``mask_t`` are left
      out of the softmax; points whose source/target pixel is outside the image or mask are dropped.
    groups: (B,) integer group (e.g. domain) per sample: clipping then acts within each group and
      ``per_group`` holds each group's mean (``n_groups`` entries, default max+1).
    kept: (B, K) bool, the points to keep decided elsewhere (over a whole batch that is fed in
      micro-batches, ``matcher.train.step``): replaces residual clipping; only valid points are kept.

    Per point: ``sum_n w_n * (logsumexp_{P in FOV_n} sigma <f_s, f_t(P)> - sigma <f_s, f_t(P_t,n)>)``.
    Computed in float32 even under autocast. Memory: one (B, K, H*W) logit tensor per scale.
    """
    cfg = cfg or LossConfig()
    weights = cfg.weights()
    missing = [n for n in cfg.scales if n not in desc_s or n not in desc_t]
    if missing:
        raise ValueError(f"descriptor maps missing for scales {missing}")
    b, k = pts_s.shape[:2]
    if pts_s.shape != (b, k, 2) or pts_t.shape != (b, k, 2):
        raise ValueError(
            f"pts_s and pts_t must both be (B, K, 2), got {tuple(pts_s.shape)}, {tuple(pts_t.shape)}"
        )
    n0 = min(cfg.scales)
    h, w = desc_t[n0].shape[-2] * n0, desc_t[n0].shape[-1] * n0
    device = pts_s.device

    with torch.autocast(device_type=device.type, enabled=False):
        pts_s = pts_s.float()
        pts_t = pts_t.float()
        ok = usable_points(pts_s, pts_t, (h, w), valid, mask_s, mask_t)
        safe_s = torch.where(ok[..., None], pts_s, torch.zeros_like(pts_s))
        safe_t = torch.where(ok[..., None], pts_t, torch.zeros_like(pts_t))

        per_point = torch.zeros(b, k, device=device)
        per_scale_ce: dict[int, Tensor] = {}
        for n in cfg.scales:
            ft = desc_t[n].float()
            hn, wn = ft.shape[-2:]
            if (hn * n, wn * n) != (h, w):
                raise ValueError(f"scale {n} map is {hn}x{wn}, expected {h // n}x{w // n}")
            if desc_s[n].dim() == 3:  # sampled at pts_s by the model: equal to sampling its map at safe_s
                if desc_s[n].shape[:2] != (b, k):
                    raise ValueError(f"scale {n} source descriptors are {tuple(desc_s[n].shape)}, expected (B, K, C)")
                fs = desc_s[n].float()
            else:
                fs = sample_descriptors(desc_s[n].float(), safe_s, n)  # (B, K, C)
            logits = cfg.sigma * _poi(fs, ft)  # (B, K, Hn*Wn): the POI convolution
            col, row = cell_index(safe_t, n, hn, wn)
            true_logit = logits.gather(2, (row * wn + col)[..., None])[..., 0]
            if mask_t is not None:
                cells = mask_at_scale(mask_t.bool(), n).flatten(1)  # (B, Hn*Wn)
                # Invalid points see every cell so their (unused) logsumexp stays finite: no NaN grads.
                allowed = cells[:, None, :] | ~ok[..., None]
                logits = logits.masked_fill(~allowed, float("-inf"))
            ce = torch.logsumexp(logits, dim=2) - true_logit
            ce = torch.where(ok, ce, torch.zeros_like(ce))
            per_scale_ce[n] = ce
            per_point = per_point + weights[n] * ce

        if kept is None:
            kept = clip_lowest(per_point, ok, cfg.clip_fraction, groups)
        else:
            if kept.shape != (b, k):
                raise ValueError(f"kept must be (B, K) = {(b, k)}, got {tuple(kept.shape)}")
            kept = kept.bool() & ok
        keptf = kept.float()
        n_kept = keptf.sum()
        # per_point comes from the maps even where it is 0, so an empty batch still gives a graph.
        loss = (per_point * keptf).sum() / n_kept.clamp(min=1.0)
        per_sample = (per_point * keptf).sum(1) / keptf.sum(1).clamp(min=1.0)
        per_scale = {
            n: ((ce * keptf).sum() / n_kept.clamp(min=1.0)).detach() for n, ce in per_scale_ce.items()
        }
        per_group = None
        if groups is not None:
            g = groups.long().to(device)
            ng = int(n_groups if n_groups is not None else (int(g.max()) + 1 if g.numel() else 0))
            num = torch.zeros(ng, device=device).index_add(0, g, (per_point * keptf).sum(1))
            den = torch.zeros(ng, device=device).index_add(0, g, keptf.sum(1))
            per_group = num / den.clamp(min=1.0)
    return LossOutput(
        loss=loss,
        per_point=per_point,
        per_sample=per_sample,
        valid=ok,
        kept=kept,
        per_scale=per_scale,
        per_group=per_group,
    )
