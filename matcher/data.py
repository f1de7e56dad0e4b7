"""Training data for EndoMatcher: pairs from shards, resized, augmented, with K correspondences each.

:class:`PairDataset` wraps a :class:`~endomix.shards.ShardDataset` (any label type: synthetic, sfm,
depth) and turns one pair into fixed-size tensors: both frames resized to ``size x size``, their
field-of-view masks (nearest), and ``K`` correspondences sampled among those inside both images and
both masks after resizing and augmentation. A pair with fewer than ``K`` usable correspondences is
padded and carries a per-point ``valid`` mask, so it never shrinks the rest of the batch.

Randomness: item ``index`` drawn for the ``draw``-th time in epoch ``e`` of a run with seed ``S``
uses ``default_rng(SeedSequence([S, e, index, draw]))``. Nothing touches a global generator, so an
item is the same in any worker, on any rank and after a resume.

Augmentations (each with its own probability, see :class:`AugmentConfig`): brightness and contrast
jitter, linear motion blur and Gaussian noise on each image independently; elastic deformation of
the target image, with the target points moved by the same field (exactly, see
:func:`elastic_field` and :func:`invert_backward_map`).

:class:`DomainBalancedBatchSampler` draws, for every slot of a batch, a domain (uniformly or with
configured weights) and then the next pair of that domain from a per-epoch shuffle. Every rank of a
distributed run generates the same global batches and keeps its own slice of each.
"""

from __future__ import annotations

