"""One camera per source video: calibrate on the clips that reconstruct best, fix it for the rest.

All clips cut from one video were filmed by one endoscope, so they share one camera. Self-calibrating
each clip on its own gives as many focal lengths as clips (on the simulator 10-20% apart on short
clips, docs/sfm.md "Shared camera"). ``build-sfm`` therefore groups its clips by source video
(:func:`group_by_video`: the clip's ``source`` and frame size), self-calibrates up to
``shared_camera_candidates`` clips of each group spread over the video, ranks them
(:func:`rank_key`: registered share, then mean reprojection error, then 3D points), takes the
element-wise median of the accepted intrinsics of the best ``shared_camera_clips``
(:func:`combine`) and maps every clip of the group with that camera held fixed.

This module holds the pure parts (grouping, candidates, ranking, the median camera) and the small
JSON store of per-clip calibration results that makes the calibration resumable; the mapping
itself is ``build.calibrate_clip``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endomix.labels.sfm.colmap import DIST_PARAMS, CameraSpec

# the intrinsics statuses whose camera was refined from this clip's own matches and passed the
# prior's checks (docs/sfm.md, "Intrinsics"); fixed_at_prior and suspect cameras carry no
# calibration to share
CALIBRATED = ("self_calibrated", "remapped_pinhole", "pinhole_focal_check")


@dataclass(frozen=True)
class VideoGroup:
    """The clips of one source video at one frame size, in input order."""

    video: str
    size: tuple[int, int]
    clip_ids: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"video": self.video, "size": list(self.size), "clips": list(self.clip_ids)}


def group_by_video(clips: list[Any]) -> list[VideoGroup]:
    """Group clips (``endomix.ingest.clips.Clip``) by ``source`` and ``size``, in order of first appearance."""
    groups: dict[tuple[str, tuple[int, int]], list[str]] = {}
    for c in clips:
        groups.setdefault((str(c.source), tuple(int(v) for v in c.size)), []).append(c.clip_id)
    return [VideoGroup(v, s, tuple(ids)) for (v, s), ids in groups.items()]


def candidates(clip_ids: tuple[str, ...] | list[str], k: int) -> list[str]:
    """Up to ``k`` clips spread evenly over the video (first and last included); ``k = 0``: all."""
    n = len(clip_ids)
    if k <= 0 or k >= n:
        return list(clip_ids)
    idx = sorted({int(round(i)) for i in np.linspace(0, n - 1, k)})
    return [clip_ids[i] for i in idx]


def rank_key(r: dict[str, Any]) -> tuple[float, float, float, str]:
    """Best first: registered share (higher), mean reprojection error (lower), 3D points (more), clip id."""
    return (-float(r["registered_ratio"]), float(r["mean_reprojection_error"]), -float(r["points3D"]), r["clip"])


def eligible(r: dict[str, Any], model: str) -> bool:
    """A calibration result whose camera may be shared: refined, trusted and convertible to ``model``."""
    return (r.get("status") in CALIBRATED and len(r.get("dist", [])) in (0, DIST_PARAMS[model])
            and r.get("registered_ratio", 0.0) > 0)


def combine(results: list[dict[str, Any]], model: str) -> CameraSpec:
    """The element-wise median camera of ``results`` as a fixed ``model`` camera.

    Cameras without distortion (a ``remapped_pinhole`` clip's SIMPLE_PINHOLE) count with zero
    distortion; for SIMPLE_RADIAL, fx = fy = the median focal. The median (the mean of the middle two
    for an even count) keeps one badly calibrated clip from moving the shared camera.
    """
    Ks = np.array([r["K"] for r in results], np.float64)
    nd = DIST_PARAMS[model]
    d = np.array([np.asarray(r["dist"], np.float64) if len(r["dist"]) else np.zeros(nd) for r in results])
    K = np.median(Ks, axis=0)
    K[0, 1], K[1, 0], K[2] = 0.0, 0.0, (0.0, 0.0, 1.0)
    if model == "SIMPLE_RADIAL":
        K[1, 1] = K[0, 0]
    dist = np.median(d.reshape(len(results), nd), axis=0) if nd else np.zeros(0)
    return CameraSpec(model, K, dist)


def camera_to_dict(spec: CameraSpec) -> dict[str, Any]:
    """A fixed camera as JSON: model, K (our convention) and distortion."""
    return {"model": spec.model, "K": np.asarray(spec.K).tolist(), "dist": np.asarray(spec.dist).tolist()}


def camera_from_dict(d: dict[str, Any]) -> CameraSpec:
    """The inverse of :func:`camera_to_dict`."""
    return CameraSpec(str(d["model"]), np.asarray(d["K"], np.float64).reshape(3, 3),
                      np.asarray(d["dist"], np.float64).reshape(-1))


def calibration_key(options: dict[str, Any], clip_sha256: str, seed: int) -> str:
    """What decides a clip's calibration result: every option, the clip's bytes and its mapping seed."""
    text = json.dumps({"options": options, "clip_sha256": clip_sha256, "seed": int(seed)}, sort_keys=True,
                      default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def load_result(path: Path, key: str) -> dict[str, Any] | None:
    """A stored calibration result with this key, or None (missing, unreadable or another key)."""
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return d.get("result") if isinstance(d, dict) and d.get("key") == key else None


def save_result(path: Path, key: str, result: dict[str, Any]) -> None:
    """Store a calibration result atomically (a temporary name, renamed when written)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    from endomix.paths import atomic_write

    atomic_write(path, json.dumps({"key": key, "result": result}, indent=1, sort_keys=True))
