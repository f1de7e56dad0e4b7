"""One camera per source video: calibrate on the clips that reconstruct best, fix it for the rest.

All clips cut from one video were filmed by one endoscope, so they share one camera. Self-calibrating
each clip on its own gives as many focal lengths as clips (on the simulator 10-20% apart on short
clips, docs/sfm.md "Shared camera"). ``build-sfm`` therefore groups its clips by source video
(:func:`group_by_video`: the clip's ``source`` and frame size), self-calibrates up to
``shared_camera.candidates`` clips of each group spread over the video, ranks them
(:func:`rank_key`: registered share, then mean reprojection error, then 3D points), takes the
element-wise median of the accepted intrinsics of the best ``shared_camera.clips``
(:func:`combine`) and maps every clip of the group with that camera held fixed.

This module holds the pure parts (grouping, candidates, ranking, the median camera), the small JSON
store of per-clip calibration results that makes the calibration resumable, and
:func:`share_cameras`, which runs it for a build (the mapping of one clip is
``pipeline.calibrate_clip``). Its settings are ``[build_sfm.intrinsics.shared_camera]``.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endomix.labels.sfm.colmap import DIST_PARAMS, CameraSpec
from endomix.labels.sfm.config import CAMERA_MODELS, SfmConfig, flat_dict
from endomix.labels.sfm.intrinsics import CALIBRATED

log = logging.getLogger(__name__)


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


def unit_seed(seed: int, index: int) -> int:
    """The mapping seed ``build.produce_sfm`` draws for unit ``index`` (the first draw of its generator)."""
    from endomix.shards.builder import unit_rng

    return int(unit_rng(seed, index).integers(0, 2**31 - 1))


def calibrate_unit(unit: dict[str, Any], index: int, cfg: SfmConfig, cache_dir: str | None,
                   store_dir: str) -> dict[str, Any]:
    """:func:`~endomix.labels.sfm.pipeline.calibrate_clip` of one work unit with the seed its build would
    map it with, stored in ``store_dir/<clip_id>.json`` and reused while the options, the clip and the
    seed are the same (the options in the flat layout of before the nesting, so older results keep
    their key). Top-level so that it pickles into workers and Ray tasks."""
    from endomix.ingest.clips import load_clip
    from endomix.labels.sfm.pipeline import calibrate_clip
    from endomix.labels.sfm.seed_cache import clip_sha256

    seed = unit_seed(cfg.seed, index)
    key = calibration_key(flat_dict(cfg), clip_sha256(load_clip(unit["path"])), seed)
    path = Path(store_dir) / f"{unit['id']}.json"
    result = load_result(path, key)
    if result is None:
        cache = Path(cache_dir) / unit["id"] if cache_dir is not None else None
        result = calibrate_clip(unit["path"], cfg, seed, cache)
        save_result(path, key, result)
    else:
        log.info("%s: calibration reused from %s", unit["id"], path)
    return result


def share_cameras(clips: list[Any], units: list[dict[str, Any]], cfg: SfmConfig, store_dir: Path,
                  cache_dir: str | None, executor: Any) -> list[dict[str, Any]]:
    """One camera per source video (docs/sfm.md, "Shared camera"); returns the manifest's record.

    With ``intrinsics.shared_camera.enabled`` and a camera model to estimate (not known intrinsics),
    the clips are grouped by video; in each group of two or more, up to ``candidates`` clips are
    self-calibrated, ranked (registered share, mean reprojection error, 3D points) and the median
    intrinsics of the best ``clips`` trusted ones are set as ``unit["camera"]`` of every clip of the
    group, which the producer then maps with those intrinsics fixed. The units, camera included, are
    the build's key: a resumed build whose shared camera came out different is refused, never mixed.
    ``executor`` is an :class:`~endomix.executors.ExecutorConfig`.
    """
    from endomix.executors import run_jobs

    sc, camera = cfg.intrinsics.shared_camera, cfg.intrinsics.camera
    if not sc.enabled or camera not in CAMERA_MODELS:
        return []
    groups = [g for g in group_by_video(clips) if len(g.clip_ids) >= 2]
    if not groups:
        return []
    index = {u["id"]: i for i, u in enumerate(units)}
    todo = [(g, candidates(g.clip_ids, sc.candidates)) for g in groups]
    jobs = [(units[index[c]], index[c], cfg, cache_dir, str(store_dir)) for _, cands in todo for c in cands]
    log.info("shared camera: self-calibrating %d clip(s) of %d video(s)", len(jobs), len(groups))
    results = {r["clip"]: r for r in run_jobs(calibrate_unit, jobs, executor, desc="build-sfm calibration")}
    records = []
    for g, cands in todo:
        ranked = sorted((results[c] for c in cands if eligible(results[c], camera)), key=rank_key)
        best = ranked[:sc.clips]
        rec: dict[str, Any] = {**g.to_dict(), "candidates": [results[c] for c in cands],
                               "ranking": [r["clip"] for r in ranked],
                               "calibration_clips": [r["clip"] for r in best], "camera": None, "reason": None}
        if not best:
            rec["reason"] = ("no candidate clip self-calibrated within the prior; each clip of this video "
                             "keeps its own camera")
            log.warning("shared camera of %s: %s", g.video, rec["reason"])
            records.append(rec)
            continue
        spec = combine(best, camera)
        rec["camera"] = spec.to_dict()
        log.info("shared camera of %s: f = %.2f px, median of %s", g.video, spec.K[0, 0],
                 ", ".join(rec["calibration_clips"]))
        for c in g.clip_ids:
            units[index[c]]["camera"] = {**rec["camera"], "video": g.video,
                                         "calibration_clips": rec["calibration_clips"]}
        records.append(rec)
    return records
