"""The clips of a dataset as the audit reads them (:class:`ClipData`), and how each maps to its source
sequence (ground-truth frame indices, frames before SfM dropped any)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endomix.errors import InputError
from endomix.shards.clips import clip_ids, read_clip_meta, read_corr, read_corr_quality, read_fov_masks
from endomix.shards.clips import read_frame as read_shard_frame
from endomix.shards.reader import load_manifest, open_shard


@dataclass
class ClipData:
    """One clip group of a shard, read back (frames stay encoded until asked for)."""

    clip_id: str
    label_type: str
    domain: str
    width: int
    height: int
    frame_ids: np.ndarray
    pairs: np.ndarray
    offsets: np.ndarray
    corr: np.ndarray
    fov_masks: np.ndarray
    K: np.ndarray | None
    cam_from_world: np.ndarray | None
    provenance: dict[str, Any]
    quality: dict[str, Any]
    shard: Path
    encoding: str
    corr_quality: dict[str, np.ndarray] | None = None  # per-label quality rows (SfM labels), aligned with corr

    def corr_of(self, p: int) -> np.ndarray:
        return self.corr[self.offsets[p] : self.offsets[p + 1]]

    def read_frame(self, i: int) -> np.ndarray:
        with open_shard(self.shard) as f:
            return read_shard_frame(f, self.clip_id, i)


def iter_clips(dataset: str | Path):
    """Yield every clip of a dataset as :class:`ClipData`."""
    man = load_manifest(dataset)
    for s in man["shards"]:
        path = Path(dataset) / s["file"]
        with open_shard(path) as f:
            for name in clip_ids(f):
                m = read_clip_meta(f, name)
                yield ClipData(
                    clip_id=name,
                    label_type=m.label_type,
                    domain=m.domain,
                    width=m.width,
                    height=m.height,
                    frame_ids=m.frame_ids,
                    pairs=m.pairs,
                    offsets=m.corr_offsets,
                    corr=read_corr(f, name),
                    fov_masks=read_fov_masks(f, name),
                    K=m.K,
                    cam_from_world=m.cam_from_world,
                    provenance=m.provenance,
                    quality=m.quality,
                    corr_quality=read_corr_quality(f, name),
                    shard=path,
                    encoding=m.frame_encoding,
                )


# ---- mapping a clip to its ground truth -----------------------------------------------------------


def clip_meta(prov: dict[str, Any]) -> dict[str, Any]:
    """The clip metadata in a provenance record (``provenance["clip"]`` or the record itself)."""
    for key in ("clip", "clip_meta", "meta"):
        if isinstance(prov.get(key), dict):
            return {**prov, **prov[key]}
    return prov


def gt_frame_indices(clip: ClipData) -> np.ndarray:
    """Ground-truth (source video) frame index of every stored frame of ``clip``.

    ``source_frame_indices`` is read per stored frame when it has one entry per stored frame (what
    build-sfm and build-depth write), else per clip frame and indexed by ``frame_ids``.
    """
    meta = clip_meta(clip.provenance)
    sfi = meta.get("source_frame_indices")
    n = len(clip.frame_ids)
    if sfi is None:
        if clip.label_type == "depth":
            return clip.frame_ids.astype(np.int64)
        if clip.label_type == "synthetic":
            raise InputError(
                f"clip {clip.clip_id} is synthetic: warps of one frame, labelled exactly by their homography, "
                "so there is no ground truth to audit it against; run audit without --ground-truth (density, "
                "coverage, --overlays), or audit an SfM or depth dataset"
            )
        raise InputError(
            f"clip {clip.clip_id}: its provenance has no source_frame_indices, so its frames "
            "cannot be matched to the ground truth; rebuild it with a current endomix"
        )
    sfi = np.asarray(sfi, dtype=np.int64)
    if len(sfi) == n:
        return sfi
    if n and clip.frame_ids.max() < len(sfi):
        return sfi[clip.frame_ids]
    raise InputError(f"clip {clip.clip_id}: {len(sfi)} source_frame_indices do not fit its {n} stored frames")


def clip_frame_count(clip: ClipData) -> int:
    """Frames of the clip before SfM dropped any (for the registered share)."""
    meta = clip_meta(clip.provenance)
    for key in ("n_frames", "frames_total"):
        if isinstance(meta.get(key), int):
            return int(meta[key])
    if isinstance(clip.quality.get("frames_total"), int):
        return int(clip.quality["frames_total"])
    return len(clip.frame_ids)


def pick_pairs(n: int, max_pairs: int | None, rng: np.random.Generator) -> np.ndarray:
    """Indices of the pairs to score: all ``n``, or ``max_pairs`` of them drawn with ``rng``, sorted."""
    if max_pairs is None or n <= max_pairs:
        return np.arange(n)
    return np.sort(rng.choice(n, size=max_pairs, replace=False))

