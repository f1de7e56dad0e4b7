"""Track completion: find each 3D point in the frames near its track where it was never detected.

SIFT detects a surface point in only some of the frames that see it: on the simulator a 150-frame
384 px colon clip keeps about 800 observations per frame of about 1,500 keypoints, and a point
seen near a later frame t is often not detected in an earlier frame s, where it was farther and
smaller. A label needs its point observed near both frames (``visibility_window``), so these points
give no long-gap labels, and points whose track is short keep a depth fixed by a short baseline
(the long-gap misses of docs/sfm.md, "Long gaps").

:func:`complete_tracks` projects every point into each registered frame within ``window`` frames of
its track's ends (only frames whose clip index is a multiple of ``frame_step``: a label needs an
observation within ``visibility_window`` of its frames, not in each one) where the point is usable
(in front, inside the eroded FOV, not occluded in that frame's sparse z-buffer:
:func:`endomix.labels.sfm.labels.frame_view`) and has no observation. The track's reference patch
(its middle observation, as in track refinement) is aligned there by the same affine ECC, started
from the affine map the reconstruction predicts; an alignment that ends at or above ``min_ncc``
correlation, within ``max_shift_px`` of the projection and inside the FOV becomes a new observation.
Bundle adjustment then runs with the longer tracks (``colmap.bundle_adjust``, which removes
observations it cannot explain), so the points' depths come from the longer baselines, and the
frames a point is labelled in are frames where its patch was found. It is COLMAP's track completion
done photometrically instead of by keypoint matching, with the patch alignment of Pixel-Perfect SfM
(Lindenberger et al., 2021).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from endomix.labels.sfm import colmap
from endomix.labels.sfm.align import align_many
from endomix.labels.sfm.colmap import SparseModel
from endomix.labels.sfm.config import CompleteConfig, LabelConfig, RefineConfig
from endomix.labels.sfm.refine import (
    RefineSettings,
    _prepare,
    affines_between,
    align_settings,
    point_neighbours,
    reference_observations,
    reference_patches,
    scaled_patch,
    trusted_many,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CompleteSettings:
    """Where and how strictly tracks are completed (from :class:`~endomix.labels.sfm.config.CompleteConfig`)."""

    window: int = 20            # frames beyond a track's first and last observation that are searched
    frame_step: int = 2         # only clip frames whose index is a multiple of this (CompleteConfig's)
    align: RefineSettings = RefineSettings(max_shift_px=3.0, min_ncc=0.85)


@dataclass
class CompletedTracks:
    """The model with the new observations merged into its tracks (sorted by point, then frame),
    not yet adjusted, and the stage's figures."""

    model: SparseModel
    stats: dict


def candidates(model: SparseModel, mask: np.ndarray, cfg: LabelConfig,
               window: int, frame_step: int = 1) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Per registered frame index: the points to look for there and their projections
    ``(frame index, point ids, xy)``: usable in the frame (:func:`labels.frame_view` with ``cfg``),
    not observed in it, and within ``window`` frames of the track's ends."""
    from endomix.labels.sfm.labels import frame_view, observed_near

    o = model.track_offsets
    tf = model.track_frames
    first = np.minimum.reduceat(tf, o[:-1]) if len(tf) else np.zeros(0, np.int64)
    last = np.maximum.reduceat(tf, o[:-1]) if len(tf) else np.zeros(0, np.int64)
    tp, n = model.track_point, len(model.points3D)
    out = []
    for i, fid in enumerate(model.frame_ids):
        if fid % frame_step:
            continue
        v = frame_view(model, i, mask, cfg)
        near = (first - window <= fid) & (fid <= last + window)
        ids = np.flatnonzero(v.usable & near & ~observed_near(tp, tf, n, int(fid), 0))
        if len(ids):
            out.append((i, ids, v.xy[ids]))
    return out


