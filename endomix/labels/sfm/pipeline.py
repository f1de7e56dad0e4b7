"""The per-clip SfM pipeline: seed stage -> mapping (with trusted intrinsics) -> tracks -> labels.

:func:`reconstruct_clip` runs the whole pipeline on one clip folder and returns a :class:`ClipResult`
whose record is the clip's shard entry (or raises :class:`InputError` with the reason, which the
builder records as a failure). :func:`map_clip` is its mapping step, with the video's shared camera
or the clip's own (``intrinsics.trust_intrinsics``, the focal check); :func:`calibrate_clip` is the
part that self-calibrates a clip for its video's shared camera (``shared_camera.share_cameras``).
Each stage gets its own table of the config: ``cfg.mapping``, ``cfg.refine``, ``cfg.complete``,
``cfg.labels``, ``cfg.intrinsics``.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.geometry import erode_mask
from endomix.labels.sfm.colmap import CameraSpec, SparseModel, parse_camera, reconstruct
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.intrinsics import (
    CALIBRATED,
    FIXED,
    drop_confounded_distortion,
    focal_check,
    refine_principal_point,
    trust_intrinsics,
)
from endomix.labels.sfm.labels import LabelResult, label_model
from endomix.labels.sfm.seed import SeedStage, seed_stage
from endomix.shards.format import ClipRecord

log = logging.getLogger(__name__)


@dataclass
class ClipResult:
    """The pieces of one clip's run, for tests and benchmarks."""

    record: ClipRecord
    model: SparseModel
    labels: LabelResult
    seconds: dict[str, float]
    cache_hits: dict[str, int] | None = None


def map_clip(p: SeedStage, seed: int, export_dir: str | Path | None,
             shared: dict[str, Any] | None, check_focal: bool = True) -> tuple[SparseModel, dict[str, Any]]:
    """Map a prepared clip: with the video's shared camera held fixed when there is one (falling back
    to the clip's own self-calibration if that does not register enough frames), else with
    ``intrinsics.camera`` and :func:`trust_intrinsics`. ``intrinsics["camera_source"]`` says which."""
    h, w = p.frames[0].shape[:2]
    ids = np.arange(len(p.frames))
    cfg, icfg = p.cfg, p.cfg.intrinsics
    fallback = None
    if shared is not None:
        spec = CameraSpec.from_dict(shared)
        try:
            model = reconstruct(p.graph, ids, w, h, spec, cfg.mapping, seed, export_dir, p.frames)
            if len(model.frame_ids) < p.need:
                raise InputError(f"registered {len(model.frame_ids)} of {len(p.frames)} frames (need {p.need})")
            info = {"prior": p.prior.to_dict(), "policy": icfg.policy, "reasons": [],
                    "suspect": False, "focal": float(model.K[0, 0]), "status": "shared",
                    "camera_source": "shared", "video": shared["video"],
                    "calibration_clips": list(shared["calibration_clips"])}
            return model, info
        except InputError as exc:
            fallback = (f"the shared camera of its video did not map it ({exc}); self-calibrated on its own")
            log.warning("%s: %s", p.clip.clip_id, fallback)
            if export_dir is not None:
                shutil.rmtree(export_dir, ignore_errors=True)
    camera = parse_camera(icfg.camera, w, h)
    model = reconstruct(p.graph, ids, w, h, camera, cfg.mapping, seed, export_dir, p.frames)
    model, info = trust_intrinsics(model, p.graph, camera, p.prior, icfg, cfg.mapping, seed, p.need, export_dir,
                                   p.frames)
    info["camera_source"] = "given" if camera.fixed else "per_clip"
    fc = icfg.focal_check
    if check_focal and fc.factors:
        info["focal_check"] = focal_check(p.graph, p.frames, p.need, fc, cfg.mapping, seed, p.clip.clip_id)
        if not camera.fixed and info["status"] == "self_calibrated" and len(model.dist):
            model, info = drop_confounded_distortion(p.graph, p.frames, p.need, model, info, fc, cfg.mapping, seed,
                                                     export_dir, p.clip.clip_id)
    if fallback is not None:
        info.update(camera_source="per_clip_fallback", video=shared["video"], reasons=[fallback, *info["reasons"]])
    return model, info


def _refine(model: SparseModel, p: SeedStage, eroded: np.ndarray, fixed: bool,
            export_dir: str | Path | None) -> tuple[SparseModel, dict | None]:
    from endomix.labels.sfm.refine import refine_model

    cfg = p.cfg
    return refine_model(model, p.frames, eroded, cfg.refine, fixed, export_dir, cfg.labels.threads, cfg.device)


