"""Heatmap search in torch, chunked: dense or coarse-to-fine argmax, cycle check, descriptor matching."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from matcher.inference.config import MatchConfig


def _mask_bias(mask: Tensor) -> Tensor:
    """0 inside, -inf outside: added to a flattened heatmap so the argmax stays in the FOV."""
    return torch.zeros(mask.shape, dtype=torch.float32, device=mask.device).masked_fill_(~mask, float("-inf"))


def _coarse_mask(mask: Tensor, hn: int, wn: int) -> Tensor:
    """A coarse cell is valid where any of its full-resolution pixels is."""
    m = mask[None, None].float()
    return F.adaptive_max_pool2d(m, (hn, wn))[0, 0] > 0


def dense_argmax(query: Tensor, target: Tensor, mask: Tensor, chunk: int, stats: dict[str, Any]
                 ) -> tuple[Tensor, Tensor]:
    """For each query descriptor, the best target pixel over the whole map.

    ``query`` (K, C); ``target`` (C, H, W); ``mask`` (H, W) bool. Returns the flat index (K,) and
    the best score (K,). One ``(chunk, H*W)`` block at a time; ``stats["max_block_elems"]`` records
    the largest block, so tests can check the bound.
    """
    c, h, w = target.shape
    flat = target.reshape(c, h * w)
    bias = _mask_bias(mask.reshape(-1))[None]
    idx = torch.empty(len(query), dtype=torch.long, device=target.device)
    best = torch.empty(len(query), dtype=torch.float32, device=target.device)
    for i in range(0, len(query), chunk):
        # (k, H*W): the response heatmaps of this chunk, -inf outside the FOV, in one pass.
        heat = torch.addmm(bias, query[i:i + chunk], flat)
        stats["max_block_elems"] = max(stats.get("max_block_elems", 0), heat.numel())
        best[i:i + chunk], idx[i:i + chunk] = heat.max(dim=1)
        del heat
    return idx, best


def window_argmax(query: Tensor, target: Tensor, mask: Tensor, centres: Tensor, radius: int, chunk: int,
                  stats: dict[str, Any]) -> tuple[Tensor, Tensor]:
    """For each query, the best target pixel in a (2r+1)^2 window around its integer centre.

    ``centres`` (K, 2) long (x, y). Window pixels outside the image are clamped to the border and
    pixels outside ``mask`` excluded. Returns flat indices (K,) and scores (K,).
    """
    c, h, w = target.shape
    rows = target.reshape(c, h * w).T.contiguous()  # (H*W, C): gathering whole rows is cache-friendly
    bias = _mask_bias(mask.reshape(-1))
    off = torch.arange(-radius, radius + 1, device=target.device)
    oy, ox = torch.meshgrid(off, off, indexing="ij")
    ox, oy = ox.reshape(-1), oy.reshape(-1)
    idx = torch.empty(len(query), dtype=torch.long, device=target.device)
    best = torch.empty(len(query), dtype=torch.float32, device=target.device)
    for i in range(0, len(query), chunk):
        cen = centres[i:i + chunk]
        xs = (cen[:, :1] + ox).clamp_(0, w - 1)
        ys = (cen[:, 1:] + oy).clamp_(0, h - 1)
        lin = ys * w + xs  # (k, n_win)
        cand = rows.index_select(0, lin.reshape(-1)).view(*lin.shape, c)  # (k, n_win, C)
        heat = torch.bmm(cand, query[i:i + chunk, :, None])[:, :, 0] + bias[lin]
        stats["max_block_elems"] = max(stats.get("max_block_elems", 0), cand.numel())
        s, j = heat.max(dim=1)
        best[i:i + chunk] = s
        idx[i:i + chunk] = lin.gather(1, j[:, None])[:, 0]
    return idx, best


def search(query: Tensor, query_coarse: Tensor | None, desc_t: dict[int, Tensor], mask_t: Tensor,
           cfg: MatchConfig, stats: dict[str, Any]) -> tuple[Tensor, Tensor]:
    """Best target pixel (K, 2) long (x, y) and score (K,) for full-resolution query descriptors.

    ``desc_t`` holds (C, H/n, W/n) maps. Dense: argmax over the full-resolution map. Coarse-to-fine:
    argmax of ``query_coarse`` (K, C) on the 1/``coarse_scale`` map, then the argmax of ``query``
    in a window around that cell at full resolution.
    """
    t1 = desc_t[1]
    h, w = t1.shape[-2:]
    if cfg.mode == "dense":
        idx, score = dense_argmax(query, t1, mask_t, cfg.chunk, stats)
    else:
        n = cfg.coarse_scale
        tn = desc_t[n]
        hn, wn = tn.shape[-2:]
        cidx, _ = dense_argmax(query_coarse, tn, _coarse_mask(mask_t, hn, wn), cfg.chunk, stats)
        cx, cy = (cidx % wn).double(), (cidx // wn).double()
        # The coarse cell's centre at full resolution: x -> (x + 0.5) * (W / Wn) - 0.5.
        fx = ((cx + 0.5) * (w / wn) - 0.5).round().long().clamp_(0, w - 1)
        fy = ((cy + 0.5) * (h / hn) - 0.5).round().long().clamp_(0, h - 1)
        idx, score = window_argmax(query, t1, mask_t, torch.stack([fx, fy], 1), cfg.window, cfg.chunk, stats)
    return torch.stack([idx % w, idx // w], dim=1), score


def _queries(desc: dict[int, Tensor], xy: Tensor, cfg: MatchConfig) -> tuple[Tensor, Tensor | None]:
    """Descriptors at pixels xy (K, 2): full resolution (K, C), and at the coarse scale when needed.

    Integer (long) pixels index the full-resolution map directly; float ones are sampled bilinearly.
    """
    from matcher.model import sample_descriptors

    if xy.dtype == torch.long:
        q = desc[1][:, xy[:, 1], xy[:, 0]].T.contiguous()
    else:
        q = sample_descriptors(desc[1][None], xy[None], 1)[0].contiguous()
    qn = None
    if cfg.mode == "coarse-to-fine":
        n = cfg.coarse_scale
        qn = sample_descriptors(desc[n][None], xy[None].float(), n)[0].contiguous()
    return q, qn


def match_descriptors(desc0: dict[int, Tensor], desc1: dict[int, Tensor], kp0: np.ndarray, mask0: np.ndarray,
                      mask1: np.ndarray, cfg: MatchConfig, stats: dict[str, Any] | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cycle-consistent matches between two descriptor pyramids ({n: (C, H/n, W/n)}), model pixels.

    For each keypoint (integer pixel) of image 0: its best pixel in image 1; then that pixel's best
    pixel back in image 0; kept if it lies within ``cfg.cross_check`` px of the keypoint. Returns
    (xy0 (M,2), xy1 (M,2), scores (M,)), float32.
    """
    stats = {} if stats is None else stats
    dev = desc0[1].device
    if len(kp0) == 0:
        z = np.zeros((0, 2), np.float32)
        return z, z.copy(), np.zeros(0, np.float32)
    m0 = torch.from_numpy(np.ascontiguousarray(mask0)).to(dev)
    m1 = torch.from_numpy(np.ascontiguousarray(mask1)).to(dev)
    src = torch.from_numpy(np.rint(kp0).astype(np.int64)).to(dev)
    fwd, score = search(*_queries(desc0, src, cfg), desc1, m1, cfg, stats)
    if cfg.cross_check is None:
        keep = torch.ones(len(src), dtype=torch.bool, device=dev)
    else:
        # Back-match each distinct target pixel once (many keypoints often land on one pixel).
        uniq, inv = torch.unique(fwd, dim=0, return_inverse=True)
        back, _ = search(*_queries(desc1, uniq, cfg), desc0, m0, cfg, stats)
        d = (back[inv] - src).double().norm(dim=1)
        keep = d <= cfg.cross_check
    keep &= torch.isfinite(score)
    stats["n_keypoints"] = int(len(src))
    stats["n_cycle"] = int(keep.sum())
    return (src[keep].cpu().numpy().astype(np.float32), fwd[keep].cpu().numpy().astype(np.float32),
            score[keep].cpu().numpy().astype(np.float32))


def predict_points(desc0: dict[int, Tensor], desc1: dict[int, Tensor], xy0: np.ndarray, mask1: np.ndarray,
                   cfg: MatchConfig) -> np.ndarray:
    """Predicted target pixel (N, 2) float32 for arbitrary (sub-pixel) source points, model pixels.

    The source descriptor is sampled bilinearly; the target is the argmax of its heatmap inside
    ``mask1`` (dense or coarse-to-fine as ``cfg.mode``); no cycle check. Used for PCK.
    """
    if len(xy0) == 0:
        return np.zeros((0, 2), np.float32)
    dev = desc0[1].device
    pts = torch.from_numpy(np.asarray(xy0, np.float32)).to(dev)
    m1 = torch.from_numpy(np.ascontiguousarray(mask1)).to(dev)
    xy, _ = search(*_queries(desc0, pts, cfg), desc1, m1, cfg, {})
    return xy.cpu().numpy().astype(np.float32)
