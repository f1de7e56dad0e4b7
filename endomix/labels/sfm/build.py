"""`build-sfm`: clips -> seed matches -> COLMAP -> back-projected labels -> shards.

``reconstruct_clip`` runs the whole per-clip pipeline and returns a :class:`ClipRecord` (or raises
:class:`InputError` with the reason, which the builder records as a failure). ``produce_sfm`` is the
builder's producer; ``build_sfm`` builds a dataset with one clip per shard, so an interrupted build
redoes only unfinished clips. Each reconstruction is also exported in COLMAP's format to
``DATASET/colmap/<clip_id>/``. Seed features and matches are cached per clip in hloc's layout under
``DATASET/cache/<clip_id>/`` (or ``cache_dir``), reused by re-runs with the same matcher settings and
removed when the clip's shard is complete unless ``keep_cache``.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.executors import ExecutorConfig
from endomix.features.matchers import choose_matcher, make_matcher, match_clip
from endomix.geometry import erode_mask
from endomix.labels.sfm.colmap import CameraSpec, SparseModel, parse_camera, reconstruct
from endomix.labels.sfm.config import LIGHTGLUE_MATCHERS, SfmConfig
from endomix.labels.sfm.intrinsics import FocalPrior, IntrinsicsLimits, check_intrinsics, focal_prior
from endomix.labels.sfm.labels import LabelResult, label_model
from endomix.labels.sfm.pairs import sfm_pairs
from endomix.labels.sfm.shared_camera import CALIBRATED
from endomix.shards.format import ClipRecord

log = logging.getLogger(__name__)

COLMAP_DIR = "colmap"
CACHE_DIR = "cache"
CAMERA_DIR = "camera"  # per-clip calibration results of the shared cameras (resumable)


@dataclass(frozen=True)
class ProducerConfig:
    """What the producer needs beyond the clip: the SfM config, where to export COLMAP models and cache."""

    sfm: SfmConfig
    colmap_dir: str | None = None
    cache_dir: str | None = None


@dataclass
class ClipResult:
    """The pieces of one clip's run, for tests and benchmarks."""

    record: ClipRecord
    model: SparseModel
    labels: LabelResult
    seconds: dict[str, float]
    cache_hits: dict[str, int] | None = None


def _device(cfg: SfmConfig) -> str:
    if cfg.matcher == "sift":
        return "cpu"
    from endomix.features.device import resolve_device

    return resolve_device(cfg.device)


def resolve_seed(cfg: SfmConfig) -> tuple[SfmConfig, str, str]:
    """The config with ``auto`` resolved for this machine, the reason, and the device it runs on."""
    from endomix.features.device import resolve_device

    chosen, reason = choose_matcher(cfg, resolve_device(cfg.device))
    return chosen, reason, _device(chosen)


def _cache_key(cfg: SfmConfig, clip, device: str) -> dict[str, Any]:
    """What decides a clip's seed matches: the matcher's settings, the device and the clip's bytes."""
    prefixes = {"sift": ("sift_",), "loftr": ("loftr_",), "endomatcher": ("endomatcher",)}.get(
        cfg.matcher, ("sift_", "lightglue_", "hybrid_") if "+" in cfg.matcher else ("lightglue_",))
    fields = {k: v for k, v in to_dict(cfg).items() if k.startswith(prefixes)}
    if cfg.matcher not in LIGHTGLUE_MATCHERS:
        # merged dense keypoints depend on the whole pair graph (LightGlue caches per pair instead)
        fields.update(window=cfg.window, long_gaps=list(cfg.long_gaps), max_gap=cfg.max_gap, cell_px=cfg.cell_px)
    return {"matcher": cfg.matcher, "weights": cfg.weights, "mask_erode_px": cfg.mask_erode_px,
            "device": device, "clip": clip.clip_id, "clip_sha256": clip_sha256(clip), **fields}


def clip_sha256(clip) -> str:
    """SHA-256 of a clip's ``clip.json``, FOV mask and first and last frames: a changed clip changes it."""
    h = hashlib.sha256((clip.path / "clip.json").read_bytes())
    for p in (clip.path / "fov_mask.png", clip.frame_path(0), clip.frame_path(clip.n_frames - 1)):
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


# intrinsics statuses whose camera was held fixed in mapping (and stays fixed in track refinement)
FIXED = ("given", "fixed_at_prior", "shared")


@dataclass
class SeedStage:
    """A clip's seed stage, loaded and seed-matched: frames, mask, prior, pair graph and seed matches."""

    clip: Any
    cfg: SfmConfig
    requested: str
    reason: str
    device: str
    frames: list[np.ndarray]
    mask: np.ndarray
    prior: FocalPrior
    pairs: list
    matcher: Any
    graph: Any
    cache: Any
    seconds: dict[str, float]

    @property
    def need(self) -> int:
        """Registered frames a model needs to be kept."""
        return max(self.cfg.min_registered, int(np.ceil(self.cfg.min_registered_ratio * len(self.frames))))


