"""Training data for EndoMatcher: pairs from shards, resized, augmented, with K correspondences each.

:class:`PairDataset` wraps a :class:`~endomix.shards.ShardDataset` (any label type: synthetic, sfm,
depth) and turns one pair into fixed-size tensors: both frames resized to ``size x size``, their
field-of-view masks (nearest), and ``K`` correspondences sampled among those inside both images and
both masks after resizing and augmentation (:mod:`matcher.train.augment`). A pair with fewer than
``K`` usable correspondences is padded and carries a per-point ``valid`` mask, so it never shrinks
the rest of the batch. :func:`split_by_source` splits pairs into training and validation by source
sequence.

Randomness: item ``index`` drawn for the ``draw``-th time in epoch ``e`` of a run with seed ``S``
uses ``default_rng(SeedSequence([S, e, index, draw]))``. Nothing touches a global generator, so an
item is the same in any worker, on any rank and after a resume.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from endomix.errors import InputError
from endomix.geometry import scale_points
from endomix.shards import ShardDataset
from endomix.shards.clips import read_clip_meta
from endomix.shards.reader import open_shard
from matcher.train.augment import (
    AugmentConfig,
    apply_elastic,
    apply_warp,
    photometric,
    random_similarity,
    resize_pair_arrays,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DataConfig:
    """How pairs become training tensors. ``size`` = 0 means the model's input size."""

    size: int = 0
    corr_per_pair: int = 10
    val_corr_per_pair: int = 50  # more points per validation pair: a steadier PCK; 0 = corr_per_pair
    workers: int = 0
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    # per-label quality gates (SfM labels that store corr_quality, docs/format.md; 0 = off; labels
    # without quality, e.g. synthetic or depth, are exact and always kept)
    min_track_length: int = 0
    min_tri_angle_deg: float = 0.0
    max_point_error_px: float = 0.0

    def validate(self) -> None:
        if self.size < 0 or (self.size and self.size < 16):
            raise InputError(f"config key 'data.size' must be 0 (model size) or >= 16, got {self.size}")
        if self.corr_per_pair < 1 or self.val_corr_per_pair < 0:
            raise InputError(
                "config keys 'data.corr_per_pair' >= 1 and 'data.val_corr_per_pair' >= 0 are needed"
            )
        if self.workers < 0:
            raise InputError("config key 'data.workers' must be >= 0")
        if self.min_track_length < 0 or self.min_tri_angle_deg < 0 or self.max_point_error_px < 0:
            raise InputError("config keys 'data.min_track_length', 'data.min_tri_angle_deg' and "
                             "'data.max_point_error_px' must be >= 0 (0 = off)")


def quality_keep(quality: dict[str, np.ndarray] | None, n: int, cfg: DataConfig | None) -> np.ndarray:
    """(n,) bool: the labels of a pair that pass ``cfg``'s quality gates (all without quality or gates)."""
    keep = np.ones(n, bool)
    if quality is None or cfg is None:
        return keep
    if cfg.min_track_length:
        keep &= quality["track_length"] >= cfg.min_track_length
    if cfg.min_tri_angle_deg:
        keep &= quality["tri_angle_deg"] >= cfg.min_tri_angle_deg
    if cfg.max_point_error_px:
        keep &= quality["point_error_px"] <= cfg.max_point_error_px
    return keep