import json
import logging
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from endomix.errors import InputError
from endomix.geometry import bilinear_sample, project_h, scale_points
from endomix.shards import ShardDataset
from endomix.shards.reader import open_shard

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation probabilities and strengths (the paper's: brightness +-20%, contrast +-30%)."""

    p_brightness: float = 0.5
    brightness: float = 0.2
    p_contrast: float = 0.5
    contrast: float = 0.3
    p_motion_blur: float = 0.2
    motion_blur_max: int = 9  # longest blur kernel, pixels at the model resolution
    p_noise: float = 0.2
    noise_std: float = 0.03  # largest noise standard deviation, image in [0, 1]
    p_elastic: float = 0.3
    elastic_alpha: float = 6.0  # largest displacement, pixels at the model resolution
    elastic_cells: int = 4  # control-grid cells per side: fewer = smoother
    # A random similarity warp of the target image (labels moved exactly). Off by default (the
    # paper has none); it removes the "nothing moved" shortcut of video pairs (docs/training.md).
    p_warp: float = 0.0
    warp_rotation_deg: float = 0.0  # rotation U(-r, r) about the image centre (0: rotation cost steps)
    warp_scale: float = 1.25  # scale log-uniform in [1/s, s]
    warp_shift: float = 0.15  # translation U(-f, f) * size in x and y

    def validate(self) -> None:
        for name in ("p_brightness", "p_contrast", "p_motion_blur", "p_noise", "p_elastic", "p_warp"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise InputError(f"config key 'data.augment.{name}' must be in [0, 1], got {v}")
        for name in ("brightness", "contrast", "noise_std"):
            if getattr(self, name) < 0:
                raise InputError(f"config key 'data.augment.{name}' must be >= 0, got {getattr(self, name)}")
        if self.motion_blur_max < 3:
            raise InputError("config key 'data.augment.motion_blur_max' must be at least 3")
        if self.elastic_cells < 1 or self.elastic_alpha < 0:
            raise InputError(
                "config keys 'data.augment.elastic_cells' >= 1 and 'elastic_alpha' >= 0 are needed"
            )
        if not (0 <= self.warp_rotation_deg <= 180 and self.warp_scale >= 1 and 0 <= self.warp_shift < 0.5):
            raise InputError("config keys 'data.augment.warp_rotation_deg' in [0, 180], 'warp_scale' >= 1 and "
                             "'warp_shift' in [0, 0.5) are needed")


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
# Geometry of the resize and the elastic warp


def resize_pair_arrays(
    image: np.ndarray, mask: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Resize an RGB frame (area/linear) and its mask (nearest) to ``size x size``; returns the scales."""
    h, w = image.shape[:2]
    sx, sy = size / w, size / h
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    img = cv2.resize(image, (size, size), interpolation=interp)
    m = cv2.resize(mask.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST).astype(bool)
    return img, m, sx, sy


def elastic_field(rng: np.random.Generator, height: int, width: int, alpha: float, cells: int) -> np.ndarray:
    """A smooth random displacement field U (H,W,2) float32 with |U| <= about ``alpha`` pixels.

    Control values on a ``(cells+1)^2`` grid, upsampled bicubically: the field's slope is about
    ``2 alpha cells / size``, far below 1, which is what makes :func:`invert_backward_map` converge.
    """
    ctrl = rng.uniform(-alpha, alpha, size=(cells + 1, cells + 1, 2)).astype(np.float32)
    return cv2.resize(ctrl, (width, height), interpolation=cv2.INTER_CUBIC)


def invert_backward_map(
    U: np.ndarray, points: np.ndarray, iters: int = 30, tol: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Where points of the old image land after remapping with the backward map ``B(y) = y + U(y)``.

    Solves ``y + U(y) = p`` by the fixed-point iteration ``y <- p - U(y)`` (a contraction because U
    is smooth); returns the new positions (N,2) and a mask of those whose residual
    ``|y + U(y) - p|`` is below ``tol`` pixels. Points that do not converge are to be dropped.
    """
    p = np.asarray(points, dtype=np.float64)
    Uf = U.astype(np.float64)
    y = p.copy()
    for _ in range(iters):
        y = p - bilinear_sample(Uf, y, outside="clamp")
    resid = np.linalg.norm(y + bilinear_sample(Uf, y, outside="clamp") - p, axis=1)
    h, w = U.shape[:2]
    inside = (y[:, 0] >= 0) & (y[:, 0] <= w - 1) & (y[:, 1] >= 0) & (y[:, 1] <= h - 1)
    return y, (resid < tol) & inside


def apply_elastic(
    image: np.ndarray,
    mask: np.ndarray,
    points: np.ndarray,
    rng: np.random.Generator,
    alpha: float,
    cells: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Warp an image, its mask and points on it by one random smooth field; returns (img, mask, pts, ok).

    The image is remapped exactly with the backward map (new pixel y reads old position y + U(y));
    the points are moved by inverting that map numerically, so ``B(new) = old`` to within 0.05 px.
    """
    h, w = image.shape[:2]
    U = elastic_field(rng, h, w, alpha, cells)
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_x, map_y = gx + U[..., 0], gy + U[..., 1]
    img = cv2.remap(
        image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    m = cv2.remap(
        mask.astype(np.uint8),
        map_x,
        map_y,
        interpolation=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    ).astype(bool)
    new_pts, ok = invert_backward_map(U, points)
    return img, m, new_pts, ok


def random_similarity(rng: np.random.Generator, size: int, rotation_deg: float, scale: float,
                      shift: float) -> np.ndarray:
    """A 3x3 similarity (old target pixel -> new pixel, integer centres) about the image centre.

    Rotation ``U(-r, r)`` degrees, scale log-uniform in ``[1/s, s]``, translation ``U(-f, f) * size``;
    all four numbers are drawn whatever the settings, so the stream does not depend on them.
    """
    u = rng.uniform(-1.0, 1.0, size=4)
    a = np.deg2rad(rotation_deg) * u[0]
    k = float(np.exp(np.log(scale) * u[1]))
    c = (size - 1) / 2.0
    t = shift * size * u[2:]
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * k
    H = np.eye(3)
    H[:2, :2] = R
    H[:2, 2] = c + t - R @ np.array([c, c])
    return H


def apply_warp(
    image: np.ndarray, mask: np.ndarray, points: np.ndarray, H: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp an image (linear), its mask (nearest) and points on it by the homography ``H`` (old -> new).

    OpenCV's ``warpPerspective`` puts pixel centres at integers, as we do, so ``new(H p) = old(p)``;
    pixels that come from outside the old image are black and outside the mask.
    """
    h, w = image.shape[:2]
    img = cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    m = cv2.warpPerspective(mask.astype(np.uint8), H, (w, h), flags=cv2.INTER_NEAREST,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    return img, m, project_h(H, np.asarray(points, np.float64).reshape(-1, 2))


# --------------------------------------------------------------------------------------------------
# Photometric augmentations (float32 images in [0, 1])


def motion_blur_kernel(rng: np.random.Generator, max_len: int) -> np.ndarray:
    """A normalised linear blur kernel of random odd length in [3, max_len] and random angle."""
    length = int(rng.integers(1, max_len // 2 + 1)) * 2 + 1
    length = min(length, max_len if max_len % 2 else max_len - 1)
    angle = rng.uniform(0.0, np.pi)
    k = np.zeros((length, length), np.float32)
    c = (length - 1) / 2.0
    dx, dy = np.cos(angle) * c, np.sin(angle) * c
    cv2.line(
        k,
        (int(round(c - dx)), int(round(c - dy))),
        (int(round(c + dx)), int(round(c + dy))),
        1.0,
        1,
        lineType=cv2.LINE_AA,
    )
    return k / max(float(k.sum()), 1e-6)


def photometric(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Brightness, contrast, motion blur and noise, each with its probability; float32 [0, 1] in and out.

    Every draw is made whether or not it is used, so the stream of draws (and thus every later
    augmentation) does not depend on which ones fired.
    """
    u = rng.uniform(size=4)
    b = rng.uniform(-cfg.brightness, cfg.brightness)
    c = rng.uniform(-cfg.contrast, cfg.contrast)
    kernel = motion_blur_kernel(rng, cfg.motion_blur_max)
    sd = rng.uniform(0.0, cfg.noise_std)
    noise_rng = np.random.default_rng(rng.integers(0, 2**63))
    out = img
    if u[0] < cfg.p_brightness:
        out = out * (1.0 + b)
    if u[1] < cfg.p_contrast:
        mean = out.mean(axis=(0, 1), keepdims=True)
        out = (out - mean) * (1.0 + c) + mean
    if u[2] < cfg.p_motion_blur:
        out = cv2.filter2D(
            np.ascontiguousarray(out, dtype=np.float32), -1, kernel, borderType=cv2.BORDER_REFLECT
        )
    if u[3] < cfg.p_noise and sd > 0:
        out = out + noise_rng.normal(0.0, sd, size=out.shape).astype(np.float32)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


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
            attrs = f["clips"][ref.name].attrs
            src = str(attrs.get("source", "") or "")
            if not src:
                try:
                    prov = json.loads(attrs.get("provenance", "{}"))
                except (TypeError, json.JSONDecodeError):
                    prov = {}
                src = str(prov.get("source") or prov.get("video") or prov.get("sequence") or "")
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


# --------------------------------------------------------------------------------------------------
# Sampling


def _torch_seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint64)[0] >> 1)


class DomainBalancedBatchSampler(Sampler):
    """Global batches that balance domains; each rank yields its slice of every global batch.

    For every slot of a global batch of ``batch_size`` items, a domain is drawn (``mode="balanced"``:
    uniformly or with ``weights`` per domain; ``"proportional"``: pairs uniformly, so domains by
    size) and then the next pair of that domain from a per-domain shuffle that restarts when used
    up. Draws come from a ``torch.Generator`` seeded with ``(seed, epoch)``, so all ranks build the
    same batches; rank ``r`` of ``world_size`` keeps items ``[r*b, (r+1)*b)`` with
    ``b = batch_size // world_size``. Yields lists of ``(position, draw)`` keys for :class:`PairDataset`.
    """

    def __init__(
        self,
        domain_of: Sequence[int],
        batch_size: int,
        num_batches: int,
        seed: int = 0,
        weights: Sequence[float] | None = None,
        mode: Literal["balanced", "proportional"] = "balanced",
        rank: int = 0,
        world_size: int = 1,
    ):
        self.domain_of = np.asarray(domain_of, dtype=np.int64)
        if len(self.domain_of) == 0:
            raise InputError("no training pairs to sample from")
        if batch_size % world_size:
            raise InputError(
                f"batch size {batch_size} is not divisible by the {world_size} processes; "
                "choose a batch size that is a multiple of --nproc_per_node"
            )
        self.batch_size = int(batch_size)
        self.num_batches = int(num_batches)
        self.seed = int(seed)
        self.mode = mode
        self.rank, self.world_size = int(rank), int(world_size)
        n_dom = int(self.domain_of.max()) + 1
        self.members = [np.flatnonzero(self.domain_of == d) for d in range(n_dom)]
        w = np.ones(n_dom) if weights is None else np.asarray(weights, dtype=np.float64)
        if len(w) != n_dom:
            raise InputError(f"{len(w)} domain weights given for {n_dom} domains")
        w = np.where([len(m) > 0 for m in self.members], w, 0.0)
        if w.sum() <= 0:
            raise InputError(
                "every domain with training pairs has weight 0; give at least one a positive weight"
            )
        self.weights = torch.tensor(w / w.sum(), dtype=torch.float64)
        self.epoch = 0
        self.start_batch = 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        """Select the epoch, and skip its first ``start_batch`` batches (to resume mid-epoch)."""
        self.epoch, self.start_batch = int(epoch), int(start_batch)

    def __len__(self) -> int:
        return max(0, self.num_batches - self.start_batch)

    def global_batches(self) -> Iterator[list[tuple[int, int]]]:
        """Every global batch of the current epoch, as (position, draw) keys."""
        g = torch.Generator().manual_seed(_torch_seed(self.seed, self.epoch, 0x5A4D))
        perms: list[torch.Tensor | None] = [None] * len(self.members)
        cursor = [0] * len(self.members)
        all_perm = None
        all_cursor = 0
        for b in range(self.num_batches):
            keys = []
            if self.mode == "balanced":
                doms = torch.multinomial(
                    self.weights, self.batch_size, replacement=True, generator=g
                ).tolist()
            for j in range(self.batch_size):
                if self.mode == "balanced":
                    d = doms[j]
                    if perms[d] is None or cursor[d] >= len(self.members[d]):
                        perms[d] = torch.randperm(len(self.members[d]), generator=g)
                        cursor[d] = 0
                    pos = int(self.members[d][int(perms[d][cursor[d]])])
                    cursor[d] += 1
                else:
                    if all_perm is None or all_cursor >= len(self.domain_of):
                        all_perm = torch.randperm(len(self.domain_of), generator=g)
                        all_cursor = 0
                    pos = int(all_perm[all_cursor])
                    all_cursor += 1
                keys.append((pos, b * self.batch_size + j))
            yield keys

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        per = self.batch_size // self.world_size
        lo = self.rank * per
        for b, keys in enumerate(self.global_batches()):
            if b < self.start_batch:
                continue
            yield keys[lo : lo + per]


class ShardedSequentialSampler(Sampler):
    """Validation batches: positions ``rank, rank + world_size, ...`` in order, ``batch_size`` at a time."""

    def __init__(self, n: int, batch_size: int, rank: int = 0, world_size: int = 1):
        self.positions = list(range(rank, n, world_size))
        self.batch_size = int(batch_size)

    def __len__(self) -> int:
        return (len(self.positions) + self.batch_size - 1) // self.batch_size

    def __iter__(self) -> Iterator[list[int]]:
        for i in range(0, len(self.positions), self.batch_size):
            yield self.positions[i : i + self.batch_size]