def seed_stage(clip_path: str | Path, cfg: SfmConfig, cache_dir: str | Path | None = None) -> SeedStage:
    """Load a clip, its FOV mask and focal prior, and seed-match its SfM pairs (cached in ``cache_dir``).

    The first half of :func:`reconstruct_clip`; :func:`prefetch_seed` runs it alone to fill the
    cache of the next clip while this one is mapped (``build_sfm`` with ``pipeline``).
    """
    from endomix.ingest.clips import load_clip

    clip = load_clip(clip_path)
    requested = cfg.matcher
    cfg, reason, device = resolve_seed(cfg)
    log.info("%s: seed matcher %s", clip.clip_id, reason)
    t0 = time.perf_counter()
    frames = [clip.read_frame(i) for i in range(clip.n_frames)]
    if len(frames) < cfg.min_registered:
        raise InputError(f"clip {clip.clip_id} has {len(frames)} frames; SfM needs at least "
                         f"{cfg.min_registered}")
    h, w = frames[0].shape[:2]
    if cfg.mask is not None:
        from endomix.ingest.fov import read_mask

        mask = read_mask(cfg.mask, w, h)
    else:
        mask = clip.fov_mask()
    if mask.shape != (h, w):
        raise InputError(f"clip {clip.clip_id}: fov_mask.png is {mask.shape[::-1]}, frames are {w}x{h}")
    parse_camera(cfg.camera, w, h)  # a bad --camera fails before the matching, not after it
    prior = focal_prior(mask, cfg.fov_deg)
    pairs = sfm_pairs(len(frames), cfg.window, cfg.long_gaps, cfg.max_gap, cfg.long_gap_step)
    matcher = make_matcher(cfg, device)
    cache = None
    if cache_dir is not None:
        from endomix.features.cache import FeatureCache

        cache = FeatureCache(cache_dir, _cache_key(cfg, clip, device))
    t1 = time.perf_counter()
    graph = match_clip(matcher, frames, [mask] * len(frames), pairs, cfg.cell_px, cfg.mask_erode_px, cache)
    t2 = time.perf_counter()
    log.info("%s: %d pairs, %d matches", clip.clip_id, len(pairs), graph.num_matches)
    return SeedStage(clip, cfg, requested, reason, device, frames, mask, prior, pairs, matcher, graph, cache,
                     {"load": t1 - t0, "matching": t2 - t1})


def _map(p: SeedStage, seed: int, export_dir: str | Path | None,
         shared: dict[str, Any] | None, check_focal: bool = True) -> tuple[SparseModel, dict[str, Any]]:
    """Map a prepared clip: with the video's shared camera held fixed when there is one (falling back
    to the clip's own self-calibration if that does not register enough frames), else with
    ``cfg.camera`` and :func:`trust_intrinsics`. ``intrinsics["camera_source"]`` says which."""
    h, w = p.frames[0].shape[:2]
    ids = np.arange(len(p.frames))
    fallback = None
    if shared is not None:
        from endomix.labels.sfm.shared_camera import camera_from_dict

        spec = camera_from_dict(shared)
        try:
            model = reconstruct(p.graph, ids, w, h, spec, p.cfg, seed, export_dir, p.frames)
            if len(model.frame_ids) < p.need:
                raise InputError(f"registered {len(model.frame_ids)} of {len(p.frames)} frames (need {p.need})")
            info = {"prior": p.prior.to_dict(), "policy": p.cfg.intrinsics_policy, "reasons": [],
                    "suspect": False, "focal": float(model.K[0, 0]), "status": "shared",
                    "camera_source": "shared", "video": shared["video"],
                    "calibration_clips": list(shared["calibration_clips"])}
            return model, info
        except InputError as exc:
            fallback = (f"the shared camera of its video did not map it ({exc}); self-calibrated on its own")
            log.warning("%s: %s", p.clip.clip_id, fallback)
            if export_dir is not None:
                shutil.rmtree(export_dir, ignore_errors=True)
    camera = parse_camera(p.cfg.camera, w, h)
    model = reconstruct(p.graph, ids, w, h, camera, p.cfg, seed, export_dir, p.frames)
    model, info = trust_intrinsics(model, p.graph, camera, p.prior, p.cfg, seed, p.need, export_dir, p.frames)
    info["camera_source"] = "given" if camera.fixed else "per_clip"
    if check_focal and p.cfg.focal_check_factors:
        info["focal_check"] = focal_check(p, seed)
        if not camera.fixed and info["status"] == "self_calibrated" and len(model.dist):
            model, info = _drop_confounded_distortion(p, model, info, seed, export_dir)
    if fallback is not None:
        info.update(camera_source="per_clip_fallback", video=shared["video"], reasons=[fallback, *info["reasons"]])
    return model, info