def item_rng(seed: int, epoch: int, index: int, draw: int = 0) -> np.random.Generator:
    """The generator of one item: a pure function of (seed, epoch, pair index, draw)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch), int(index), int(draw)]))


# --------------------------------------------------------------------------------------------------
# The dataset


def clip_sources(shards: ShardDataset) -> list[str]:
    """The source sequence of every clip of ``shards`` (its ``source`` attribute, else provenance).

    Clips from one video or one image sequence share a source; the validation split is made over
    sources so that no sequence feeds both training and validation.
    """
    out: list[str] = []
    by_shard: dict[int, Any] = {}
    try:
        for ref in shards.clips:
            f = by_shard.get(ref.shard)
            if f is None:
                f = by_shard[ref.shard] = open_shard(shards.shard_paths[ref.shard])
            meta = read_clip_meta(f, ref.name)
            prov = meta.provenance
            src = meta.source or str(prov.get("source") or prov.get("video") or prov.get("sequence") or "")
            out.append(src or f"{shards.shard_paths[ref.shard]}:{ref.name}")
    finally:
        for f in by_shard.values():
            f.close()
    return out


def _stable_unit(key: str, seed: int) -> float:
    """A platform-independent pseudo-random number in [0, 1) for a string key."""
    return zlib.crc32(f"{seed}:{key}".encode()) / 2**32


def split_by_source(
    shards: ShardDataset, val_fraction: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Split pair indices into train and validation by source sequence, per domain.

    In each domain, the sources are ordered by a seeded hash and the first ``round(f * n)`` (at
    least one when the domain has two or more sources) go to validation. A domain with a single
    source is split in time instead when it has at least three clips: its last ``round(f * n)``
    clips (at least one) validate, and the clip just before them is left out of both, so no two
    neighbouring clips straddle the split. With fewer clips it gets no validation pairs, and
    ``summary["no_val_reason"]`` says why. Returns (train, val, summary).
    """
    n_pairs = len(shards)
    if val_fraction <= 0 or n_pairs == 0:
        return np.arange(n_pairs), np.zeros(0, np.int64), {"val_sources": {}}
    sources = clip_sources(shards)
    by_domain: dict[str, set[str]] = {}
    for ref, src in zip(shards.clips, sources, strict=False):
        by_domain.setdefault(ref.domain, set()).add(src)
    val_keys: set[tuple[str, str]] = set()
    summary: dict[str, Any] = {"val_sources": {}, "no_val": [], "no_val_reason": {}, "temporal": {}}
    clip_is_val = np.zeros(len(shards.clips), bool)
    clip_left_out = np.zeros(len(shards.clips), bool)
    for dom, srcs in sorted(by_domain.items()):
        if len(srcs) < 2:
            clips = [ci for ci, ref in enumerate(shards.clips) if ref.domain == dom]  # build (time) order
            if len(clips) < 3:
                why = (f"domain {dom} has one source sequence in {len(clips)} clip(s): too few to split without "
                       "a leak; pass --val DATASET to validate on other data")
                summary["no_val"].append(dom)
                summary["no_val_reason"][dom] = why
                log.warning("no validation pairs: %s", why)
                continue
            n_val = min(len(clips) - 2, max(1, int(round(val_fraction * len(clips)))))
            clip_is_val[clips[-n_val:]] = True
            clip_left_out[clips[-n_val - 1]] = True
            summary["temporal"][dom] = {"val_clips": n_val, "left_out_clips": 1, "clips": len(clips)}
            log.info("domain %s has one source sequence: validating on its last %d of %d clips, the clip "
                     "before them left out (a split in time)", dom, n_val, len(clips))
            continue
        n_val = min(len(srcs) - 1, max(1, int(round(val_fraction * len(srcs)))))
        ordered = sorted(srcs, key=lambda s: (_stable_unit(f"{dom}|{s}", seed), s))
        chosen = ordered[:n_val]
        summary["val_sources"][dom] = chosen
        val_keys.update((dom, s) for s in chosen)
    clip_is_val |= np.array(
        [(ref.domain, src) in val_keys for ref, src in zip(shards.clips, sources, strict=False)], bool
    )
    pair_val = clip_is_val[shards.pair_clip]
    pair_out = clip_left_out[shards.pair_clip]
    return np.flatnonzero(~pair_val & ~pair_out), np.flatnonzero(pair_val), summary


