"""Intrinsics you can trust: a focal prior from a plausible field of view, and the range checks.

Self-calibration from a forward-moving endoscope can go far wrong without any other sign: on real
sinus endoscopy a different FOV mask made COLMAP's focal length come out 8x too large at a normal
0.84 px reprojection error (issue 9). So the refined intrinsics of every clip are checked against a
prior (docs/sfm.md, "Intrinsics"):

- **focal**: the field of view across the FOV mask's width must lie in ``fov_deg`` (default
  60-170 degrees, what endoscopes have: rigid scopes about 70-90, flexible ones 110-170), i.e.
  ``f`` in ``[e / 2 / tan(max / 2), e / 2 / tan(min / 2)]`` for a mask ``e`` pixels wide;
- **aspect**: ``fy / fx`` within ``1 +- max_aspect_dev``;
- **principal point**: within ``max_principal_offset`` of the image size from the image centre;
- **distortion**: the model's distortion moves the FOV rim (radius ``e / 2`` from the principal
  point) by at most ``max_distortion`` of its radius, and outwards (pincushion, which endoscope
  optics do not have: they are barrel / fisheye) by at most ``max_pincushion``. On the simulator's
  pinhole camera SIMPLE_RADIAL trades focal against distortion: f 32% too long with k = 0.42, a rim
  pushed 52% outwards, at a normal reprojection error (docs/sfm.md, "Intrinsics").

The checks return the reasons a camera fails them. :func:`trust_intrinsics` acts on them (re-map
with SIMPLE_PINHOLE, or PINHOLE fixed at the prior, or flag), :func:`focal_check` asks whether a clip
determines its focal at all, :func:`drop_confounded_distortion` and :func:`refine_principal_point`
are the last steps of a self-calibrated camera, and :func:`record_intrinsics` puts every clip's camera
and its trust into the dataset's manifest. Their settings are the ``[build_sfm.intrinsics]`` table
(:class:`~endomix.labels.sfm.config.IntrinsicsConfig`); the re-mappings use ``[build_sfm.mapping]``.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from endomix.errors import InputError
from endomix.labels.sfm.colmap import CameraSpec, SparseModel, distort_normalized, reconstruct
from endomix.labels.sfm.config import FocalCheckConfig, IntrinsicsConfig, MappingConfig
from endomix.labels.sfm.fov_range import DEFAULT_FOV_DEG, parse_fov_range

__all__ = ["CALIBRATED", "DEFAULT_FOV_DEG", "FIXED", "FocalPrior", "IntrinsicsLimits", "check_intrinsics",
           "drop_confounded_distortion", "focal_check", "focal_prior", "intrinsics_limits", "parse_fov_range",
           "record_intrinsics", "refine_principal_point", "trust_intrinsics"]

log = logging.getLogger(__name__)

# intrinsics statuses whose camera was held fixed in mapping (and stays fixed in track refinement)
FIXED = ("given", "fixed_at_prior", "shared")
# the intrinsics statuses whose camera was refined from this clip's own matches and passed the
# prior's checks (docs/sfm.md, "Intrinsics"); fixed_at_prior and suspect cameras carry no
# calibration to share
CALIBRATED = ("self_calibrated", "remapped_pinhole", "pinhole_focal_check")


@dataclass(frozen=True)
class FocalPrior:
    """The focal lengths a field-of-view range allows for a FOV mask ``extent_px`` pixels wide."""

    extent_px: float
    fov_deg: tuple[float, float]

    @property
    def f_min(self) -> float:
        """Focal (px) of the widest allowed field of view."""
        return self.extent_px / 2.0 / np.tan(np.radians(self.fov_deg[1]) / 2.0)

    @property
    def f_max(self) -> float:
        """Focal (px) of the narrowest allowed field of view."""
        return self.extent_px / 2.0 / np.tan(np.radians(self.fov_deg[0]) / 2.0)

    @property
    def f_centre(self) -> float:
        """Focal (px) of the middle field of view, a starting guess when nothing else is known."""
        return self.extent_px / 2.0 / np.tan(np.radians(sum(self.fov_deg) / 2.0) / 2.0)

    def fov_of(self, f: float) -> float:
        """Field of view (degrees) across the mask for focal ``f``."""
        return float(np.degrees(2.0 * np.arctan(self.extent_px / 2.0 / f)))

    def to_dict(self) -> dict[str, float | list[float]]:
        return {"fov_deg": list(self.fov_deg), "extent_px": float(self.extent_px),
                "f_min": float(self.f_min), "f_max": float(self.f_max), "f_centre": float(self.f_centre)}


def focal_prior(mask: np.ndarray, fov_deg: tuple[float, float]) -> FocalPrior:
    """The prior for a clip: the FOV is measured across the mask's horizontal extent (full width if empty)."""
    cols = np.flatnonzero(np.asarray(mask, bool).any(axis=0))
    extent = float(cols[-1] - cols[0] + 1) if len(cols) else float(mask.shape[1])
    return FocalPrior(extent, tuple(fov_deg))  # type: ignore[arg-type]