def _drop_confounded_distortion(p: SeedStage, model: SparseModel, info: dict[str, Any], seed: int,
                                export_dir: str | Path | None) -> tuple[SparseModel, dict[str, Any]]:
    """A self-calibrated distortion that only moves the focal: re-map with SIMPLE_PINHOLE.

    When the focal check agrees on a pinhole focal (``determined``) and the distorted camera's focal
    lies more than ``focal_check_max_spread`` from it while the pinhole attempts reproject as well
    (mean error at most ``1 + focal_check_max_spread`` times the distorted model's), the distortion
    parameter was traded against the focal rather than measured (a real sinus clip, already
    undistorted: SIMPLE_RADIAL 100 px with k = -0.06 against the pinhole's 121-128 px and the
    reference's 135; docs/sfm.md, "Focal check"). The clip is then mapped with SIMPLE_PINHOLE from
    the initial focal of the check's attempt nearest the median (the same mapping again: mapping is
    seeded; started from the median itself it diverged to 1432 px on that clip), status
    ``pinhole_focal_check``, its focal refined as usual.
    """
    chk = info["focal_check"]
    tol = p.cfg.focal_check_max_spread
    if not chk["determined"] or abs(float(model.K[0, 0]) / chk["median"] - 1.0) <= tol:
        return model, info
    errs = [t["mean_reprojection_error"] for t in chk["attempts"]
            if t["focal"] is not None and t["registered"] >= p.need]
    if not errs or min(errs) > (1.0 + tol) * float(model.mean_reprojection_error):
        return model, info  # the distortion explains the data better: kept, and the audit flags the focal
    h, w = p.frames[0].shape[:2]
    # the check's own attempt nearest the median, mapped again (same factor and seed: the same model)
    ok = [t for t in chk["attempts"] if t["focal"] is not None and t["registered"] >= p.need]
    pick = min(ok, key=lambda t: abs(t["focal"] - chk["median"]))
    c = replace(p.cfg, init_focal_factor=pick["init_focal_factor"], retry_focal_factors=())
    exp = None if export_dir is None else Path(export_dir).with_name(Path(export_dir).name + ".pinhole")
    why = (f"{model.camera_model} focal {model.K[0, 0]:.1f} px (distortion {np.round(model.dist, 4).tolist()}) is "
           f"{model.K[0, 0] / chk['median'] - 1:+.0%} from the focal check's {chk['median']:.1f} px at the same "
           f"reprojection error: distortion traded against the focal")
    try:
        m = reconstruct(p.graph, np.arange(len(p.frames)), w, h, CameraSpec("SIMPLE_PINHOLE"), c, seed, exp, p.frames)
    except InputError as exc:
        m, again = None, str(exc)
    else:
        again = "" if len(m.frame_ids) >= p.need else f"registered {len(m.frame_ids)} frames (need {p.need})"
    if again:
        if exp is not None:
            shutil.rmtree(exp, ignore_errors=True)
        return model, {**info, "reasons": [*info["reasons"], f"{why}; SIMPLE_PINHOLE re-mapping not kept: {again}"]}
    if exp is not None:
        shutil.rmtree(export_dir, ignore_errors=True)
        exp.rename(export_dir)
    log.warning("%s: %s; re-mapped with SIMPLE_PINHOLE: focal %.1f px", p.clip.clip_id, why, m.K[0, 0])
    first = {"model": model.camera_model, "K": model.K.tolist(), "dist": model.dist.tolist(),
             "registered_frames": int(len(model.frame_ids))}
    return m, {**info, "status": "pinhole_focal_check", "focal": float(m.K[0, 0]), "self_calibrated": first,
               "reasons": [*info["reasons"], why]}


def _refine_principal_point(model: SparseModel, p: SeedStage, info: dict[str, Any],
                            export_dir: str | Path | None) -> tuple[SparseModel, dict[str, Any]]:
    """``refine_principal_point``: bundle-adjust once more with the principal point free; kept when
    the camera still passes the prior's checks (``max_principal_offset`` included)."""
    from endomix.labels.sfm.colmap import bundle_adjust

    cfg = p.cfg
    exp = None if export_dir is None else Path(export_dir).with_name(Path(export_dir).name + ".pp")
    if exp is not None:
        shutil.rmtree(exp, ignore_errors=True)
        shutil.copytree(export_dir, exp, symlinks=True)
    m = bundle_adjust(model, model.track_xy, False, cfg.refine_ba_max_error_px, export_dir=exp, frames=p.frames,
                      refine_principal_point=True)
    limits = IntrinsicsLimits(cfg.max_aspect_dev, cfg.max_principal_offset, cfg.max_distortion, cfg.max_pincushion)
    bad = check_intrinsics(m.K, m.camera_model, m.dist, m.width, m.height, p.prior, limits)
    rec = {"K_before": model.K.tolist(), "K_after": m.K.tolist(), "kept": not bad, "reasons": bad}
    if bad:
        if exp is not None:
            shutil.rmtree(exp, ignore_errors=True)
        return model, {**info, "principal_point": rec}
    if exp is not None:
        shutil.rmtree(export_dir, ignore_errors=True)
        exp.rename(export_dir)
    log.info("%s: principal point refined: (%.1f, %.1f) -> (%.1f, %.1f), focal %.1f -> %.1f px", p.clip.clip_id,
             model.K[0, 2], model.K[1, 2], m.K[0, 2], m.K[1, 2], model.K[0, 0], m.K[0, 0])
    return m, {**info, "focal": float(m.K[0, 0]), "principal_point": rec}