def _complete(model: SparseModel, p: SeedStage, eroded: np.ndarray, fixed: bool,
              export_dir: str | Path | None) -> tuple[SparseModel, dict | None]:
    from endomix.labels.sfm.complete import complete_model

    cfg = p.cfg
    return complete_model(model, p.frames, eroded, cfg.complete, cfg.refine, cfg.labels, fixed, export_dir,
                          cfg.device)


def calibrate_clip(clip_path: str | Path, cfg: SfmConfig, seed: int = 0,
                   cache_dir: str | Path | None = None) -> dict[str, Any]:
    """Self-calibrate one clip for its video's shared camera: match, map with ``intrinsics.camera``,
    check the intrinsics (:func:`trust_intrinsics`), refine and complete the tracks (with
    ``refine_tracks``, ``complete_tracks``); no labels, no export. Returns what ranking needs (JSON):
    clip, status (an intrinsics status, or ``failed`` with ``reason``), registered share, mean
    reprojection error, 3D points, camera model, K, dist, focal and the prior."""
    from endomix.ingest.clips import load_clip

    cid = load_clip(clip_path).clip_id
    out: dict[str, Any] = {"clip": cid, "registered_ratio": 0.0, "mean_reprojection_error": float("inf"),
                           "points3D": 0}
    try:
        p = seed_stage(clip_path, cfg, cache_dir)
        model, info = map_clip(p, seed, None, None, check_focal=False)
        if len(model.frame_ids) < p.need:
            raise InputError(f"registered {len(model.frame_ids)} of {len(p.frames)} frames (need {p.need})")
        if info["status"] in CALIBRATED:
            # the clips are then mapped with this camera held fixed and refined with it fixed, so it
            # must be the refined one: refinement is what brings a self-calibrated focal close
            # (SimCol3D: +13.3% -> -0.7%), and completion where the seed's tracks are short
            # (SimCol3D, ALIKED+LightGlue: -5.45% -> -0.31%; docs/sfm.md)
            eroded = erode_mask(p.mask, cfg.mask_erode_px)
            if cfg.refine_tracks:
                model, _ = _refine(model, p, eroded, False, None)
            if cfg.complete_tracks:
                model, _ = _complete(model, p, eroded, False, None)
    except InputError as exc:
        return {**out, "status": "failed", "reason": str(exc), "mean_reprojection_error": None}
    return {**out, "status": info["status"], "reasons": info["reasons"],
            "registered_frames": int(len(model.frame_ids)), "frames_total": len(p.frames),
            "registered_ratio": len(model.frame_ids) / len(p.frames),
            "mean_reprojection_error": float(model.mean_reprojection_error), "points3D": int(len(model.points3D)),
            "model": model.camera_model, "K": model.K.tolist(), "dist": model.dist.tolist(),
            "focal": float(model.K[0, 0]), "prior": p.prior.to_dict()}