@dataclass(frozen=True)
class IntrinsicsLimits:
    """How far refined intrinsics may go before a clip's camera is not trusted."""

    max_aspect_dev: float = 0.1
    max_principal_offset: float = 0.1
    max_distortion: float = 0.5
    max_pincushion: float = 0.1


def intrinsics_limits(cfg: IntrinsicsConfig) -> IntrinsicsLimits:
    """The limits of the ``[build_sfm.intrinsics]`` table."""
    return IntrinsicsLimits(cfg.max_aspect_dev, cfg.max_principal_offset, cfg.max_distortion, cfg.max_pincushion)


def check_intrinsics(K: np.ndarray, model: str, dist: np.ndarray, width: int, height: int,
                     prior: FocalPrior, limits: IntrinsicsLimits) -> list[str]:
    """Why the camera ``(K, model, dist)`` is implausible for this clip; empty when it is not."""
    reasons = []
    fx, fy = float(K[0, 0]), float(K[1, 1])
    if not prior.f_min <= fx <= prior.f_max:
        reasons.append(f"focal {fx:.1f} px (field of view {prior.fov_of(fx):.0f} deg across "
                       f"{prior.extent_px:.0f} px) is outside {prior.f_min:.1f}-{prior.f_max:.1f} px "
                       f"({prior.fov_deg[0]:g}-{prior.fov_deg[1]:g} deg)")
    if fx > 0 and abs(fy / fx - 1.0) > limits.max_aspect_dev:
        reasons.append(f"aspect fy/fx {fy / fx:.3f} is outside 1 +- {limits.max_aspect_dev:g}")
    off = max(abs(K[0, 2] - (width - 1) / 2.0) / width, abs(K[1, 2] - (height - 1) / 2.0) / height)
    if off > limits.max_principal_offset:
        reasons.append(f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) is {off:.0%} of the image from "
                       f"its centre (limit {limits.max_principal_offset:.0%})")
    dist = np.asarray(dist, np.float64)
    if len(dist) and fx > 0:
        r = prior.extent_px / 2.0 / fx  # normalised radius of the FOV rim
        c = np.array([r, 0.0, r / np.sqrt(2)])
        ud, vd = distort_normalized(c, c[[1, 0, 2]], model, dist)
        moved = (np.hypot(ud, vd) - r) / r  # > 0: the rim pushed outwards (pincushion)
        if not np.all(np.isfinite(moved)):
            reasons.append(f"distortion {model} {np.round(dist, 4).tolist()} is not finite at the FOV rim")
        elif np.max(np.abs(moved)) > limits.max_distortion or np.max(moved) > limits.max_pincushion:
            kind = "outwards (pincushion)" if np.max(moved) > 0 else "inwards (barrel)"
            reasons.append(f"distortion {model} {np.round(dist, 4).tolist()} moves the FOV rim {kind} by "
                           f"{np.max(np.abs(moved)):.0%} of its radius (limits: {limits.max_distortion:.0%}, "
                           f"outwards {limits.max_pincushion:.0%})")
    return reasons