def focal_check(p: SeedStage, seed: int) -> dict[str, Any]:
    """Does the clip determine its focal? Map it again (mapping only, same matches and seed) with a
    SIMPLE_PINHOLE camera self-calibrated from each of ``cfg.focal_check_factors`` x max(W, H).

    One focal, no distortion to trade it against, independent starts: on a clip that constrains the
    focal they agree (the simulator's 40-frame 256 px clip: 86.2-86.5 px from 1.2, 0.6 and 0.35, the
    truth 86.9), on one that does not they scatter (a 35-frame real sinus clip: 152-941 px; docs/sfm.md,
    "Focal check"). Returns the focals of the attempts that registered ``need`` frames, their median
    and ``spread`` (max / min - 1), and ``determined``: at least two such attempts within
    ``focal_check_max_spread``. `endomix audit` compares the clip's final focal with ``median``.
    """
    h, w = p.frames[0].shape[:2]
    cfg = p.cfg
    t0 = time.perf_counter()
    tries = []
    for factor in cfg.focal_check_factors:
        c = replace(cfg, init_focal_factor=float(factor), retry_focal_factors=())
        try:
            m = reconstruct(p.graph, np.arange(len(p.frames)), w, h, CameraSpec("SIMPLE_PINHOLE"), c, seed)
            tries.append({"init_focal_factor": float(factor), "registered": int(len(m.frame_ids)),
                          "focal": float(m.K[0, 0]), "mean_reprojection_error": float(m.mean_reprojection_error)})
        except InputError as exc:
            tries.append({"init_focal_factor": float(factor), "registered": 0, "focal": None, "reason": str(exc)})
    f = np.array([t["focal"] for t in tries if t["focal"] is not None and t["registered"] >= p.need])
    out: dict[str, Any] = {"model": "SIMPLE_PINHOLE", "attempts": tries, "max_spread": cfg.focal_check_max_spread,
                           "focals": f.tolist(), "median": float(np.median(f)) if len(f) else None,
                           "spread": float(f.max() / f.min() - 1.0) if len(f) >= 2 and f.min() > 0 else None}
    out["determined"] = bool(out["spread"] is not None and out["spread"] <= cfg.focal_check_max_spread)
    log.info("%s: focal check (SIMPLE_PINHOLE from %s x max(W, H)): %s px, %s (%.1f s)", p.clip.clip_id,
             ", ".join(f"{x:g}" for x in cfg.focal_check_factors), ", ".join(f"{x:.1f}" for x in f) or "none",
             "determined" if out["determined"] else "NOT determined by the clip", time.perf_counter() - t0)
    return out


