"""Exact dense correspondences from ground-truth depth and camera poses (``endomix build-depth``).

For a pair (s, t) of frames of one sequence, source pixels are sampled where the frame is inside
its field of view and has valid depth, back-projected with ``K_s`` and their depth, moved by
``T_t<-s`` and projected with ``K_t``. A point is kept when it lands in front of the camera, inside
the target image and its FOV mask, and agrees with the target frame's own depth (occlusion check).

Choices (docs/depth.md):
- Source points are *integer pixel centres*: depth is given per pixel centre, so these points carry
  exact depth; sub-pixel positions would need interpolated depth, which is wrong across edges.
- Occlusion check: the target depth is interpolated bilinearly at the projected point from its 4
  neighbouring pixel centres, which must all be valid and agree with each other to within
  ``neighbour_threshold`` (relative), so interpolation never blends across a depth edge; the point
  is kept when ``|z_proj - D_t(x_t)| / D_t(x_t) < rel_threshold``.
- Resizing: labels are computed at full resolution and their coordinates scaled with
  ``geometry.scale_points`` (exact), frames are resized with area interpolation, masks with nearest
  neighbour, and ``K`` with ``geometry.scale_intrinsics``.
- A long sequence is cut into chunks of ``frames_per_clip`` frames (like 5 s clips); each chunk is a
  work unit and a ClipRecord of label type ``depth``; pairs never cross chunks.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.geometry import backproject, project, relative_pose, scale_intrinsics, scale_points, transform
from endomix.imagefiles import printable
from endomix.ingest.clips import output_size
from endomix.shards.format import ClipRecord

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DepthLabelConfig:
    """How pairs are chosen and labelled (TOML table ``[build_depth]``; CLI flags override it).

    Attributes:
        format: dataset layout of the sources: simcol3d, c3vd, endoslam or generic.
        intrinsics: optional K.txt replacing the dataset's intrinsics (row-major, integer centres).
        depth_scale: optional factor raw depth value -> depth, replacing the format's own.
        domain: domain name stored with every clip; empty = the format name.
        min_gap, max_gap: pairs (s, t) with min_gap <= t - s <= max_gap.
        pair_stride: only every pair_stride-th frame is a source frame.
        points_per_pair: correspondences kept per pair at most.
        oversample: candidates drawn per kept point (some fail the checks).
        min_points: pairs with fewer kept points are dropped.
        rel_threshold: occlusion check, relative depth disagreement allowed.
        neighbour_threshold: relative spread allowed among the 4 target pixels interpolated.
        frames_per_clip: frames per chunk (a long sequence becomes several clips).
        size: output size, as ``--size`` everywhere: an int is the long side (aspect kept), a
            (width, height) pair is exact; None keeps the source size.
        mask: optional known FOV mask (image, white inside, the source's size or its aspect ratio)
            replacing the reader's (labels stay inside it; it is the stored ``fov_masks``).
        seed, units_per_shard, encoding, jpeg_quality, executor, workers: build settings.
    """

    format: str = ""
    intrinsics: str | None = None
    depth_scale: float | None = None
    domain: str = ""
    min_gap: int = 1
    max_gap: int = 20
    pair_stride: int = 1
    points_per_pair: int = 2000
    oversample: float = 2.0
    min_points: int = 20
    rel_threshold: float = 0.02
    neighbour_threshold: float = 0.1
    frames_per_clip: int = 150
    size: int | tuple[int, int] | None = None
    mask: str | None = None
    seed: int = 0
    units_per_shard: int = 4
    encoding: Literal["png", "jpeg", "raw"] = "png"
    jpeg_quality: int = 95
    executor: Literal["local", "ray"] = "local"
    workers: int = 1

    def validate(self) -> None:
        from endomix.labels.readers import FORMATS

        if self.format not in FORMATS:
            raise InputError(f"--format must be one of {', '.join(FORMATS)}, got {self.format!r}")
        if not 1 <= self.min_gap <= self.max_gap:
            raise InputError(
                f"need 1 <= min_gap <= max_gap, got min_gap={self.min_gap}, max_gap={self.max_gap}"
            )
        if self.pair_stride < 1 or self.points_per_pair < 1 or self.frames_per_clip < 2:
            raise InputError("pair_stride and points_per_pair must be >= 1 and frames_per_clip >= 2")
        if self.oversample < 1:
            raise InputError(f"oversample must be >= 1, got {self.oversample}")
        if not 0 < self.rel_threshold < 1 or not 0 < self.neighbour_threshold:
            raise InputError("rel_threshold must be in (0, 1) and neighbour_threshold > 0")
        if isinstance(self.size, int) and self.size < 8:
            raise InputError(f"--size (the long side) must be at least 8, got {self.size}")
        if isinstance(self.size, tuple) and min(self.size) < 8:
            raise InputError(f"--size must be at least 8x8, got {self.size[0]}x{self.size[1]}")
        if self.depth_scale is not None and not self.depth_scale > 0:
            raise InputError(f"depth_scale must be > 0, got {self.depth_scale}")
        if self.mask is not None and not Path(self.mask).is_file():
            raise InputError(f"--mask {self.mask}: no such file; pass a PNG, white inside the view")


# ---- geometry of one pair -------------------------------------------------------------------------


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """True where a depth map holds a usable depth (finite and > 0)."""
    return np.isfinite(depth) & (depth > 0)


def sample_depth_checked(depth: np.ndarray, xy: np.ndarray, neighbour_threshold: float) -> np.ndarray:
    """Bilinear depth at (N,2) points; NaN where a neighbour is invalid or the 4 disagree.

    The pixel centres around a point that carry weight (4, or 2 or 1 on a pixel row, column or
    centre) must all hold valid depth, and (max - min) / min among them must be below
    ``neighbour_threshold``: near a depth edge, interpolation would invent a surface.
    """
    h, w = depth.shape
    x, y = xy[:, 0], xy[:, 1]
    out = np.full(len(xy), np.nan)
    ok = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    x0 = np.floor(x[ok]).astype(np.int64)
    y0 = np.floor(y[ok]).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx, fy = x[ok] - x0, y[ok] - y0
    d = np.stack([depth[y0, x0], depth[y0, x1], depth[y1, x0], depth[y1, x1]], axis=1).astype(np.float64)
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    used = wts > 0  # a neighbour with zero weight (a point on a pixel row or column) does not count
    usable = np.isfinite(d) & (d > 0)
    good = np.all(usable | ~used, axis=1)
    both = used & usable
    lo = np.where(both, d, np.inf).min(axis=1)
    hi = np.where(both, d, -np.inf).max(axis=1)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        spread = (hi - lo) / lo
    good &= spread < neighbour_threshold
    val = np.sum(np.where(used, np.nan_to_num(d, nan=0.0, posinf=0.0) * wts, 0.0), axis=1)
    val[~good] = np.nan
    out[ok] = val
    return out


def reproject(
    xy_s: np.ndarray, z_s: np.ndarray, K_s: np.ndarray, K_t: np.ndarray, T_ts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Source pixels with z-depths to target pixels (N,2) and the points' z in the target camera."""
    X_t = transform(T_ts, backproject(xy_s, z_s, K_s))
    return project(X_t, K_t)


def target_checks(
    xy_t: np.ndarray,
    z_t: np.ndarray,
    depth_t: np.ndarray,
    fov_t: np.ndarray,
    rel_threshold: float,
    neighbour_threshold: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Which reprojected points are visible in the target, and their relative depth disagreement.

    Visible = in front (z > 0), inside the image (between the outermost pixel centres, where the
    depth can be interpolated), inside the FOV mask (nearest pixel) and depth-consistent. Returns
    (keep mask, relative disagreement, NaN where it could not be measured).
    """
    h, w = depth_t.shape
    x, y = xy_t[:, 0], xy_t[:, 1]
    inside = (z_t > 0) & np.isfinite(x) & np.isfinite(y) & (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    in_fov = np.zeros(len(xy_t), bool)
    xi = np.clip(np.rint(x[inside]).astype(np.int64), 0, w - 1)
    yi = np.clip(np.rint(y[inside]).astype(np.int64), 0, h - 1)
    in_fov[inside] = fov_t[yi, xi]
    d = np.full(len(xy_t), np.nan)
    d[in_fov] = sample_depth_checked(depth_t, xy_t[in_fov], neighbour_threshold)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.abs(z_t - d) / d
    keep = in_fov & np.isfinite(rel) & (rel < rel_threshold)
    return keep, rel


def label_pair(
    depth_s: np.ndarray,
    depth_t: np.ndarray,
    fov_s: np.ndarray,
    fov_t: np.ndarray,
    K_s: np.ndarray,
    K_t: np.ndarray,
    T_ts: np.ndarray,
    n_points: int,
    rng: np.random.Generator,
    rel_threshold: float = 0.02,
    neighbour_threshold: float = 0.1,
    oversample: float = 2.0,
) -> tuple[np.ndarray, dict[str, float]]:
    """Correspondences (M,4) float32 ``x_s, y_s, x_t, y_t`` for one pair, full resolution.

    Candidates are distinct integer pixel centres drawn uniformly (``rng``) among the valid source
    pixels; the first ``n_points`` that pass :func:`target_checks`, in draw order, are returned.
    The stats give the candidates tried, the share kept and the median relative depth
    disagreement of candidates that landed in the target FOV (a check of the data's conventions).
    """
    ys, xs = np.nonzero(fov_s & valid_depth(depth_s))
    stats = {"candidates": 0, "kept": 0, "median_rel_depth": float("nan")}
    if len(xs) == 0:
        return np.zeros((0, 4), np.float32), stats
    m = min(len(xs), int(np.ceil(n_points * oversample)))
    pick = rng.choice(len(xs), size=m, replace=False)
    xy_s = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float64)
    z_s = depth_s[ys[pick], xs[pick]].astype(np.float64)
    xy_t, z_t = reproject(xy_s, z_s, K_s, K_t, T_ts)
    keep, rel = target_checks(xy_t, z_t, depth_t, fov_t, rel_threshold, neighbour_threshold)
    idx = np.flatnonzero(keep)[:n_points]
    corr = np.concatenate([xy_s[idx], xy_t[idx]], axis=1).astype(np.float32)
    finite = rel[np.isfinite(rel)]
    stats = {
        "candidates": int(m),
        "kept": int(len(idx)),
        "median_rel_depth": float(np.median(finite)) if len(finite) else float("nan"),
    }
    return corr, stats


def pair_list(n_frames: int, min_gap: int, max_gap: int, pair_stride: int) -> list[tuple[int, int]]:
    """All (s, t) with s a multiple of ``pair_stride`` and min_gap <= t - s <= max_gap, t < n."""
    return [
        (s, t)
        for s in range(0, n_frames, pair_stride)
        for t in range(s + min_gap, min(n_frames, s + max_gap + 1))
    ]


# ---- work units ------------------------------------------------------------------------------------


def _open(unit: dict[str, Any], cfg: DepthLabelConfig):
    from endomix.labels.readers import get_reader

    reader = get_reader(unit["format"])
    return reader(
        Path(unit["path"]),
        intrinsics=Path(cfg.intrinsics) if cfg.intrinsics else None,
        depth_scale=cfg.depth_scale,
    )


def plan_units(sources: list[str | Path], cfg: DepthLabelConfig,
               failures: list[dict[str, str]] | None = None) -> list[dict[str, Any]]:
    """Open every source once and cut it into chunk work units (JSON-able dicts).

    With a ``failures`` list, a source that cannot be opened is appended there as ``{"input",
    "error"}`` and the others go on; without one, the first bad source raises.
    """
    units: list[dict[str, Any]] = []
    used: set[str] = set()
    for src in sources:
        p = Path(src)
        try:
            if not p.exists():
                raise InputError(f"source not found: {p}")
            seq = _open({"format": cfg.format, "path": str(p)}, cfg)
            if seq.n_frames < 2:
                raise InputError(f"{p}: {seq.n_frames} frame(s); a sequence needs at least 2")
            _fov_mask(seq, cfg)  # a --mask of another aspect ratio fails here, before any labelling
        except InputError as exc:
            if failures is None:
                raise
            failures.append({"input": str(p), "error": str(exc)})
            continue
        # the folder name is the clip id, an HDF5 group name (UTF-8): undecodable bytes become \xNN
        base = printable(seq.name)
        name, k = base, 2
        while name in used:  # two sources with one folder name must not share clip ids
            name, k = f"{base}-{k}", k + 1
        used.add(name)
        n_chunks = max(1, int(np.ceil(seq.n_frames / cfg.frames_per_clip)))
        for c in range(n_chunks):
            a = c * cfg.frames_per_clip
            b = min(seq.n_frames, a + cfg.frames_per_clip)
            if b - a < 2:
                continue
            units.append(
                {
                    "id": f"{name}_c{c:04d}",
                    "path": str(p.resolve()),
                    "format": cfg.format,
                    "start": a,
                    "end": b,
                }
            )
    return units


def _fov_mask(seq, cfg: DepthLabelConfig) -> np.ndarray:
    """The sequence's FOV mask at its own size: ``cfg.mask`` when given (validated), else the reader's."""
    if cfg.mask is None:
        return seq.fov_mask
    from endomix.ingest.fov import read_mask

    return read_mask(cfg.mask, *seq.size)


def produce_depth_clip(
    unit: dict[str, Any], rng: np.random.Generator, cfg: DepthLabelConfig
) -> list[ClipRecord]:
    """Producer for the shard builder: label one chunk of one sequence."""
    from endomix.progress import progress

    seq = _open(unit, cfg)
    a, b = int(unit["start"]), int(unit["end"])
    if b > seq.n_frames:
        raise InputError(f"{unit['path']}: now has {seq.n_frames} frames, fewer than when the build started")
    n = b - a
    w0, h0 = seq.size
    spec = f"{cfg.size[0]}x{cfg.size[1]}" if isinstance(cfg.size, tuple) else cfg.size
    w1, h1 = output_size((w0, h0), spec)
    sx, sy = w1 / w0, h1 / h0
    fov = _fov_mask(seq, cfg)
    K = seq.K
    T = seq.cam_from_world[a:b]
    depth_cache: dict[int, np.ndarray] = {}
    pairs, corrs = [], []
    dropped = 0
    kept_total, cand_total, rels = 0, 0, []
    for s, t in progress(pair_list(n, cfg.min_gap, cfg.max_gap, cfg.pair_stride), desc=unit["id"]):
        for k in [k for k in depth_cache if k < s]:  # pairs come in order of s: drop what is behind
            del depth_cache[k]
        for k in (s, t):
            if k not in depth_cache:
                depth_cache[k] = seq.read_depth(a + k)
        corr, st = label_pair(
            depth_cache[s],
            depth_cache[t],
            fov,
            fov,
            K,
            K,
            relative_pose(T[s], T[t]),
            cfg.points_per_pair,
            rng,
            cfg.rel_threshold,
            cfg.neighbour_threshold,
            cfg.oversample,
        )
        cand_total += st["candidates"]
        kept_total += st["kept"]
        if np.isfinite(st["median_rel_depth"]):
            rels.append(st["median_rel_depth"])
        if len(corr) < cfg.min_points:
            dropped += 1
            continue
        if cfg.size is not None:
            corr = np.concatenate(
                [scale_points(corr[:, :2], sx, sy), scale_points(corr[:, 2:], sx, sy)], axis=1
            ).astype(np.float32)
        pairs.append((s, t))
        corrs.append(corr)
    if not pairs:
        raise InputError(
            f"{unit['id']}: no pair kept any correspondence (check the depth/pose conventions "
            "or raise rel_threshold)"
        )
    frames = []
    for i in range(a, b):
        img = seq.read_frame(i)
        if cfg.size is not None:
            img = cv2.resize(img, (w1, h1), interpolation=cv2.INTER_AREA)
        frames.append(img)
    mask = fov
    if cfg.size is not None:
        mask = cv2.resize(mask.astype(np.uint8), (w1, h1), interpolation=cv2.INTER_NEAREST) > 0
    K_out = scale_intrinsics(K, sx, sy) if cfg.size is not None else K
    source_idx = list(range(a, b))
    return [
        ClipRecord(
            clip_id=unit["id"],
            domain=cfg.domain or cfg.format,
            label_type="depth",
            frames=frames,
            fov_masks=np.repeat(mask[None], n, axis=0),
            pairs=np.array(pairs, np.int32).reshape(-1, 2),
            correspondences=corrs,
            K=np.repeat(K_out[None], n, axis=0),
            camera_model="PINHOLE",  # readers give undistorted frames: K is the whole camera
            distortion=np.zeros(0),
            cam_from_world=T,
            frame_ids=np.array(source_idx, np.int64),
            source=unit["path"],
            provenance={
                "source": unit["path"],
                "format": cfg.format,
                "sources": seq.sources,
                "source_frame_indices": source_idx,
                "original_size": [w0, h0],
                "size": [w1, h1],
                "depth_unit": seq.depth_unit,
                "mask": cfg.mask,
                "method": "depth+pose reprojection, integer source centres",
                "min_gap": cfg.min_gap,
                "max_gap": cfg.max_gap,
                "pair_stride": cfg.pair_stride,
                "rel_threshold": cfg.rel_threshold,
                "neighbour_threshold": cfg.neighbour_threshold,
            },
            quality={
                "pairs_kept": len(pairs),
                "pairs_dropped": dropped,
                "candidate_keep_ratio": kept_total / cand_total if cand_total else 0.0,
                "median_rel_depth_disagreement": float(np.median(rels)) if rels else None,
                "mean_corr_per_pair": float(np.mean([len(c) for c in corrs])),
            },
        )
    ]


def build_depth(
    sources: list[str | Path], out: str | Path, cfg: DepthLabelConfig, command: str = "endomix build-depth"
) -> dict[str, Any]:
    """Build a depth-labelled dataset from sequences in ``cfg.format``; returns the manifest."""
    from endomix.config import to_dict
    from endomix.executors import ExecutorConfig
    from endomix.shards.builder import BuildSpec, build_dataset

    if not sources:
        raise InputError("no sources given; pass one or more sequence folders")
    input_failures: list[dict[str, str]] = []
    units = plan_units(sources, cfg, failures=input_failures)
    if not units and input_failures:
        raise InputError(f"all {len(input_failures)} source(s) failed; first: {input_failures[0]['error']}")
    log.info("%d sequence(s), %d clip(s) to label", len(sources), len(units))
    spec = BuildSpec(
        command=command,
        # Execution options (workers, executor) never change the bytes, so they stay out of the build
        # key: a resume with another worker count is the same build.
        config={k: v for k, v in to_dict(cfg).items() if k not in ("workers", "executor")},
        seed=cfg.seed,
        units_per_shard=cfg.units_per_shard,
        encoding=cfg.encoding,
        jpeg_quality=cfg.jpeg_quality,
    )
    return build_dataset(
        out,
        units,
        produce_depth_clip,
        cfg,
        spec,
        executor=ExecutorConfig(kind=cfg.executor, workers=cfg.workers),
        extra_manifest={"input_failures": input_failures},
    )
