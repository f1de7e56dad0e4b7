"""The data sources of one evaluation and the pairs each gives, in a fixed order.

Export and scoring walk the same sources alike, so a pair's key (``s<source>p<pair>``) names the same
pair in both. Four kinds: unlabelled image folders (``sequence``), EndoMix datasets (``dataset``:
homographies or labels as ground truth), sequences with depth and poses (``depth``) and
motion-direction label files (``motion``).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endomix.errors import InputError
from endomix.progress import progress
from matcher.eval.config import EvalConfig
from matcher.eval.groundtruth import PairTruth
from matcher.eval.motion import MotionItem, load_motion_labels
from matcher.inference import fov_mask_for, read_image, sequence_images, sequence_pairs

#: The settings that decide which pairs are matched and what is exported: scoring needs the same.
PAIRING_FIELDS = ("input_size", "max_gap", "max_pairs", "pck_max_points", "fov", "gap_buckets", "depth_format",
                  "depth_pairs_per_bucket", "png_pairs")


@dataclass(frozen=True)
class Source:
    """One data source: its kind (``sequence``, ``dataset``, ``depth`` or ``motion``) and path."""

    kind: str
    path: Path


def make_sources(sequences: Sequence[str | Path] = (), datasets: Sequence[str | Path] = (),
                 depth: Sequence[str | Path] = (), motion: Sequence[str | Path] = ()) -> list[Source]:
    """The sources in evaluation order: sequences, datasets, depth sequences, motion label files."""
    return ([Source("sequence", Path(p)) for p in sequences] + [Source("dataset", Path(p)) for p in datasets]
            + [Source("depth", Path(p)) for p in depth] + [Source("motion", Path(p)) for p in motion])


def pair_key(source: int, pair: int) -> str:
    """The name of pair ``pair`` of source ``source`` in an export."""
    return f"s{source}p{pair}"


def subset(n: int, max_n: int) -> np.ndarray:
    """Indices of an evenly spaced subset of size max_n (all when max_n is 0 or >= n)."""
    if max_n <= 0 or max_n >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_n).round().astype(np.int64))


def sequence_pair_list(folder: Path, cfg: EvalConfig, n_images: int | None = None) -> list[tuple[int, int]]:
    """The pairs (a, b) of an unlabelled sequence: every gap up to ``max_gap``, an even subset."""
    n = len(sequence_images(folder)) if n_images is None else n_images
    pairs = sequence_pairs(n, cfg.max_gap)
    return [pairs[i] for i in subset(len(pairs), cfg.max_pairs)]


def load_sequence(folder: Path, cfg: EvalConfig) -> tuple[list[np.ndarray], list[np.ndarray], list[tuple[int, int]]]:
    """An unlabelled sequence's images, FOV masks and pairs."""
    paths = sequence_images(folder)
    imgs = [read_image(p) for p in paths]
    masks = [fov_mask_for(im, None, cfg.fov) for im in imgs]
    return imgs, masks, sequence_pair_list(folder, cfg, len(paths))


@dataclass
class TruthPair:
    """One pair with ground truth: its index in the source, images, truth, record fields and whether
    it is one of the pairs drawn with ``--png``."""

    index: int
    img_s: np.ndarray
    img_t: np.ndarray
    truth: PairTruth
    meta: dict[str, Any]
    draw: bool


def shard_truth(s: Any, cfg: EvalConfig) -> PairTruth | None:
    """The ground truth of one shard pair: its homography, else its label field (None: no labels)."""
    from endomix.geometry import relative_pose

    h, w = s.mask_s.shape
    pose = {}
    if s.K_s is not None and s.K_t is not None and s.pose_s is not None and s.pose_t is not None:
        pose = {"K_s": np.asarray(s.K_s), "K_t": np.asarray(s.K_t),
                "T_ts": relative_pose(np.asarray(s.pose_s), np.asarray(s.pose_t))}
    gap = None
    if s.label_type != "synthetic":
        gap = (s.frame_ids[1] - s.frame_ids[0]) if s.frame_ids is not None else s.frames[1] - s.frames[0]
    common = {"mask_s": s.mask_s, "mask_t": s.mask_t, "corr": s.corr if len(s.corr) else None, "frame_gap": gap,
              "max_edge": cfg.label_max_edge * min(w, h) / cfg.input_size, **pose}
    if s.homography is not None:
        return PairTruth("homography", H=np.asarray(s.homography), **common)
    if len(s.corr) >= 3:
        return PairTruth("labels", **common)
    return None