def calibrate_clip(clip_path: str | Path, cfg: SfmConfig, seed: int = 0,
                   cache_dir: str | Path | None = None) -> dict[str, Any]:
    """Self-calibrate one clip for its video's shared camera: match, map with ``cfg.camera``, check the
    intrinsics (:func:`trust_intrinsics`), refine and complete the tracks (with ``cfg.refine_tracks``,
    ``cfg.complete_tracks``); no labels, no export. Returns what ranking needs (JSON):
    clip, status (an intrinsics status, or ``failed`` with ``reason``), registered share, mean
    reprojection error, 3D points, camera model, K, dist, focal and the prior."""
    from endomix.ingest.clips import load_clip

    cid = load_clip(clip_path).clip_id
    out: dict[str, Any] = {"clip": cid, "registered_ratio": 0.0, "mean_reprojection_error": float("inf"),
                           "points3D": 0}
    try:
        p = seed_stage(clip_path, cfg, cache_dir)
        model, info = _map(p, seed, None, None, check_focal=False)
        if len(model.frame_ids) < p.need:
            raise InputError(f"registered {len(model.frame_ids)} of {len(p.frames)} frames (need {p.need})")
        if info["status"] in CALIBRATED:
            # the clips are then mapped with this camera held fixed and refined with it fixed, so it
            # must be the refined one: refinement is what brings a self-calibrated focal close
            # (SimCol3D: +13.3% -> -0.7%), and completion where the seed's tracks are short
            # (SimCol3D, ALIKED+LightGlue: -5.45% -> -0.31%; docs/sfm.md)
            eroded = erode_mask(p.mask, cfg.mask_erode_px)
            if cfg.refine_tracks:
                from endomix.labels.sfm.refine import refine_model

                model, _ = refine_model(model, p.frames, eroded, cfg, False, None)
            if cfg.complete_tracks:
                from endomix.labels.sfm.complete import complete_model

                model, _ = complete_model(model, p.frames, eroded, cfg, False, None)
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

    ``matcher = "auto"`` is resolved for this machine first (logged, and recorded with its reason in
    the record's provenance). With ``cache_dir`` the seed features and matches are cached there.
    ``shared`` is the video's shared camera (``model``, ``K``, ``dist``, ``video``,
    ``calibration_clips``; docs/sfm.md "Shared camera"), mapped with its intrinsics held fixed.
    """
    p = seed_stage(clip_path, cfg, cache_dir)
    clip, cfg, frames, mask, graph, pairs, cache = p.clip, p.cfg, p.frames, p.mask, p.graph, p.pairs, p.cache
    t2 = time.perf_counter()
    model, intrinsics = _map(p, seed, export_dir, shared)
    need = p.need
    n_reg = len(model.frame_ids)
    if n_reg < need:
        raise InputError(f"SfM registered {n_reg} of {len(frames)} frames (need {need}: min_registered "
                         f"{cfg.min_registered}, min_registered_ratio {cfg.min_registered_ratio})")
    # refinement keeps the registered frames, so a clip that fails above is refused before it
    eroded = erode_mask(mask, cfg.mask_erode_px)
    refinement = completion = None
    # a camera held fixed in mapping (given, at the prior, the video's shared one) stays fixed
    fixed = intrinsics["status"] in FIXED
    t_map = time.perf_counter()
    if cfg.refine_tracks:
        from endomix.labels.sfm.refine import refine_model

        model, refinement = refine_model(model, frames, eroded, cfg, fixed, export_dir)
    t_ref = time.perf_counter()
    if cfg.complete_tracks:
        from endomix.labels.sfm.complete import complete_model

        model, completion = complete_model(model, frames, eroded, cfg, fixed, export_dir)
    if cfg.refine_principal_point and not fixed:
        model, intrinsics = _refine_principal_point(model, p, intrinsics, export_dir)
    t3 = time.perf_counter()
    labels = label_model(model, eroded, cfg, seed, rng)
    t4 = time.perf_counter()
    if len(labels.pairs) == 0:
        raise InputError(f"SfM registered {n_reg} frames but no pair kept >= {cfg.min_corr_per_pair} "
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
    camera = {"spec": cfg.camera, "model": model.camera_model,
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
        "matcher": cfg.matcher,
        "matcher_requested": p.requested,
        "matcher_choice": p.reason,
        "matcher_device": p.device,
        "matcher_config": getattr(p.matcher, "config", None),
        "camera": camera,
        "options": to_dict(cfg),
        "seed": int(seed),
    }
    mask_list = [mask] * n_reg
    rec = ClipRecord(
        clip_id=clip.clip_id,
        domain=cfg.domain,
        label_type="sfm",
        frames=[frames[i] for i in model.frame_ids],
        fov_masks=mask_list,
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


def trust_intrinsics(model: SparseModel, graph: Any, camera: CameraSpec, prior: FocalPrior, cfg: SfmConfig,
                     seed: int, need: int, export_dir: str | Path | None,
                     frames: list[np.ndarray] | None = None) -> tuple[SparseModel, dict[str, Any]]:
    """Check a self-calibrated camera against the prior; never keep an implausible one silently.

    Returns the model to label and the record stored as ``quality["intrinsics"]``: ``status`` is
    ``given`` (``--camera`` known intrinsics), ``self_calibrated`` (within the prior),
    ``remapped_pinhole`` (out of range; re-mapped with a SIMPLE_PINHOLE camera, focal refined from the
    prior's middle field of view, and that one is plausible), ``fixed_at_prior`` (re-mapped with
    PINHOLE intrinsics fixed at that focal and the image centre) or ``suspect`` (out of range and
    kept: ``intrinsics_policy = "flag"``, or no re-mapping worked); ``reasons`` says what was out of
    range and why each re-mapping was not kept.
    """
    w, h = model.width, model.height
    info: dict[str, Any] = {"prior": prior.to_dict(), "policy": cfg.intrinsics_policy, "reasons": [],
                            "suspect": False}
    info["focal"] = float(model.K[0, 0])
    if camera.fixed:
        return model, {**info, "status": "given"}
    limits = IntrinsicsLimits(cfg.max_aspect_dev, cfg.max_principal_offset, cfg.max_distortion,
                              cfg.max_pincushion)
    reasons = check_intrinsics(model.K, model.camera_model, model.dist, w, h, prior, limits)
    if not reasons:
        return model, {**info, "status": "self_calibrated"}
    first = {"model": model.camera_model, "K": model.K.tolist(), "dist": model.dist.tolist(),
             "registered_frames": int(len(model.frame_ids))}
    info.update(reasons=reasons, self_calibrated=first)
    log.warning("implausible self-calibration (%s)", "; ".join(reasons))
    if cfg.intrinsics_policy == "flag":
        return model, {**info, "status": "suspect", "suspect": True}
    # First a SIMPLE_PINHOLE camera (one focal, square pixels, no distortion to trade against the
    # focal) self-calibrated from the prior's middle focal; if that is implausible too, PINHOLE fixed
    # at that focal.
    fc = prior.f_centre
    K0 = np.array([[fc, 0.0, (w - 1) / 2.0], [0.0, fc, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    ids = np.arange(len(graph.keypoints))
    tries = [("remapped_pinhole", CameraSpec("SIMPLE_PINHOLE"),
              replace(cfg, init_focal_factor=fc / max(w, h), retry_focal_factors=())),
             ("fixed_at_prior", CameraSpec("PINHOLE", K0), cfg)]
    for status, spec, c in tries:
        # the COLMAP export is replaced only by a re-mapping that is kept
        exp = None if export_dir is None else Path(export_dir).with_name(Path(export_dir).name + f".{status}")
        try:
            m = reconstruct(graph, ids, w, h, spec, c, seed, exp, frames)  # frames: point colours
            again = [] if spec.fixed else check_intrinsics(m.K, m.camera_model, m.dist, w, h, prior, limits)
            if len(m.frame_ids) < need:
                again = [f"registered {len(m.frame_ids)} frames (need {need})"]
        except InputError as exc:
            again = [str(exc)]
        if not again:
            if exp is not None:
                shutil.rmtree(export_dir, ignore_errors=True)
                exp.rename(export_dir)
            return m, {**info, "status": status, "focal": float(m.K[0, 0])}
        if exp is not None:
            shutil.rmtree(exp, ignore_errors=True)
        info["reasons"].append(f"{status}: " + "; ".join(again))
    return model, {**info, "status": "suspect", "suspect": True}


def produce_sfm(unit: dict[str, Any], rng: np.random.Generator, config: ProducerConfig) -> list[ClipRecord]:
    """The builder's producer: one clip folder in, one ClipRecord out (or InputError with the reason)."""
    seed = int(rng.integers(0, 2**31 - 1))
    export = None
    if config.colmap_dir is not None and config.sfm.export_colmap:
        export = Path(config.colmap_dir) / f".{unit['id']}.tmp"
        shutil.rmtree(export, ignore_errors=True)
    cache = Path(config.cache_dir) / unit["id"] if config.cache_dir is not None else None
    try:
        res = reconstruct_clip(unit["path"], config.sfm, seed, export, rng, cache, unit.get("camera"))
    except BaseException:
        if export is not None:
            shutil.rmtree(export, ignore_errors=True)
        raise
    if export is not None:
        final = Path(config.colmap_dir) / unit["id"]
        # COLMAP's image_path for this model: the clip's own frames (names match the database's),
        # linked by a relative path so the dataset and the clips can move together.
        (export / "images").symlink_to(os.path.relpath(Path(unit["path"]) / "frames", final))
        shutil.rmtree(final, ignore_errors=True)
        export.rename(final)
    return [res.record]


