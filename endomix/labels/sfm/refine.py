"""Track refinement: every observation of a 3D point aligned to one reference patch (docs/sfm.md, "Long gaps").

A SIFT keypoint sits at a blob's centre at the scale it was found at; on the simulator the same
track's keypoints do not mark the same surface point from frame to frame: against the ground
truth, an observation transferred to the track's observation ``g`` frames later misses it by a
median 0.34 px at g = 1 and 1.1 px at g = 15 (colon, seed 21), and the error is coherent along the
track, so bundle adjustment cannot average it away and the triangulated point has a wrong depth.
Labels at long gaps inherit that depth error (docs/sfm.md, "Long gaps: where the error comes from").

:func:`refine_tracks` re-localises every observation of a track against the track's reference
observation (the middle one of the track, by frame): the reference's patch is aligned to the
other frame by an affine ECC (``cv2.findTransformECC``: zero-mean normalised correlation, so the
moving endoscope light's gain and offset do not bias it) started from the affine map that the
reconstruction predicts there (fitted to the projections of the point's nearest 3D neighbours). The
aligned position of the reference's centre becomes the observation. An alignment that fails, ends
below ``refine.min_ncc`` correlation or moves the observation more than ``refine.max_shift_px``
keeps the original observation. All observations of a track then mark the reference's surface
point, the patch-based analogue of Pixel-Perfect SfM's featuremetric keypoint adjustment (Lindenberger
et al., 2021). The caller re-runs bundle adjustment with the refined observations
(``colmap.bundle_adjust``).

The alignments run batched, every observation of a frame at once (``align.align_many``, on CUDA
when present); :func:`align_patch`, one ``cv2.findTransformECC`` call, is the reference it is tested
against (tests/test_align.py).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from endomix.geometry import transform
from endomix.labels.sfm import colmap
from endomix.labels.sfm.align import AlignSettings, align_many
from endomix.labels.sfm.colmap import SparseModel
from endomix.labels.sfm.config import RefineConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefineSettings:
    """How observations are aligned (from :class:`~endomix.labels.sfm.config.RefineConfig`)."""

    patch_px: int = 17          # odd side of the reference patch
    neighbours: int = 12        # 3D neighbours whose projections give the initial affine map
    max_shift_px: float = 3.0   # larger moves are not trusted: the original observation is kept
    min_ncc: float = 0.8        # ECC correlation below this: the original observation is kept
    iterations: int = 50
    # stop once the correlation changes by less than this (OpenCV's criterion and its usual value;
    # the build passes refine.ecc_eps)
    eps: float = 1e-4
    blur_sigma: float = 1.0     # Gaussian blur of the frames before aligning (noise, aliasing)
    threads: int = 2            # alignments run in this many threads (same result as 1)
    device: str = "auto"        # the batched aligner's torch device: "auto" is CUDA when present


def reference_observations(model: SparseModel) -> np.ndarray:
    """(P,) the index into ``model.track_xy`` of each point's reference: its track's middle element
    (tracks are sorted by frame), so the viewpoint change to the farthest observation is smallest."""
    o = model.track_offsets
    return o[:-1] + (o[1:] - o[:-1]) // 2


def point_neighbours(model: SparseModel, k: int) -> np.ndarray:
    """(P, k+1) every 3D point and its ``k`` nearest 3D neighbours (fewer when the model is small)."""
    return cKDTree(model.points3D).query(model.points3D, k=min(k, len(model.points3D) - 1) + 1)[1]


def predicted_affines(model: SparseModel, ref: np.ndarray, k: int) -> np.ndarray:
    """(L,2,2) the linear part of the map from the reference frame to each observation's frame near
    the point (:func:`affines_between` for every observation of ``model.track_xy``)."""
    fi = np.searchsorted(model.frame_ids, model.track_frames)  # registered-frame index of every observation
    return affines_between(model, model.track_point, fi[ref][model.track_point], fi, k)


def affines_between(model: SparseModel, points: np.ndarray, src: np.ndarray, dst: np.ndarray, k: int,
                    neighbours: np.ndarray | None = None) -> np.ndarray:
    """(N,2,2) the linear part of the map from registered frame ``src[i]`` to ``dst[i]`` near point
    ``points[i]``, fitted (least squares) to the projections of the point and its ``k`` nearest 3D
    neighbours; the identity where the fit is degenerate or flips or collapses the patch."""
    n = len(model.points3D)
    N = len(points)
    A = np.tile(np.eye(2), (N, 1, 1))
    if n < 4 or N == 0:
        return A
    if neighbours is None:
        neighbours = point_neighbours(model, k)
    nb = neighbours[points]
    k = nb.shape[1] - 1
    # project point + neighbours into every frame that needs them, one frame at a time
    proj = np.full((N, k + 1, 2), np.nan)
    proj_src = np.full((N, k + 1, 2), np.nan)
    for which, out in ((dst, proj), (src, proj_src)):
        for f in np.unique(which):
            sel = np.flatnonzero(which == f)
            pts = model.points3D[nb[sel]].reshape(-1, 3)
            pc = transform(model.cam_from_world[f], pts)
            xy, z = colmap.project(pc, model.camera_model, model.K, model.dist)
            xy[z <= 1e-9] = np.nan
            out[sel] = xy.reshape(len(sel), k + 1, 2)
    a = proj_src[:, 1:] - proj_src[:, :1]
    b = proj[:, 1:] - proj[:, :1]
    ok = np.isfinite(a).all(axis=2) & np.isfinite(b).all(axis=2)
    a = np.where(ok[..., None], a, 0.0)
    b = np.where(ok[..., None], b, 0.0)
    StS = np.einsum("lki,lkj->lij", a, a)
    StD = np.einsum("lki,lkj->lij", a, b)
    good = (ok.sum(axis=1) >= 3) & (np.linalg.det(StS) > 1e-6)
    A[good] = np.transpose(np.linalg.solve(StS[good], StD[good]), (0, 2, 1))
    # a fit that flips or collapses the patch is no starting point; ECC starts from the identity
    det = np.linalg.det(A)
    A[(det < 0.1) | (det > 10) | ~np.isfinite(det)] = np.eye(2)
    return A


def _prepare(img: np.ndarray, s: RefineSettings) -> np.ndarray:
    # grey, not the green channel or with specular glints clipped: both measured no better (docs/sfm.md)
    g = (cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img).astype(np.float32)
    return cv2.GaussianBlur(g, (0, 0), s.blur_sigma) if s.blur_sigma > 0 else g


def align_patch(template: np.ndarray, image: np.ndarray, A: np.ndarray, x0: np.ndarray,
                s: RefineSettings) -> tuple[np.ndarray, float] | None:
    """OpenCV's affine ECC for one patch, the reference of the batched aligner (``align.py``): where
    the template's centre lands in ``image`` after an affine ECC alignment started at the linear map
    ``A`` centred on ``x0`` (pixels, integer centres), and the final correlation; None when ECC fails
    or the window leaves the image."""
    S = template.shape[0]
    c = (S - 1) / 2.0
    # crop a window that holds the warped template with a margin for the search
    r = int(np.ceil(c * max(1.0, float(np.abs(A).sum(axis=1).max())) + s.max_shift_px + 3))
    h, w = image.shape
    xi, yi = int(round(float(x0[0]))), int(round(float(x0[1])))
    if xi - r < 0 or yi - r < 0 or xi + r >= w or yi + r >= h:
        return None
    crop = image[yi - r:yi + r + 1, xi - r:xi + r + 1]
    t = np.asarray(x0, np.float64) - np.array([xi - r, yi - r]) - A @ np.array([c, c])
    warp = np.concatenate([A, t[:, None]], axis=1).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, s.iterations, s.eps)
    try:
        cc, warp = cv2.findTransformECC(template, crop, warp, cv2.MOTION_AFFINE, crit, None, 1)
    except cv2.error:
        return None
    xy = warp[:, :2].astype(np.float64) @ np.array([c, c]) + warp[:, 2] + np.array([xi - r, yi - r])
    return xy, float(cc)


def trusted_many(new: np.ndarray, cc: np.ndarray, x0: np.ndarray, s: RefineSettings,
                 mask: np.ndarray) -> np.ndarray:
    """(N,) whether each alignment of ``x0`` to ``new`` with final correlation ``cc`` is kept:
    correlation at least ``s.min_ncc``, moved at most ``s.max_shift_px``, finite and inside the
    (eroded) FOV ``mask``. The one acceptance rule of refinement and completion."""
    new = np.asarray(new, np.float64).reshape(-1, 2)
    cc = np.asarray(cc, np.float64).reshape(-1)
    x0 = np.asarray(x0, np.float64).reshape(-1, 2)
    fin = np.isfinite(new).all(axis=1) & np.isfinite(cc)
    ok = fin & (np.where(fin, cc, -np.inf) >= s.min_ncc)
    ok &= np.hypot(*(np.where(fin[:, None], new, x0) - x0).T) <= s.max_shift_px
    ix = np.rint(np.where(fin, new[:, 0], -1)).astype(np.int64)
    iy = np.rint(np.where(fin, new[:, 1], -1)).astype(np.int64)
    inside = (0 <= iy) & (iy < mask.shape[0]) & (0 <= ix) & (ix < mask.shape[1])
    ok &= inside
    ok[ok] = mask[iy[ok], ix[ok]] > 0
    return ok


def trusted(new: np.ndarray, cc: float, x0: np.ndarray, s: RefineSettings, mask: np.ndarray) -> bool:
    """:func:`trusted_many` for one alignment."""
    return bool(trusted_many(new, np.array([cc]), x0, s, mask)[0])


def align_settings(s: RefineSettings) -> AlignSettings:
    """The batched aligner's settings for ``s``: it gives up on an alignment that has moved 2 px
    beyond ``max_shift_px`` or, after 10 iterations, correlates 0.1 below ``min_ncc`` (both are
    refused by :func:`trusted_many` in all but 0.7% of cases, measured against OpenCV on simulated
    completion candidates: docs/sfm.md, "Batched alignment")."""
    return AlignSettings(iterations=s.iterations, eps=s.eps, max_shift_px=s.max_shift_px, give_up_margin_px=2.0,
                         give_up_ncc=s.min_ncc - 0.1, give_up_after=10)


def reference_patches(gray: dict[int, np.ndarray], frames: np.ndarray, xy: np.ndarray, S: int) -> np.ndarray:
    """(N,S,S) float32: the patch of side ``S`` centred at ``xy[k]`` in ``gray[frames[k]]`` (bilinear,
    ``cv2.getRectSubPix``)."""
    out = np.empty((len(xy), S, S), np.float32)
    for k in range(len(xy)):
        out[k] = cv2.getRectSubPix(gray[int(frames[k])], (S, S), (float(xy[k, 0]), float(xy[k, 1])))
    return out


@dataclass
class RefinedTracks:
    """Per observation (aligned with ``model.track_xy``): the refined position, whether it was aligned
    to its reference (or is the reference), the final ECC correlation (NaN: no alignment); figures."""

    xy: np.ndarray
    aligned: np.ndarray
    ncc: np.ndarray
    stats: dict


def refine_tracks(model: SparseModel, frames: dict[int, np.ndarray], mask: np.ndarray,
                  s: RefineSettings) -> RefinedTracks:
    """Every observation aligned to its track's reference observation (see the module docstring).

    ``frames`` maps clip frame index -> RGB frame (the registered ones); ``mask`` is the (eroded)
    FOV mask: a refined observation must stay inside it.
    """
    if s.patch_px < 5 or s.patch_px % 2 == 0:
        raise ValueError(f"refine patch_px must be odd and >= 5, got {s.patch_px}")
    xy = model.track_xy.astype(np.float64).copy()
    L = len(xy)
    ref = reference_observations(model)
    A = predicted_affines(model, ref, s.neighbours)
    gray = {int(f): _prepare(frames[int(f)], s) for f in np.unique(model.track_frames)}
    tp = model.track_point
    is_ref = np.zeros(L, bool)
    is_ref[ref] = True
    todo = np.flatnonzero(~is_ref)
    moved = np.zeros(L, bool)
    ncc = np.full(L, np.nan, np.float32)  # final correlation of each alignment (NaN: none)
    ncc[ref] = 1.0
    S = s.patch_px
    # each reference patch cut once, from the unrefined positions (references are never moved)
    patches = reference_patches(gray, model.track_frames[ref], xy[ref], S)
    new, cc = align_many(patches, tp[todo], model.track_frames[todo], A[todo], xy[todo], gray,
                         align_settings(s), s.device,
                         s.threads, desc="refine tracks")
    ncc[todo] = np.where(np.isfinite(cc), cc, np.nan)
    ok = trusted_many(new, cc, xy[todo], s, mask)
    sh = np.hypot(*(new[ok] - xy[todo][ok]).T)
    xy[todo[ok]] = new[ok]
    moved[todo[ok]] = True
    failed = int((~ok).sum())
    stats = {"observations": int(L), "references": int(len(ref)), "refined": int(moved.sum()),
             "kept_original": int(failed),
             "shift_median_px": float(np.median(sh)) if len(sh) else 0.0,
             "shift_p95_px": float(np.percentile(sh, 95)) if len(sh) else 0.0}
    log.info("track refinement: %d of %d observations aligned to their reference (median shift %.2f px)",
             stats["refined"], len(todo), stats["shift_median_px"])
    return RefinedTracks(xy.astype(np.float32), moved | is_ref, ncc, stats)


def scaled_patch(patch_px_at_384: int, size: int) -> int:
    """The patch side for a clip whose larger side is ``size`` px: ``patch_px_at_384`` scaled, odd, at
    least 11. Measured on the simulator: 17 px at 384 px beats 11 and 25 is little better; at 160 px
    17 lost accuracy and 11 won (docs/sfm.md, "Track refinement")."""
    p = int(round(patch_px_at_384 * size / 384.0))
    p += 1 - p % 2
    return max(11, p)


def refine_model(model: SparseModel, frames: list[np.ndarray], mask: np.ndarray, cfg: RefineConfig,
                 fixed_intrinsics: bool, export_dir=None, threads: int = 2,
                 device: str = "auto") -> tuple[SparseModel, dict]:
    """The ``refine_tracks`` stage of build-sfm: refine every track's observations, then bundle-adjust
    the model with them (``colmap.bundle_adjust``). ``frames`` are indexed by clip frame index, ``mask``
    is the eroded FOV mask; the alignments run in ``threads`` threads on ``device``. Returns the
    adjusted model and the stage's figures."""
    s = RefineSettings(patch_px=scaled_patch(cfg.patch_px, max(model.width, model.height)),
                       max_shift_px=cfg.max_shift_px, min_ncc=cfg.min_ncc, eps=cfg.ecc_eps, threads=threads,
                       device=device)
    res = refine_tracks(model, {int(f): frames[int(f)] for f in model.frame_ids}, mask, s)
    out = colmap.bundle_adjust(model, res.xy, fixed_intrinsics, cfg.ba_max_error_px,
                               export_dir=export_dir, frames=frames,
                               function_tolerance=cfg.ba_function_tolerance)
    stats = {**res.stats, "points_before": int(len(model.points3D)), "points_after": int(len(out.points3D)),
             "reprojection_error_before": float(model.mean_reprojection_error),
             "reprojection_error_after": float(out.mean_reprojection_error)}
    return out, stats