class PairDataset(Dataset):
    """Training tensors from the pairs ``indices`` of ``shards`` (all of them by default).

    ``__getitem__`` takes a position in ``indices`` or a ``(position, draw)`` tuple (the balanced
    sampler's keys) and returns a dict: ``image_s``, ``image_t`` (3,S,S) float32 in [0, 1];
    ``mask_s``, ``mask_t`` (S,S) bool; ``pts_s``, ``pts_t`` (K,2) float32 pixels at the model
    resolution; ``valid`` (K,) bool; ``domain`` (int index into ``domain_names``); ``domain_name``;
    ``index`` (the pair index in ``shards``). ``label_filter`` (a :class:`DataConfig`) drops SfM
    labels that fail its quality gates (``min_track_length``, ``min_tri_angle_deg``,
    ``max_point_error_px``) before any are sampled.
    """

    def __init__(
        self,
        shards: ShardDataset,
        size: int,
        corr_per_pair: int = 10,
        augment: AugmentConfig | None = None,
        seed: int = 0,
        indices: Sequence[int] | None = None,
        domain_names: Sequence[str] | None = None,
        label_filter: DataConfig | None = None,
    ):
        self.shards = shards
        self.label_filter = label_filter
        self.size = int(size)
        self.k = int(corr_per_pair)
        self.augment = augment
        self.seed = int(seed)
        self.indices = np.arange(len(shards)) if indices is None else np.asarray(indices, dtype=np.int64)
        self.domain_names = list(domain_names) if domain_names is not None else shards.domains
        lookup = {d: i for i, d in enumerate(self.domain_names)}
        pair_dom = shards.pair_domains()
        missing = sorted({str(pair_dom[i]) for i in self.indices} - set(lookup))
        if missing:
            raise InputError(f"pairs of domain(s) {missing} are not in the domain list {self.domain_names}")
        self.domain_index = np.array([lookup[pair_dom[i]] for i in self.indices], dtype=np.int64)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose draws the next items use (call before creating the loader iterator)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        pos, draw = (int(key[0]), int(key[1])) if isinstance(key, (tuple, list)) else (int(key), 0)
        index = int(self.indices[pos])
        rng = item_rng(self.seed, self.epoch, index, draw)
        sample = self.shards[index]
        return self.make_item(sample, rng, index, int(self.domain_index[pos]))

    def make_item(self, sample: Any, rng: np.random.Generator, index: int, domain: int) -> dict[str, Any]:
        """Resize, augment and sample correspondences of one :class:`PairSample`."""
        s = self.size
        # A child stream for the warp: spawning does not advance ``rng``, so the other draws are the
        # same with and without it.
        warp_rng = rng.spawn(1)[0]
        img_s, mask_s, sxs, sys_ = resize_pair_arrays(sample.image_s, sample.mask_s, s)
        img_t, mask_t, sxt, syt = resize_pair_arrays(sample.image_t, sample.mask_t, s)
        corr = np.asarray(sample.corr, dtype=np.float64).reshape(-1, 4)
        corr = corr[quality_keep(getattr(sample, "quality", None), len(corr), self.label_filter)]
        ps = scale_points(corr[:, :2], sxs, sys_)
        pt = scale_points(corr[:, 2:], sxt, syt)
        aug = self.augment
        if aug is not None and aug.p_warp > 0 and warp_rng.uniform() < aug.p_warp:
            H = random_similarity(warp_rng, s, aug.warp_rotation_deg, aug.warp_scale, aug.warp_shift)
            img_t, mask_t, pt = apply_warp(img_t, mask_t, pt, H)
        keep = _inside(ps, mask_s) & _inside(pt, mask_t)
        ps, pt = ps[keep], pt[keep]
        # A few times K candidates are enough: they cover what elastic or mask checks may drop.
        order = rng.permutation(len(ps))[: 8 * self.k]
        ps, pt = ps[order], pt[order]
        u_el = rng.uniform()
        el_rng = np.random.default_rng(rng.integers(0, 2**63))
        if aug is not None and u_el < aug.p_elastic and aug.elastic_alpha > 0:
            img_t, mask_t, pt, ok = apply_elastic(
                img_t, mask_t, pt, el_rng, aug.elastic_alpha, aug.elastic_cells
            )
            ok &= _inside(pt, mask_t)
            ps, pt = ps[ok], pt[ok]
        fs = img_s.astype(np.float32) / 255.0
        ft = img_t.astype(np.float32) / 255.0
        if aug is not None:
            fs = photometric(fs, np.random.default_rng(rng.integers(0, 2**63)), aug)
            ft = photometric(ft, np.random.default_rng(rng.integers(0, 2**63)), aug)
        n = min(self.k, len(ps))
        pts_s = np.zeros((self.k, 2), np.float32)
        pts_t = np.zeros((self.k, 2), np.float32)
        valid = np.zeros(self.k, bool)
        pts_s[:n], pts_t[:n], valid[:n] = ps[:n], pt[:n], True
        return {
            "image_s": torch.from_numpy(np.ascontiguousarray(fs.transpose(2, 0, 1))),
            "image_t": torch.from_numpy(np.ascontiguousarray(ft.transpose(2, 0, 1))),
            "mask_s": torch.from_numpy(mask_s),
            "mask_t": torch.from_numpy(mask_t),
            "pts_s": torch.from_numpy(pts_s),
            "pts_t": torch.from_numpy(pts_t),
            "valid": torch.from_numpy(valid),
            "domain": domain,
            "domain_name": self.domain_names[domain],
            "index": index,
        }


def _inside(xy: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Points within [0, W-1] x [0, H-1] whose nearest pixel is inside the mask."""
    h, w = mask.shape
    if len(xy) == 0:
        return np.zeros(0, bool)
    x, y = xy[:, 0], xy[:, 1]
    ok = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1) & np.isfinite(x) & np.isfinite(y)
    xi = np.clip(np.floor(x + 0.5), 0, w - 1).astype(np.int64)
    yi = np.clip(np.floor(y + 0.5), 0, h - 1).astype(np.int64)
    ok &= mask[yi, xi]
    return ok