def prefetch_seed(unit: dict[str, Any], config: ProducerConfig) -> None:
    """The pipelined build's prepare stage: match one clip into its seed cache, nothing else.

    :func:`produce_sfm` then reads the matches back from the cache (the same graph), so the
    matching of clip ``i+1`` runs in a side process while clip ``i`` is mapped and labelled.
    """
    if config.cache_dir is not None:
        seed_stage(unit["path"], config.sfm, Path(config.cache_dir) / unit["id"])


def build_sfm(clips: list[str | Path], out: str | Path, cfg: SfmConfig,
              executor: ExecutorConfig | None = None, cache_dir: str | Path | None = None,
              keep_cache: bool = False, use_cache: bool = True) -> dict[str, Any]:
    """Build an SfM-labelled dataset from clip folders or clips roots; returns the manifest.

    The output folder is locked before any work (clipping, calibration, matching): a second build
    into it is refused at once, not after redoing the work against the first one's live cache.
    """
    from endomix.locking import LOCK_NAME, output_lock

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder; choose another path")
    created = not out.exists()
    with output_lock(out):
        try:
            return _build_sfm(clips, out, cfg, executor, cache_dir, keep_cache, use_cache)
        except BaseException:
            # a folder this run created and left empty (bad inputs) is not left behind, lock file and all
            if created and [p.name for p in out.iterdir()] == [LOCK_NAME]:
                (out / LOCK_NAME).unlink()
                out.rmdir()
            raise