def complete_tracks(model: SparseModel, frames: dict[int, np.ndarray], mask: np.ndarray, cfg: LabelConfig,
                    s: CompleteSettings) -> CompletedTracks:
    """New observations of every point in the frames near its track (see the module docstring).

    ``frames`` maps clip frame index -> RGB frame (the registered ones); ``mask`` is the eroded FOV
    mask; ``cfg`` (the labels' config) gives the visibility and occlusion rules of :func:`candidates`.
    Every alignment depends on its candidate alone (the batched aligner, ``align.align_many``) and
    results are merged in order, so any thread count gives the same bytes.
    """
    a = s.align
    todo = candidates(model, mask, cfg, s.window, s.frame_step)
    n_cand = int(sum(len(ids) for _, ids, _ in todo))
    ref = reference_observations(model)
    ref_frame = model.track_frames[ref]
    ref_xy = model.track_xy[ref].astype(np.float64)
    gray = {int(f): _prepare(frames[int(f)], a) for f in model.frame_ids}
    patches = reference_patches(gray, ref_frame, ref_xy, a.patch_px)
    neighbours = point_neighbours(model, a.neighbours) if len(model.points3D) >= 4 else None
    if todo:
        pid = np.concatenate([ids for _, ids, _ in todo])
        fi = np.concatenate([np.full(len(ids), i) for i, ids, _ in todo])
        x0 = np.concatenate([xy for _, _, xy in todo]).astype(np.float64)
        A = affines_between(model, pid, np.searchsorted(model.frame_ids, ref_frame[pid]), fi, a.neighbours,
                            neighbours)
        fid = model.frame_ids[fi]
        new, cc = align_many(patches, pid, fid, A, x0, gray, align_settings(a), a.device,
                             a.threads, desc="complete tracks")
        ok = trusted_many(new, cc, x0, a, mask)
    else:
        pid = fid = np.zeros(0, np.int64)
        new = np.zeros((0, 2))
        ok = np.zeros(0, bool)
    add_p, add_f, add_xy = pid[ok].astype(np.int64), fid[ok].astype(np.int64), new[ok]
    pts = np.concatenate([model.track_point, add_p])
    frs = np.concatenate([model.track_frames, add_f])
    xys = np.concatenate([model.track_xy.astype(np.float64), add_xy])
    order = np.lexsort((frs, pts))
    offsets = np.concatenate([[0], np.cumsum(np.bincount(pts, minlength=len(model.points3D)))]).astype(np.int64)
    out = replace(model, track_offsets=offsets, track_frames=frs[order].astype(np.int64),
                  track_xy=xys[order].astype(np.float32))
    stats = {"candidates": n_cand, "added": int(len(add_p)),
             "observations_before": int(len(model.track_frames)), "observations_after": int(len(out.track_frames))}
    log.info("track completion: %d of %d candidate observations found (%d -> %d observations)",
             len(add_p), n_cand, stats["observations_before"], stats["observations_after"])
    return CompletedTracks(out, stats)


def complete_model(model: SparseModel, frames: list[np.ndarray], mask: np.ndarray, cfg: CompleteConfig,
                   refine: RefineConfig, labels: LabelConfig, fixed_intrinsics: bool, export_dir=None,
                   device: str = "auto") -> tuple[SparseModel, dict]:
    """The ``complete_tracks`` stage of build-sfm: complete every track, then bundle-adjust the model
    with the new observations (``colmap.bundle_adjust``: observations beyond ``refine.ba_max_error_px``
    removed). ``frames`` are indexed by clip frame index, ``mask`` is the eroded FOV mask. Track
    refinement's patch and bundle adjustment (``refine``) are used; ``labels`` gives the visibility and
    occlusion rules and the thread count; the alignments run on ``device``. Returns the adjusted model
    and the stage's figures."""
    patch = scaled_patch(refine.patch_px, max(model.width, model.height))
    s = CompleteSettings(window=cfg.window, frame_step=cfg.frame_step,
                         align=RefineSettings(patch_px=patch, max_shift_px=cfg.max_shift_px,
                                              min_ncc=cfg.min_ncc, eps=refine.ecc_eps, threads=labels.threads,
                                              device=device))
    res = complete_tracks(model, {int(f): frames[int(f)] for f in model.frame_ids}, mask, labels, s)
    out = colmap.bundle_adjust(res.model, res.model.track_xy, fixed_intrinsics, refine.ba_max_error_px,
                               export_dir=export_dir, frames=frames,
                               function_tolerance=refine.ba_function_tolerance)
    stats = {**res.stats, "observations_kept": int(len(out.track_frames)),
             "points_before": int(len(model.points3D)), "points_after": int(len(out.points3D)),
             "reprojection_error_before": float(model.mean_reprojection_error),
             "reprojection_error_after": float(out.mean_reprojection_error)}
    return out, stats