def reconstruct_clip(clip_path: str | Path, cfg: SfmConfig, seed: int = 0,
                     export_dir: str | Path | None = None,
                     rng: np.random.Generator | None = None,
                     cache_dir: str | Path | None = None,
                     shared: dict[str, Any] | None = None) -> ClipResult:
    """Run the SfM pipeline on one clip folder; raise InputError when it cannot be labelled.

    ``matching.matcher = "auto"`` is resolved for this machine first (logged, and recorded with its
    reason in the record's provenance). With ``cache_dir`` the seed features and matches are cached
    there. ``shared`` is the video's shared camera (``model``, ``K``, ``dist``, ``video``,
    ``calibration_clips``; docs/sfm.md "Shared camera"), mapped with its intrinsics held fixed.
    """
    p = seed_stage(clip_path, cfg, cache_dir)
    clip, cfg, frames, mask, graph, pairs, cache = p.clip, p.cfg, p.frames, p.mask, p.graph, p.pairs, p.cache
    t2 = time.perf_counter()
    model, intrinsics = map_clip(p, seed, export_dir, shared)
    need = p.need
    n_reg = len(model.frame_ids)
    if n_reg < need:
        raise InputError(f"SfM registered {n_reg} of {len(frames)} frames (need {need}: mapping.min_registered "
                         f"{cfg.mapping.min_registered}, mapping.min_registered_ratio "
                         f"{cfg.mapping.min_registered_ratio})")
    # refinement keeps the registered frames, so a clip that fails above is refused before it
    eroded = erode_mask(mask, cfg.mask_erode_px)
    refinement = completion = None
    # a camera held fixed in mapping (given, at the prior, the video's shared one) stays fixed
    fixed = intrinsics["status"] in FIXED
    t_map = time.perf_counter()
    if cfg.refine_tracks:
        model, refinement = _refine(model, p, eroded, fixed, export_dir)
    t_ref = time.perf_counter()
    if cfg.complete_tracks:
        model, completion = _complete(model, p, eroded, fixed, export_dir)
    if cfg.intrinsics.refine_principal_point and not fixed:
        model, intrinsics = refine_principal_point(model, frames, p.prior, intrinsics, cfg.intrinsics,
                                                   cfg.refine.ba_max_error_px, export_dir, clip.clip_id)
    t3 = time.perf_counter()
    labels = label_model(model, eroded, cfg.labels, seed, rng)
    t4 = time.perf_counter()
    if len(labels.pairs) == 0:
        raise InputError(f"SfM registered {n_reg} frames but no pair kept >= {cfg.labels.min_corr_per_pair} "
                         "correspondences after the visibility, occlusion and RANSAC checks")
    # Timings and cache hits are logged, never stored: the shard's bytes depend on the inputs only.
    seconds = {**p.seconds, "mapping": t_map - t2, "refinement": t_ref - t_map, "completion": t3 - t_ref,
               "labelling": t4 - t3}
    log.info("%s: %s; cache hits %s", clip.clip_id, ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items()),
             cache.hits if cache is not None else "-")
    quality = {
        "frames_total": len(frames),
        "registered_frames": n_reg,
        "registered_ratio": n_reg / len(frames),
        "points3D": int(len(model.points3D)),
        "mean_reprojection_error": model.mean_reprojection_error,
        "models_found": model.num_models,
        "mapping_attempts": model.mapping_attempts,
        "init_focal_factor": model.init_focal_factor,
        "sfm_pairs": int(len(pairs)),
        "seed_matches": graph.num_matches,
        "intrinsics": intrinsics,
        **({"track_refinement": refinement} if refinement is not None else {}),
        **({"track_completion": completion} if completion is not None else {}),
        **labels.stats,
    }
    camera = {"spec": cfg.intrinsics.camera, "model": model.camera_model,
              "colmap_params": model.camera_params.tolist(), "dist": model.dist.tolist(),
              "fixed": intrinsics["status"] in FIXED,
              "model_used": model.camera_model,
              "status": intrinsics["status"], "source": intrinsics["camera_source"], "mask": cfg.mask}
    if intrinsics["camera_source"] in ("shared", "per_clip_fallback"):
        camera.update(video=shared["video"], calibration_clips=list(shared["calibration_clips"]),
                      shared_K=shared["K"], shared_dist=shared["dist"])
    provenance = {
        "clip": {k: clip.meta.get(k) for k in ("clip_id", "source", "source_kind", "start_s", "end_s", "fps",
                                               "n_frames", "original_size", "size", "fov")},
        "source_frame_indices": [int(clip.source_frame_indices[i]) for i in model.frame_ids],
        "source_frame_numbers": ([int(clip.meta["source_frame_numbers"][i]) for i in model.frame_ids]
                                 if clip.meta.get("source_frame_numbers") else None),
        "frame_ids": "clip frame indices of the registered frames",
        "matcher": cfg.matching.matcher,
        "matcher_requested": p.requested,
        "matcher_choice": p.reason,
        "matcher_device": p.device,
        "matcher_config": getattr(p.matcher, "config", None),
        "camera": camera,
        # the nested config; refine_tracks and complete_tracks at its top, where `endomix audit` reads them
        "options": to_dict(cfg),
        "seed": int(seed),
    }
    rec = ClipRecord(
        clip_id=clip.clip_id,
        domain=cfg.domain,
        label_type="sfm",
        frames=[frames[i] for i in model.frame_ids],
        fov_masks=[mask] * n_reg,
        pairs=labels.pairs,
        correspondences=labels.correspondences,
        corr_quality=labels.quality,
        K=model.K,
        camera_model=model.camera_model,
        distortion=model.dist,
        cam_from_world=model.cam_from_world,
        frame_ids=model.frame_ids.astype(np.int64),
        source=str(clip.meta.get("source", "")),
        provenance=provenance,
        quality=quality,
    )
    return ClipResult(rec, model, labels, seconds, dict(cache.hits) if cache is not None else None)