def _build_sfm(clips: list[str | Path], out: Path, cfg: SfmConfig, executor: ExecutorConfig | None,
               cache_dir: str | Path | None, keep_cache: bool, use_cache: bool) -> dict[str, Any]:
    """:func:`build_sfm` under its output lock.

    ``matcher = "auto"`` is resolved once for this machine (logged; the choice and its reason go to
    the manifest's ``seed_matcher``). Seed caches live in ``cache_dir`` (default ``OUT/cache``), one
    folder per clip, and are removed when the clip's shard is complete unless ``keep_cache``.
    ``executor.pipeline`` matches the next clip(s) into their caches in ``workers - 1`` side
    processes while this one is mapped; it needs the cache, and writes the same bytes.
    """
    from endomix.ingest.clips import find_clips, load_clip
    from endomix.shards.builder import BuildSpec, build_dataset

    paths = find_clips(clips_from_raw(clips, Path(out), cfg.mask))
    units, loaded = [], []
    for p in paths:
        c = load_clip(p)
        loaded.append(c)
        units.append({"id": c.clip_id, "path": str(Path(p).resolve())})
    ids = [u["id"] for u in units]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise InputError(f"clip id {dup!r} appears twice in the inputs; pass each clip once")
    requested = cfg.matcher
    cfg, reason, device = resolve_seed(cfg)
    log.info("seed matcher: %s", reason)
    # Fail before starting workers when the seed cannot run at all (one line, with the fix).
    if cfg.matcher == "loftr":
        from endomix.features.loftr import load_loftr

        load_loftr(cfg.weights, cfg.loftr_allow_random, cfg.loftr_download, cfg.loftr_min_conf, cfg.seed)
    elif cfg.matcher in LIGHTGLUE_MATCHERS or "+" in cfg.matcher:
        from endomix.weights import resolve

        resolve(cfg.matcher.split("+")[-1], cfg.weights)
    ex = executor or ExecutorConfig()
    if ex.pipeline and not use_cache:
        raise InputError("--pipeline hands the seed matches over through the seed cache: build with the "
                         "cache (the default) or without --pipeline")
    if ex.num_gpus_per_task == 0 and device == "cuda":
        ex = replace(ex, num_gpus_per_task=1.0)
    out = Path(out)
    spec = BuildSpec(command="build-sfm", config=to_dict(cfg), seed=cfg.seed, units_per_shard=1,
                     encoding="png")
    colmap_dir = str((out / COLMAP_DIR).resolve()) if cfg.export_colmap else None
    cache_root = Path(cache_dir) if cache_dir is not None else out / CACHE_DIR
    producer = ProducerConfig(cfg, colmap_dir, str(cache_root.resolve()) if use_cache else None)
    seed_info = {"requested": requested, "chosen": cfg.matcher, "reason": reason, "device": device}
    _refuse_other_build(out, spec)
    shared = share_cameras(loaded, units, cfg, out / CAMERA_DIR, producer.cache_dir, ex)
    man = build_dataset(out, units, produce_sfm, producer, spec, ex,
                        extra_manifest={"seed_matcher": seed_info, "shared_cameras": shared},
                        prepare=prefetch_seed, locked=True)
    man = record_intrinsics(out, man)
    if use_cache and not keep_cache:
        from endomix.features.cache import remove

        # build_dataset returns once every shard is complete (one clip per shard, failures included)
        if len(man["shards"]) == len(units):
            for u in units:
                remove(cache_root / u["id"])
    return man


def _unit_seed(seed: int, index: int) -> int:
    """The mapping seed ``produce_sfm`` draws for unit ``index`` (the first draw of its generator)."""
    from endomix.shards.builder import unit_rng

    return int(unit_rng(seed, index).integers(0, 2**31 - 1))


def calibrate_unit(unit: dict[str, Any], index: int, cfg: SfmConfig, cache_dir: str | None,
                   store_dir: str) -> dict[str, Any]:
    """:func:`calibrate_clip` of one work unit with the seed its build would map it with, stored in
    ``store_dir/<clip_id>.json`` and reused while the options, the clip and the seed are the same.
    Top-level so that it pickles into workers and Ray tasks."""
    from endomix.ingest.clips import load_clip
    from endomix.labels.sfm.shared_camera import calibration_key, load_result, save_result

    seed = _unit_seed(cfg.seed, index)
    key = calibration_key(to_dict(cfg), clip_sha256(load_clip(unit["path"])), seed)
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
                  cache_dir: str | None, executor: ExecutorConfig) -> list[dict[str, Any]]:
    """One camera per source video (docs/sfm.md, "Shared camera"); returns the manifest's record.

    With ``shared_camera`` and a camera model to estimate (not known intrinsics), the clips are
    grouped by video; in each group of two or more, up to ``shared_camera_candidates`` clips are
    self-calibrated, ranked (registered share, mean reprojection error, 3D points) and the median
    intrinsics of the best ``shared_camera_clips`` trusted ones are set as ``unit["camera"]`` of every
    clip of the group, which the producer then maps with those intrinsics fixed. The units, camera
    included, are the build's key: a resumed build whose shared camera came out different is
    refused, never mixed.
    """
    from endomix.executors import run_jobs
    from endomix.labels.sfm.config import CAMERA_MODELS
    from endomix.labels.sfm.shared_camera import (
        camera_to_dict,
        candidates,
        combine,
        eligible,
        group_by_video,
        rank_key,
    )

    if not cfg.shared_camera or cfg.camera not in CAMERA_MODELS:
        return []
    groups = [g for g in group_by_video(clips) if len(g.clip_ids) >= 2]
    if not groups:
        return []
    index = {u["id"]: i for i, u in enumerate(units)}
    todo = [(g, candidates(g.clip_ids, cfg.shared_camera_candidates)) for g in groups]
    jobs = [(units[index[c]], index[c], cfg, cache_dir, str(store_dir)) for _, cands in todo for c in cands]
    log.info("shared camera: self-calibrating %d clip(s) of %d video(s)", len(jobs), len(groups))
    results = {r["clip"]: r for r in run_jobs(calibrate_unit, jobs, executor, desc="build-sfm calibration")}
    records = []
    for g, cands in todo:
        ranked = sorted((results[c] for c in cands if eligible(results[c], cfg.camera)), key=rank_key)
        best = ranked[:cfg.shared_camera_clips]
        rec: dict[str, Any] = {**g.to_dict(), "candidates": [results[c] for c in cands],
                               "ranking": [r["clip"] for r in ranked],
                               "calibration_clips": [r["clip"] for r in best], "camera": None, "reason": None}
        if not best:
            rec["reason"] = ("no candidate clip self-calibrated within the prior; each clip of this video "
                             "keeps its own camera")
            log.warning("shared camera of %s: %s", g.video, rec["reason"])
            records.append(rec)
            continue
        spec = combine(best, cfg.camera)
        rec["camera"] = camera_to_dict(spec)
        log.info("shared camera of %s: f = %.2f px, median of %s", g.video, spec.K[0, 0],
                 ", ".join(rec["calibration_clips"]))
        for c in g.clip_ids:
            units[index[c]]["camera"] = {**rec["camera"], "video": g.video,
                                         "calibration_clips": rec["calibration_clips"]}
        records.append(rec)
    return records


