"""The timing pass: every frame's timestamp, a frame sample for the FOV mask, the resampling plan."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.ingest.clips.config import ClipConfig
from endomix.ingest.decode import (
    FrameSource,
    open_source,
    open_video,
)

log = logging.getLogger(__name__)


ANALYSIS_LONG_SIDE = 640


def resample_plan(timestamps: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Target times ``t_k = t0 + k / fps`` and, for each, the source frame with the nearest timestamp.

    The source covers ``[t0, t_last + dt)`` with ``dt`` the median source frame interval, so a 2.0 s
    video of 20 frames gives 20 frames at 10 fps and 60 at 30 fps. Ties go to the earlier frame.
    No interpolation: a frame is repeated (up-sampling) or skipped (down-sampling).
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    if ts.size == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    dt = float(np.median(np.diff(ts))) if ts.size > 1 else 1.0 / fps
    t0 = float(ts[0])
    duration = float(ts[-1]) + dt - t0
    n = max(1, math.ceil(duration * fps - 1e-6))
    t = t0 + np.arange(n, dtype=np.float64) / fps
    j = np.searchsorted(ts, t, side="left")
    nxt = np.clip(j, 0, ts.size - 1)
    prev = np.clip(j - 1, 0, ts.size - 1)
    take_next = (ts[nxt] - t) < (t - ts[prev]) - 1e-9
    return t, np.where(take_next, nxt, prev).astype(np.int64)


@dataclass
class _Scan:
    source: FrameSource
    timestamps: np.ndarray
    samples: np.ndarray
    sample_indices: list[int]
    original_size: tuple[int, int]


def _analysis_frame(frame: np.ndarray) -> np.ndarray:
    h, w = frame.shape[:2]
    s = ANALYSIS_LONG_SIDE / max(h, w)
    if s >= 1:
        return frame
    return cv2.resize(frame, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _scan(src: FrameSource, n_samples: int) -> _Scan:
    """All timestamps, and up to ``n_samples`` frames spread over the input, at analysis size."""
    size = src.size
    if src.kind == "images":
        n = len(src.files)
        want = set(np.unique(np.linspace(0, n - 1, min(n, n_samples)).round().astype(int)).tolist())
        items = []
        stamps = []
        for i, (ts, frame) in enumerate(src.frames(decode=lambda i: i in want)):
            stamps.append(ts)
            if frame is not None:
                items.append((i, _analysis_frame(frame)))
    else:
        # Decimating buffer: keep every stride-th frame, halve the buffer and double the stride when
        # it fills, so the sample spans the whole video without knowing its length in advance.
        stride = [1]  # a cell, so the decode predicate sees the stride as it doubles
        items = []
        stamps = []
        for i, (ts, frame) in enumerate(src.frames(decode=lambda i: i % stride[0] == 0)):
            stamps.append(ts)
            if frame is not None:
                if not items:
                    size = (frame.shape[1], frame.shape[0])
                items.append((i, _analysis_frame(frame)))
                if len(items) >= 2 * n_samples:
                    items = items[::2]
                    stride[0] *= 2
    if not stamps:
        raise InputError(f"no frames could be decoded from {src.path}")
    if len(items) > n_samples:
        pick = np.unique(np.linspace(0, len(items) - 1, n_samples).round().astype(int))
        items = [items[k] for k in pick]
    shape0 = items[0][1].shape
    frames = [f if f.shape == shape0 else cv2.resize(f, (shape0[1], shape0[0])) for _, f in items]
    return _Scan(src, np.asarray(stamps, np.float64), np.stack(frames), [i for i, _ in items], size)


def _timestamps_ok(ts: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(ts))) and (ts.size < 2 or bool(np.all(np.diff(ts) > 0)))


def _scan_input(path: Path, cfg: ClipConfig) -> _Scan:
    src = open_source(path, backend=cfg.backend, source_fps=cfg.source_fps or cfg.fps)
    scan = _scan(src, cfg.fov_sample_frames)
    if src.backend == "opencv" and not _timestamps_ok(scan.timestamps):
        if cfg.backend == "opencv":
            raise InputError(f"OpenCV gives no increasing timestamps for {path}; use --backend pyav")
        log.info("%s: OpenCV timestamps are not increasing; reading with PyAV", path.name)
        scan = _scan(open_video(path, "pyav"), cfg.fov_sample_frames)
    hint = src.frame_count_hint
    if src.kind == "video" and hint and len(scan.timestamps) < 0.9 * hint:
        log.warning(
            "%s: decoded %d of the %d frames the container announces (truncated or damaged file?)",
            path.name,
            len(scan.timestamps),
            hint,
        )
    return scan