def _kept(exp: Path | None, export_dir: str | Path | None) -> None:
    """A re-mapping's COLMAP export replaces the clip's (it is kept)."""
    if exp is not None:
        shutil.rmtree(export_dir, ignore_errors=True)
        exp.rename(export_dir)


def _beside(export_dir: str | Path | None, suffix: str) -> Path | None:
    """Where a re-mapping is exported until it is kept: next to the clip's export."""
    return None if export_dir is None else Path(export_dir).with_name(Path(export_dir).name + suffix)


def trust_intrinsics(model: SparseModel, graph: Any, camera: CameraSpec, prior: FocalPrior, cfg: IntrinsicsConfig,
                     mapping: MappingConfig, seed: int, need: int, export_dir: str | Path | None,
                     frames: list[np.ndarray] | None = None) -> tuple[SparseModel, dict[str, Any]]:
    """Check a self-calibrated camera against the prior; never keep an implausible one silently.

    Returns the model to label and the record stored as ``quality["intrinsics"]``: ``status`` is
    ``given`` (``--camera`` known intrinsics), ``self_calibrated`` (within the prior),
    ``remapped_pinhole`` (out of range; re-mapped with a SIMPLE_PINHOLE camera, focal refined from the
    prior's middle field of view, and that one is plausible), ``fixed_at_prior`` (re-mapped with
    PINHOLE intrinsics fixed at that focal and the image centre) or ``suspect`` (out of range and
    kept: ``policy = "flag"``, or no re-mapping worked); ``reasons`` says what was out of range and
    why each re-mapping was not kept. The re-mappings run with ``mapping`` (the clip's own mapping's
    settings).
    """
    w, h = model.width, model.height
    info: dict[str, Any] = {"prior": prior.to_dict(), "policy": cfg.policy, "reasons": [], "suspect": False}
    info["focal"] = float(model.K[0, 0])
    if camera.fixed:
        return model, {**info, "status": "given"}
    limits = intrinsics_limits(cfg)
    reasons = check_intrinsics(model.K, model.camera_model, model.dist, w, h, prior, limits)
    if not reasons:
        return model, {**info, "status": "self_calibrated"}
    first = {"model": model.camera_model, "K": model.K.tolist(), "dist": model.dist.tolist(),
             "registered_frames": int(len(model.frame_ids))}
    info.update(reasons=reasons, self_calibrated=first)
    log.warning("implausible self-calibration (%s)", "; ".join(reasons))
    if cfg.policy == "flag":
        return model, {**info, "status": "suspect", "suspect": True}
    # First a SIMPLE_PINHOLE camera (one focal, square pixels, no distortion to trade against the
    # focal) self-calibrated from the prior's middle focal; if that is implausible too, PINHOLE fixed
    # at that focal.
    fc = prior.f_centre
    K0 = np.array([[fc, 0.0, (w - 1) / 2.0], [0.0, fc, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    ids = np.arange(len(graph.keypoints))
    tries = [("remapped_pinhole", CameraSpec("SIMPLE_PINHOLE"),
              replace(mapping, init_focal_factor=fc / max(w, h), retry_focal_factors=())),
             ("fixed_at_prior", CameraSpec("PINHOLE", K0), mapping)]
    for status, spec, c in tries:
        # the COLMAP export is replaced only by a re-mapping that is kept
        exp = _beside(export_dir, f".{status}")
        try:
            m = reconstruct(graph, ids, w, h, spec, c, seed, exp, frames)  # frames: point colours
            again = [] if spec.fixed else check_intrinsics(m.K, m.camera_model, m.dist, w, h, prior, limits)
            if len(m.frame_ids) < need:
                again = [f"registered {len(m.frame_ids)} frames (need {need})"]
        except InputError as exc:
            again = [str(exc)]
        if not again:
            _kept(exp, export_dir)
            return m, {**info, "status": status, "focal": float(m.K[0, 0])}
        if exp is not None:
            shutil.rmtree(exp, ignore_errors=True)
        info["reasons"].append(f"{status}: " + "; ".join(again))
    return model, {**info, "status": "suspect", "suspect": True}


def check_frames(graph: Any, max_frames: int) -> np.ndarray:
    """The graph images the focal check maps: all of them when there are at most ``max_frames`` (or
    ``max_frames`` is 0), else every k-th, for the smallest k >= n / max_frames such that each step
    of k is a pair of the graph (the subset's chain stays connected: with the default SfM pairs, gaps
    1-3 and 5, 10, 15, 20, and ``max_frames`` 20, a 150-frame clip is checked on its 15 frames at gap
    10, a 35-frame one on its 18 at gap 2); all of them when no such k exists."""
    n = len(graph.keypoints)
    if not max_frames or n <= max_frames:
        return np.arange(n)
    pairs = {(int(a), int(b)) for a, b in np.sort(np.asarray(graph.pairs).reshape(-1, 2), axis=1)}
    for k in range(int(np.ceil(n / max_frames)), n // 3 + 1):
        ids = np.arange(0, n, k)
        if all((int(a), int(b)) in pairs for a, b in zip(ids[:-1], ids[1:], strict=True)):
            return ids
    return np.arange(n)


def focal_check(graph: Any, frames: list[np.ndarray], need: int, cfg: FocalCheckConfig, mapping: MappingConfig,
                seed: int, clip_id: str = "") -> dict[str, Any]:
    """Does the clip determine its focal? Map it again (mapping only, same matches and seed) with a
    SIMPLE_PINHOLE camera self-calibrated from each of ``cfg.factors`` x max(W, H), on the frames
    :func:`check_frames` picks (every frame of a clip of at most ``cfg.max_frames``).

    One focal, no distortion to trade it against, independent starts: on a clip that constrains the
    focal they agree (the simulator's 40-frame 256 px clip: 86.2-86.5 px from 1.2, 0.6 and 0.35, the
    truth 86.9; its 150-frame 384 px colon clip on 15 frames: 131.6 px three times, on 30: 131.4,
    every frame 130.5), on one that does not they scatter (a 35-frame real sinus clip: 152-941 px; docs/sfm.md,
    "Focal check"). Returns the focals of the attempts that registered enough frames (``need`` of the
    clip, in proportion on a subset), their median and ``spread`` (max / min - 1), ``determined``: at
    least two such attempts within ``cfg.max_spread``, and the ``frames`` checked. `endomix audit`
    compares the clip's final focal with ``median``.
    """
    h, w = frames[0].shape[:2]
    t0 = time.perf_counter()
    ids = check_frames(graph, cfg.max_frames)
    sub = graph if len(ids) == len(graph.keypoints) else graph.subgraph(ids)
    need = need if len(ids) == len(frames) else int(np.ceil(need * len(ids) / len(frames)))
    tries = []
    for factor in cfg.factors:
        c = replace(mapping, init_focal_factor=float(factor), retry_focal_factors=())
        try:
            m = reconstruct(sub, ids, w, h, CameraSpec("SIMPLE_PINHOLE"), c, seed)
            tries.append({"init_focal_factor": float(factor), "registered": int(len(m.frame_ids)),
                          "focal": float(m.K[0, 0]), "mean_reprojection_error": float(m.mean_reprojection_error),
                          "counted": bool(len(m.frame_ids) >= need)})
        except InputError as exc:
            tries.append({"init_focal_factor": float(factor), "registered": 0, "focal": None, "reason": str(exc),
                          "counted": False})
    f = np.array([t["focal"] for t in tries if t["counted"]])
    out: dict[str, Any] = {"model": "SIMPLE_PINHOLE", "attempts": tries, "max_spread": cfg.max_spread,
                           "frames": int(len(ids)), "frame_step": int(ids[1] - ids[0]) if len(ids) > 1 else 1,
                           "focals": f.tolist(), "median": float(np.median(f)) if len(f) else None,
                           "spread": float(f.max() / f.min() - 1.0) if len(f) >= 2 and f.min() > 0 else None}
    out["determined"] = bool(out["spread"] is not None and out["spread"] <= cfg.max_spread)
    log.info("%s: focal check (SIMPLE_PINHOLE from %s x max(W, H), %d of %d frames): %s px, %s (%.1f s)", clip_id,
             ", ".join(f"{x:g}" for x in cfg.factors), len(ids), len(frames),
             ", ".join(f"{x:.1f}" for x in f) or "none",
             "determined" if out["determined"] else "NOT determined by the clip", time.perf_counter() - t0)
    return out


def drop_confounded_distortion(graph: Any, frames: list[np.ndarray], need: int, model: SparseModel,
                               info: dict[str, Any], cfg: FocalCheckConfig, mapping: MappingConfig, seed: int,
                               export_dir: str | Path | None,
                               clip_id: str = "") -> tuple[SparseModel, dict[str, Any]]:
    """A self-calibrated distortion that only moves the focal: re-map with SIMPLE_PINHOLE.

    When the focal check (``info["focal_check"]``) agrees on a pinhole focal (``determined``) and the
    distorted camera's focal lies more than ``cfg.max_spread`` from it while the pinhole attempts
    reproject as well (mean error at most ``1 + max_spread`` times the distorted model's), the
    distortion parameter was traded against the focal rather than measured (a real sinus clip, already
    undistorted: SIMPLE_RADIAL 100 px with k = -0.06 against the pinhole's 121-128 px and the
    reference's 135; docs/sfm.md, "Focal check"). The clip is then mapped with SIMPLE_PINHOLE from
    the initial focal of the check's attempt nearest the median (the same mapping again: mapping is
    seeded; started from the median itself it diverged to 1432 px on that clip), status
    ``pinhole_focal_check``, its focal refined as usual.
    """
    chk = info["focal_check"]
    tol = cfg.max_spread
    if not chk["determined"] or abs(float(model.K[0, 0]) / chk["median"] - 1.0) <= tol:
        return model, info
    ok = [t for t in chk["attempts"] if t["counted"]]
    errs = [t["mean_reprojection_error"] for t in ok]
    if not errs or min(errs) > (1.0 + tol) * float(model.mean_reprojection_error):
        return model, info  # the distortion explains the data better: kept, and the audit flags the focal
    h, w = frames[0].shape[:2]
    # the check's own attempt nearest the median, mapped again (same factor and seed: the same model
    # when the check mapped every frame; on a subset, the clip mapped from the same start)
    pick = min(ok, key=lambda t: abs(t["focal"] - chk["median"]))
    c = replace(mapping, init_focal_factor=pick["init_focal_factor"], retry_focal_factors=())
    exp = _beside(export_dir, ".pinhole")
    why = (f"{model.camera_model} focal {model.K[0, 0]:.1f} px (distortion {np.round(model.dist, 4).tolist()}) is "
           f"{model.K[0, 0] / chk['median'] - 1:+.0%} from the focal check's {chk['median']:.1f} px at the same "
           f"reprojection error: distortion traded against the focal")
    try:
        m = reconstruct(graph, np.arange(len(frames)), w, h, CameraSpec("SIMPLE_PINHOLE"), c, seed, exp, frames)
    except InputError as exc:
        m, again = None, str(exc)
    else:
        again = "" if len(m.frame_ids) >= need else f"registered {len(m.frame_ids)} frames (need {need})"
        if not again and abs(float(m.K[0, 0]) / chk["median"] - 1.0) > tol:
            # a check on a subset of the frames, and the whole clip mapped from its start fell elsewhere
            again = f"its focal {m.K[0, 0]:.1f} px is not the check's either"
    if again:
        if exp is not None:
            shutil.rmtree(exp, ignore_errors=True)
        return model, {**info, "reasons": [*info["reasons"], f"{why}; SIMPLE_PINHOLE re-mapping not kept: {again}"]}
    _kept(exp, export_dir)
    log.warning("%s: %s; re-mapped with SIMPLE_PINHOLE: focal %.1f px", clip_id, why, m.K[0, 0])
    first = {"model": model.camera_model, "K": model.K.tolist(), "dist": model.dist.tolist(),
             "registered_frames": int(len(model.frame_ids))}
    return m, {**info, "status": "pinhole_focal_check", "focal": float(m.K[0, 0]), "self_calibrated": first,
               "reasons": [*info["reasons"], why]}


def refine_principal_point(model: SparseModel, frames: list[np.ndarray], prior: FocalPrior, info: dict[str, Any],
                           cfg: IntrinsicsConfig, ba_max_error_px: float, export_dir: str | Path | None,
                           clip_id: str = "") -> tuple[SparseModel, dict[str, Any]]:
    """``refine_principal_point``: bundle-adjust once more with the principal point free (observations
    beyond ``ba_max_error_px`` removed, as in track refinement); kept when the camera still passes the
    prior's checks (``max_principal_offset`` included)."""
    from endomix.labels.sfm.colmap import bundle_adjust

    exp = _beside(export_dir, ".pp")
    if exp is not None:
        shutil.rmtree(exp, ignore_errors=True)
        shutil.copytree(export_dir, exp, symlinks=True)
    m = bundle_adjust(model, model.track_xy, False, ba_max_error_px, export_dir=exp, frames=frames,
                      refine_principal_point=True)
    bad = check_intrinsics(m.K, m.camera_model, m.dist, m.width, m.height, prior, intrinsics_limits(cfg))
    rec = {"K_before": model.K.tolist(), "K_after": m.K.tolist(), "kept": not bad, "reasons": bad}
    if bad:
        if exp is not None:
            shutil.rmtree(exp, ignore_errors=True)
        return model, {**info, "principal_point": rec}
    _kept(exp, export_dir)
    log.info("%s: principal point refined: (%.1f, %.1f) -> (%.1f, %.1f), focal %.1f -> %.1f px", clip_id,
             model.K[0, 2], model.K[1, 2], m.K[0, 2], m.K[1, 2], model.K[0, 0], m.K[0, 0])
    return m, {**info, "focal": float(m.K[0, 0]), "principal_point": rec}


def record_intrinsics(out: Path, man: dict[str, Any]) -> dict[str, Any]:
    """Add each clip's camera and its trust (``quality["intrinsics"]``) to the manifest.

    ``manifest["intrinsics"][clip_id]`` holds status, suspect, focal (px), reasons and where the camera
    came from (``camera_source``: ``shared``, with ``video`` and ``calibration_clips``; ``per_clip``;
    ``per_clip_fallback``; ``given``); ``manifest["suspect_clips"]`` lists the clips whose camera is
    not trusted.
    """
    import json

    from endomix.shards.clips import iter_clip_meta
    from endomix.shards.format import MANIFEST_NAME

    cams: dict[str, Any] = {}
    for s in man["shards"]:
        for meta in iter_clip_meta(out / s["file"]):
            intr = meta.quality.get("intrinsics")
            if intr is None:
                continue
            cams[meta.clip_id] = {"status": intr["status"], "suspect": bool(intr["suspect"]),
                                  "focal": float(meta.K[0][0, 0]) if meta.K is not None else None,
                                  "reasons": intr["reasons"],
                                  # older shards predate the shared camera: each clip had its own
                                  "camera_source": intr.get("camera_source", "per_clip"),
                                  "video": intr.get("video"), "calibration_clips": intr.get("calibration_clips")}
    man = {**man, "intrinsics": cams, "suspect_clips": sorted(c for c, v in cams.items() if v["suspect"])}
    from endomix.paths import atomic_write

    atomic_write(out / MANIFEST_NAME, json.dumps(man, indent=2, sort_keys=True), out / (MANIFEST_NAME + ".tmp"))
    return man