def dataset_pairs(dataset: Path, cfg: EvalConfig, counts: dict[str, int]) -> Iterator[TruthPair]:
    """The ground-truth pairs of an EndoMix dataset; ``counts`` is filled with pairs, labelled,
    homography and pose counts as they are read."""
    from endomix.shards import ShardDataset

    ds = ShardDataset(dataset)
    try:
        idx = subset(len(ds), cfg.max_pairs)
        counts.update({"pairs": len(idx), "labelled": 0, "homography": 0, "pose": 0})
        for k, i in enumerate(progress(idx, desc=f"eval {dataset.name}", total=len(idx))):
            s = ds[int(i)]
            counts["labelled"] += int(len(s.corr) > 0)
            counts["homography"] += int(s.homography is not None)
            truth = shard_truth(s, cfg)
            if truth is None:
                continue
            counts["pose"] += int(truth.has_pose)
            meta = {"source": str(dataset), "pair": f"{s.clip_id}:{s.frames[0]}-{s.frames[1]}",
                    "gap": truth.frame_gap, "kind": truth.kind, "domain": s.domain}
            yield TruthPair(k, s.image_s, s.image_t, truth, meta, k < cfg.png_pairs)
    finally:
        ds.close()


def depth_pairs(n_frames: int, cfg: EvalConfig) -> list[tuple[int, int]]:
    """Pairs (s, t) of a depth sequence: per gap bucket, ``depth_pairs_per_bucket`` evenly spaced ones."""
    out: list[tuple[int, int]] = []
    for lo, hi in cfg.gap_buckets:
        cand = [(a, b) for a in range(n_frames) for b in range(a + lo, min(n_frames, a + hi + 1))]
        out += [cand[i] for i in subset(len(cand), cfg.depth_pairs_per_bucket)]
    return out


def depth_truth_pairs(folder: Path, cfg: EvalConfig) -> Iterator[TruthPair]:
    """The pairs of a sequence with depth and poses, with their exact ground truth."""
    from endomix.geometry import relative_pose
    from endomix.labels.readers import get_reader
    from matcher.eval.metrics import gap_bucket

    seq = get_reader(cfg.depth_format)(Path(folder))
    pairs = depth_pairs(seq.n_frames, cfg)
    if not pairs:
        raise InputError(f"{folder}: {seq.n_frames} frames give no pair in the gap buckets {cfg.gap_buckets}")
    frames: dict[int, np.ndarray] = {}
    depths: dict[int, np.ndarray] = {}

    def get(i: int) -> tuple[np.ndarray, np.ndarray]:
        if i not in frames:
            frames[i] = seq.read_frame(i)
            depths[i] = np.asarray(seq.read_depth(i), np.float64)
        return frames[i], depths[i]

    shown: dict[str, int] = {}
    for k, (s, t) in enumerate(progress(pairs, desc=f"eval {Path(folder).name}", total=len(pairs))):
        (im_s, d_s), (im_t, d_t) = get(s), get(t)
        truth = PairTruth("depth", mask_s=seq.fov_mask, mask_t=seq.fov_mask, depth_s=d_s, depth_t=d_t,
                          K_s=seq.K, K_t=seq.K, T_ts=relative_pose(seq.cam_from_world[s], seq.cam_from_world[t]),
                          frame_gap=t - s, rel_threshold=cfg.depth_rel_threshold)
        bucket = gap_bucket(t - s, cfg.gap_buckets)
        shown[bucket] = shown.get(bucket, 0) + 1
        meta = {"source": str(folder), "pair": f"{seq.name}:{s}-{t}", "gap": t - s, "kind": "depth",
                "domain": f"depth:{seq.name}"}
        yield TruthPair(k, im_s, im_t, truth, meta, shown[bucket] <= cfg.png_pairs)


def truth_pairs(src: Source, cfg: EvalConfig, counts: dict[str, int]) -> Iterator[TruthPair]:
    """The ground-truth pairs of a ``dataset`` or ``depth`` source."""
    if src.kind == "dataset":
        return dataset_pairs(src.path, cfg, counts)
    return depth_truth_pairs(src.path, cfg)


def motion_items(label_file: Path, cfg: EvalConfig) -> list[MotionItem]:
    """The labelled pairs of a motion label file (an even subset of ``max_pairs``)."""
    items = load_motion_labels(label_file)
    return [items[i] for i in subset(len(items), cfg.max_pairs)]


def pck_labels(truth: PairTruth, cfg: EvalConfig) -> np.ndarray:
    """The labelled correspondences (M, 4) a pair's PCK is measured on."""
    h, w = truth.mask_s.shape
    return truth.label_points(cfg.pck_max_points, 4.0 * min(w, h) / cfg.input_size)