def _refuse_other_build(out: Path, spec: Any) -> None:
    """Refuse an output folder built with other settings before calibrating (build_dataset would,
    but only after the calibration's mapping)."""
    import json

    from endomix.shards.builder import BUILD_KEY_NAME

    try:
        old = json.loads((out / BUILD_KEY_NAME).read_text())
    except (OSError, ValueError):
        return
    if isinstance(old, dict) and old.get("config") != json.loads(json.dumps(spec.config, default=str)):
        raise InputError(f"{out} holds a build with different inputs or settings; use a new --out "
                         "folder or delete this one")


def clips_from_raw(inputs: list[str | Path], out: Path, mask: str | None = None) -> list[str | Path]:
    """Inputs as clip folders or clips roots: a video or an image folder is clipped first (with the
    known FOV ``mask`` as its clips' ``fov_mask.png`` when one is given).

    A video is cut into clips of the default length (``endomix clip``'s defaults, the tail kept); an
    image folder becomes one clip of all its frames (one sequence; docs/clips.md "Image folders").
    The clips go to ``OUT/clips/`` (resumable like any ``endomix clip`` run).
    """
    from endomix.ingest.clips import ClipConfig, make_clips
    from endomix.ingest.decode import VIDEO_EXTS, frame_files

    out_list: list[str | Path] = []
    for raw in inputs:
        p = Path(raw)
        is_clip = (p / "clip.json").is_file() or (p / "clips.json").is_file()
        if is_clip or (p.is_dir() and any((c / "clip.json").is_file() for c in p.iterdir() if c.is_dir())):
            out_list.append(p)
            continue
        if p.is_file() and p.suffix.lower() in VIDEO_EXTS:
            cfg = ClipConfig(keep_tail=True, mask=mask)
        elif p.is_dir() and (n := len(frame_files(p).frames)):
            cfg = ClipConfig(seconds=n / ClipConfig.fps, keep_tail=True, mask=mask)
        else:
            out_list.append(p)  # find_clips says what is wrong with it
            continue
        rep = make_clips([p], out / "clips", cfg, command="build-sfm")
        if rep.failures:
            raise InputError(f"{p}: could not cut it into clips: {rep.failures[0]['error']}")
        out_list.extend(out / "clips" / c for c in rep.clips)
        log.info("%s: %d clip(s) in %s (%s)", p, len(rep.clips), out / "clips",
                 "one sequence" if p.is_dir() else f"{cfg.seconds:g} s each")
    return out_list


def record_intrinsics(out: Path, man: dict[str, Any]) -> dict[str, Any]:
    """Add each clip's camera and its trust (``quality["intrinsics"]``) to the manifest.

    ``manifest["intrinsics"][clip_id]`` holds status, suspect, focal (px), reasons and where the camera
    came from (``camera_source``: ``shared``, with ``video`` and ``calibration_clips``; ``per_clip``;
    ``per_clip_fallback``; ``given``); ``manifest["suspect_clips"]`` lists the clips whose camera is
    not trusted.
    """
    import json

    from endomix.shards.format import MANIFEST_NAME
    from endomix.shards.reader import open_shard

    cams: dict[str, Any] = {}
    for s in man["shards"]:
        with open_shard(out / s["file"]) as f:
            for cid in f["clips"]:
                g = f["clips"][cid]
                intr = json.loads(g.attrs.get("quality", "{}")).get("intrinsics")
                if intr is None:
                    continue
                cams[cid] = {"status": intr["status"], "suspect": bool(intr["suspect"]),
                             "focal": float(g["K"][0][0, 0]) if "K" in g else None, "reasons": intr["reasons"],
                             # older shards predate the shared camera: each clip had its own
                             "camera_source": intr.get("camera_source", "per_clip"),
                             "video": intr.get("video"), "calibration_clips": intr.get("calibration_clips")}
    man = {**man, "intrinsics": cams, "suspect_clips": sorted(c for c, v in cams.items() if v["suspect"])}
    from endomix.paths import atomic_write

    atomic_write(out / MANIFEST_NAME, json.dumps(man, indent=2, sort_keys=True), out / (MANIFEST_NAME + ".tmp"))
    return man
