"""Audit labels against ground truth (``endomix audit``): how right are SfM labels, in pixels?

For every clip of a dataset and a ground-truth sequence it came from (the simulator's ``generic``
layout, or SimCol3D), each stored frame is mapped to its ground-truth frame through the clip's
provenance, and each label ``(x_s, x_t)`` of a pair is compared with where the ground truth sends
``x_s``: ``project(T_t<-s * backproject(x_s, D_s(x_s)))`` with ground-truth depth (bilinear, all 4
neighbours valid and consistent) and poses, after scaling from the clip's size to the ground
truth's. Every label is scored where the ground truth says where its source point goes (source depth,
in front of camera t), also when that target is outside frame t or occluded there (``gt_hidden``,
the depth-consistency check of ``endomix.labels.depth``; scored and counted). Labels with no
source depth are ``unscorable``: their own count, and misses in ``within_3px_of_all``.

Figures per pair, per clip and overall: median and 95th percentile error, shares within 1, 3 and
5 px, density (labels per pair), coverage (share of the source FOV within ``radius`` px of a label)
and registered frames (stored / clip frames). The SfM cameras are aligned to the ground truth with
a similarity transform (Umeyama on camera centres); scale, ATE RMSE of the centres and rotation
error after the alignment are reported.

Without ground truth, :func:`write_overlays` draws labels of sampled pairs for a visual check.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.geometry import relative_pose, rotation_angle_deg, scale_intrinsics, scale_points
from endomix.imagefiles import imwrite
from endomix.labels.depth import reproject, sample_depth_checked, target_checks
from endomix.shards.clips import clip_ids, read_clip_meta, read_corr, read_corr_quality, read_fov_masks
from endomix.shards.clips import read_frame as read_shard_frame
from endomix.shards.reader import load_manifest, open_shard

log = logging.getLogger(__name__)

THRESHOLDS_PX = (1.0, 3.0, 5.0)


# (image diagonal px, residual p95 limit px), from benchmarks/self_audit_calibration.py (docs/audit.md,
# "Calibration"): 1.1 x the largest clip p95 of the default labelling at that size or a smaller one,
# calibrated on simulated clips built with track refinement and completion (the default)
RESIDUAL_P95_LIMITS = tuple((float(np.hypot(n, n)), lim) for n, lim in ((192, 0.86), (256, 0.86), (384, 0.86)))
OBSERVED_BOTH_LIMITS = tuple((float(np.hypot(n, n)), lim) for n, lim in ((192, 0.427), (256, 0.427), (384, 0.427)))
# ... and on builds without track completion (complete_tracks = false, e.g. pipelines/sfm_fast.toml),
# whose tracks are shorter: fewer labels observed in both frames, observations fitting closer
RESIDUAL_P95_LIMITS_UNCOMPLETED = tuple((float(np.hypot(n, n)), lim) for n, lim in ((192, 0.61), (256, 0.68),
                                                                                  (384, 0.68)))
OBSERVED_BOTH_LIMITS_UNCOMPLETED = tuple((float(np.hypot(n, n)), lim) for n, lim in ((192, 0.138), (256, 0.128),
                                                                                   (384, 0.1)))


@dataclass(frozen=True)
class AuditConfig:
    """Settings of an audit.

    Attributes:
        gt_format: layout of the ground truth (``generic`` or ``simcol3d``; any build-depth format).
        max_pairs: score at most this many pairs per clip (sampled with ``seed``); None = all.
        radius: coverage radius in pixels (clip resolution).
        rel_threshold, neighbour_threshold: the ground truth's occlusion check (as in build-depth).
        seed: seed of the pair sampling.
    """

    gt_format: str = "generic"
    max_pairs: int | None = None
    radius: float = 8.0
    rel_threshold: float = 0.02
    neighbour_threshold: float = 0.1
    seed: int = 0
    # self-audit flags (docs/audit.md, "Self-audit"): calibrated on the simulator.
    # residual p95 limit by image size: (image diagonal px, limit px) points, linear in between and
    # constant beyond; each limit is 1.1 x the largest p95 of a default-labelled simulated clip at
    # that size or a smaller one (192, 256 and 384 px squares). residual_p95_limit, when set,
    # replaces the table. The observed-in-both share's limit likewise: 0.9 x the smallest share of a
    # default clip at that size or a larger one; min_observed_both, when set, replaces it.
    # The *_uncompleted tables apply to clips built without track completion (their provenance).
    residual_p95_limits: tuple[tuple[float, float], ...] = RESIDUAL_P95_LIMITS
    residual_p95_limits_uncompleted: tuple[tuple[float, float], ...] = RESIDUAL_P95_LIMITS_UNCOMPLETED
    residual_p95_limit: float | None = None
    observed_both_limits: tuple[tuple[float, float], ...] = OBSERVED_BOTH_LIMITS
    observed_both_limits_uncompleted: tuple[tuple[float, float], ...] = OBSERVED_BOTH_LIMITS_UNCOMPLETED
    min_observed_both: float | None = None
    min_registered_ratio: float = 0.9

    def residual_limit(self, width: int, height: int, completed: bool = True) -> float:
        """The residual p95 limit (px) for a clip of ``width`` x ``height`` (built with track
        completion or not)."""
        if self.residual_p95_limit is not None:
            return float(self.residual_p95_limit)
        table = self.residual_p95_limits if completed else self.residual_p95_limits_uncompleted
        d, lim = zip(*sorted(table), strict=True)
        return float(np.interp(np.hypot(width, height), d, lim))

    def observed_limit(self, width: int, height: int, completed: bool = True) -> float:
        """The least share of labels observed in both frames for a clip of ``width`` x ``height``
        (built with track completion or not)."""
        if self.min_observed_both is not None:
            return float(self.min_observed_both)
        table = self.observed_both_limits if completed else self.observed_both_limits_uncompleted
        d, lim = zip(*sorted(table), strict=True)
        return float(np.interp(np.hypot(width, height), d, lim))

    def validate(self) -> None:
        if self.max_pairs is not None and self.max_pairs < 1:
            raise InputError(f"--max-pairs must be >= 1, got {self.max_pairs}")
        if self.radius <= 0:
            raise InputError(f"coverage radius must be > 0, got {self.radius}")
        if not self.residual_p95_limits or any(len(x) != 2 or min(x) <= 0 for x in self.residual_p95_limits):
            raise InputError("residual_p95_limits must be (image diagonal px, limit px) pairs of positive numbers")
        if not self.observed_both_limits or any(len(x) != 2 or min(x) <= 0 for x in self.observed_both_limits):
            raise InputError("observed_both_limits must be (image diagonal px, share) pairs of positive numbers")


@dataclass
class ClipData:
    """One clip group of a shard, read back (frames stay encoded until asked for)."""

    clip_id: str
    label_type: str
    domain: str
    width: int
    height: int
    frame_ids: np.ndarray
    pairs: np.ndarray
    offsets: np.ndarray
    corr: np.ndarray
    fov_masks: np.ndarray
    K: np.ndarray | None
    cam_from_world: np.ndarray | None
    provenance: dict[str, Any]
    quality: dict[str, Any]
    shard: Path
    encoding: str
    corr_quality: dict[str, np.ndarray] | None = None  # per-label quality rows (SfM labels), aligned with corr

    def corr_of(self, p: int) -> np.ndarray:
        return self.corr[self.offsets[p] : self.offsets[p + 1]]

    def read_frame(self, i: int) -> np.ndarray:
        with open_shard(self.shard) as f:
            return read_shard_frame(f, self.clip_id, i)


def iter_clips(dataset: str | Path):
    """Yield every clip of a dataset as :class:`ClipData`."""
    man = load_manifest(dataset)
    for s in man["shards"]:
        path = Path(dataset) / s["file"]
        with open_shard(path) as f:
            for name in clip_ids(f):
                m = read_clip_meta(f, name)
                yield ClipData(
                    clip_id=name,
                    label_type=m.label_type,
                    domain=m.domain,
                    width=m.width,
                    height=m.height,
                    frame_ids=m.frame_ids,
                    pairs=m.pairs,
                    offsets=m.corr_offsets,
                    corr=read_corr(f, name),
                    fov_masks=read_fov_masks(f, name),
                    K=m.K,
                    cam_from_world=m.cam_from_world,
                    provenance=m.provenance,
                    quality=m.quality,
                    corr_quality=read_corr_quality(f, name),
                    shard=path,
                    encoding=m.frame_encoding,
                )


# ---- mapping a clip to its ground truth -----------------------------------------------------------


def clip_meta(prov: dict[str, Any]) -> dict[str, Any]:
    """The clip metadata in a provenance record (``provenance["clip"]`` or the record itself)."""
    for key in ("clip", "clip_meta", "meta"):
        if isinstance(prov.get(key), dict):
            return {**prov, **prov[key]}
    return prov


def gt_frame_indices(clip: ClipData) -> np.ndarray:
    """Ground-truth (source video) frame index of every stored frame of ``clip``.

    ``source_frame_indices`` is read per stored frame when it has one entry per stored frame (what
    build-sfm and build-depth write), else per clip frame and indexed by ``frame_ids``.
    """
    meta = clip_meta(clip.provenance)
    sfi = meta.get("source_frame_indices")
    n = len(clip.frame_ids)
    if sfi is None:
        if clip.label_type == "depth":
            return clip.frame_ids.astype(np.int64)
        if clip.label_type == "synthetic":
            raise InputError(
                f"clip {clip.clip_id} is synthetic: warps of one frame, labelled exactly by their homography, "
                "so there is no ground truth to audit it against; run audit without --ground-truth (density, "
                "coverage, --overlays), or audit an SfM or depth dataset"
            )
        raise InputError(
            f"clip {clip.clip_id}: its provenance has no source_frame_indices, so its frames "
            "cannot be matched to the ground truth; rebuild it with a current endomix"
        )
    sfi = np.asarray(sfi, dtype=np.int64)
    if len(sfi) == n:
        return sfi
    if n and clip.frame_ids.max() < len(sfi):
        return sfi[clip.frame_ids]
    raise InputError(f"clip {clip.clip_id}: {len(sfi)} source_frame_indices do not fit its {n} stored frames")


def clip_frame_count(clip: ClipData) -> int:
    """Frames of the clip before SfM dropped any (for the registered share)."""
    meta = clip_meta(clip.provenance)
    for key in ("n_frames", "frames_total"):
        if isinstance(meta.get(key), int):
            return int(meta[key])
    if isinstance(clip.quality.get("frames_total"), int):
        return int(clip.quality["frames_total"])
    return len(clip.frame_ids)


# ---- alignment -----------------------------------------------------------------------------------


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |dst - (s R src + t)|^2 (Umeyama 1991); points (N,3)."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if len(src) != len(dst) or len(src) < 2:
        raise InputError("alignment needs at least 2 matching points")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def camera_centres(cam_from_world: np.ndarray) -> np.ndarray:
    """(N,3) camera centres in the world frame."""
    R = cam_from_world[:, :3, :3]
    t = cam_from_world[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)


def align_trajectory(sfm_cam_from_world: np.ndarray, gt_cam_from_world: np.ndarray) -> dict[str, Any]:
    """Align SfM cameras to the ground truth by a similarity on camera centres; errors after it.

    When the centres are nearly collinear (a scope moving straight), the rotation about the line is
    not determined by them: the rotation is then taken from the camera orientations instead (the
    chordal mean of R_gt R_sfm^T) and scale and translation refitted. ``method`` says which.
    """
    c_sfm = camera_centres(sfm_cam_from_world)
    c_gt = camera_centres(gt_cam_from_world)
    n = len(c_sfm)
    if n < 3:
        return {
            "frames": n,
            "method": "none",
            "scale": None,
            "ate_rmse": None,
            "rot_err_deg_median": None,
            "rot_err_deg_max": None,
        }
    s, R, t = umeyama(c_sfm, c_gt)
    sv = np.linalg.svd(c_sfm - c_sfm.mean(0), compute_uv=False)
    method = "umeyama"
    if sv[0] <= 0 or sv[1] / sv[0] < 1e-2:
        # R_gt_c2w = R_align R_sfm_c2w  =>  R_align ~ R_gt_c2w R_sfm_c2w^T = R_gt_cw^T R_sfm_cw
        M = np.einsum("nji,njk->ik", gt_cam_from_world[:, :3, :3], sfm_cam_from_world[:, :3, :3])
        U, _, Vt = np.linalg.svd(M)
        R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        xs, xd = c_sfm - c_sfm.mean(0), c_gt - c_gt.mean(0)
        denom = float((xs**2).sum())
        s = float(np.sum(xd * (xs @ R.T)) / denom) if denom > 0 else 1.0
        t = c_gt.mean(0) - s * R @ c_sfm.mean(0)
        method = "orientation"
    aligned = (s * (R @ c_sfm.T)).T + t
    res = np.linalg.norm(aligned - c_gt, axis=1)
    rot = [
        rotation_angle_deg(gt_cam_from_world[i, :3, :3] @ R @ sfm_cam_from_world[i, :3, :3].T)
        for i in range(n)
    ]
    path = float(np.linalg.norm(np.diff(c_gt, axis=0), axis=1).sum())
    return {
        "frames": n,
        "method": method,
        "scale": s,
        "rotation": R.tolist(),
        "translation": t.tolist(),
        "ate_rmse": float(np.sqrt(np.mean(res**2))),
        "ate_max": float(res.max()),
        "gt_path_length": path,
        "rot_err_deg_median": float(np.median(rot)),
        "rot_err_deg_max": float(max(rot)),
        "residuals_sq_sum": float(np.sum(res**2)),
    }


# ---- label errors --------------------------------------------------------------------------------


def error_stats(err: np.ndarray) -> dict[str, Any]:
    """Median, 95th percentile and shares within 1, 3, 5 px of an error array."""
    err = np.asarray(err, np.float64)
    if len(err) == 0:
        return {"n": 0, "median": None, "p95": None, **{f"within_{int(t)}px": None for t in THRESHOLDS_PX}}
    return {
        "n": int(len(err)),
        "median": float(np.median(err)),
        "p95": float(np.percentile(err, 95)),
        **{f"within_{int(t)}px": float(np.mean(err <= t)) for t in THRESHOLDS_PX},
    }


@dataclass
class GroundTruth:
    """A ground-truth sequence with a small depth cache."""

    seq: Any
    cache: dict[int, np.ndarray] = field(default_factory=dict)

    def depth(self, i: int) -> np.ndarray:
        if i not in self.cache:
            if len(self.cache) > 64:
                self.cache.pop(next(iter(self.cache)))
            self.cache[i] = self.seq.read_depth(i)
        return self.cache[i]


# What the audit knows about each label's ground truth (``pair_errors``' status codes).
GT_VISIBLE, GT_HIDDEN, GT_UNSCORABLE = 0, 1, 2
GAP_BINS = ((1, 5), (6, 10), (11, 20), (21, None))


def pair_errors(
    corr: np.ndarray, gt: GroundTruth, gs: int, gt_t: int, sx: float, sy: float, cfg: AuditConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Error (px, clip resolution) and ground-truth status of every label of one pair.

    A label is scored wherever the ground truth says where its source point goes: the source has a
    depth and the point lands in front of camera t. Its status says whether that ground-truth
    target is visible (``GT_VISIBLE``) or outside frame t, its FOV, or occluded (``GT_HIDDEN``:
    still scored, the distance to where the point projects). Labels without source depth or that
    land behind the camera are ``GT_UNSCORABLE`` (error NaN): counted, never dropped.
    """
    seq = gt.seq
    n = len(corr)
    err = np.full(n, np.nan)
    status = np.full(n, GT_UNSCORABLE, np.int8)
    if n == 0:
        return err, status
    xs_gt = scale_points(corr[:, :2], 1.0 / sx, 1.0 / sy)
    z = sample_depth_checked(gt.depth(gs), xs_gt, cfg.neighbour_threshold)
    idx = np.flatnonzero(np.isfinite(z))
    T_ts = relative_pose(seq.cam_from_world[gs], seq.cam_from_world[gt_t])
    xy_t, z_t = reproject(xs_gt[idx], z[idx], seq.K, seq.K, T_ts)
    visible, _ = target_checks(
        xy_t, z_t, gt.depth(gt_t), seq.fov_mask, cfg.rel_threshold, cfg.neighbour_threshold
    )
    front = (z_t > 0) & np.all(np.isfinite(xy_t), axis=1)
    gt_clip = scale_points(xy_t[front], sx, sy)
    err[idx[front]] = np.linalg.norm(corr[idx[front], 2:].astype(np.float64) - gt_clip, axis=1)
    status[idx[front]] = np.where(visible[front], GT_VISIBLE, GT_HIDDEN)
    return err, status


def scored_stats(err: np.ndarray, status: np.ndarray, prefix: str = "err_") -> dict[str, Any]:
    """The audit's figures of a set of labels: errors of every scored label, by visibility, counts.

    ``err_*`` cover every scored label (visible and hidden ground truth); ``err_visible_*`` and
    ``err_hidden_*`` split them. ``labels`` counts every label, ``unscorable`` those with no
    ground truth, and ``within_3px_of_all`` is the share of *all* labels (unscorable ones counted
    as misses) within 3 px: a lower bound that no exclusion can flatter.
    """
    scored = status != GT_UNSCORABLE
    out: dict[str, Any] = {f"{prefix}{k}": v for k, v in error_stats(err[scored]).items()}
    for name, code in (("visible", GT_VISIBLE), ("hidden", GT_HIDDEN)):
        st = error_stats(err[status == code])
        out.update({f"{prefix}{name}_{k}": st[k] for k in ("n", "median", "within_3px")})
    n = int(len(status))
    out["labels"] = n
    out["unscorable"] = int(np.sum(~scored))
    out["gt_hidden"] = float(np.mean(status == GT_HIDDEN)) if n else 0.0
    out["within_3px_of_all"] = float(np.sum(err[scored] <= 3.0) / n) if n else None
    return out


def gap_table(gaps: np.ndarray, err: np.ndarray, status: np.ndarray, pair_gaps: np.ndarray) -> list[dict[str, Any]]:
    """:func:`scored_stats` per gap bin (``GAP_BINS``, clip frame indices), with labels per pair."""
    rows = []
    for lo, hi in GAP_BINS:
        sel = (gaps >= lo) & (gaps <= (hi if hi is not None else np.iinfo(np.int64).max))
        npairs = int(np.sum((pair_gaps >= lo) & (pair_gaps <= (hi if hi is not None else np.iinfo(np.int64).max))))
        if npairs == 0:
            continue
        st = scored_stats(err[sel], status[sel])
        rows.append({"gap": f"{lo}-{hi}" if hi is not None else f">={lo}", "pairs": npairs,
                     "labels_per_pair": float(np.sum(sel) / npairs), **st})
    return rows


def coverage(corr: np.ndarray, fov: np.ndarray, radius: float) -> float:
    """Share of the FOV within ``radius`` px of some label source point."""
    h, w = fov.shape
    m = np.zeros((h, w), np.uint8)
    if len(corr):
        xi = np.clip(np.rint(corr[:, 0]).astype(np.int64), 0, w - 1)
        yi = np.clip(np.rint(corr[:, 1]).astype(np.int64), 0, h - 1)
        m[yi, xi] = 1
    r = int(np.ceil(radius))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    m = cv2.dilate(m, kernel) > 0
    area = fov.sum()
    return float((m & fov).sum() / area) if area else 0.0


def _pick_pairs(n: int, max_pairs: int | None, rng: np.random.Generator) -> np.ndarray:
    if max_pairs is None or n <= max_pairs:
        return np.arange(n)
    return np.sort(rng.choice(n, size=max_pairs, replace=False))


def _open_gt(path: Path, fmt: str):
    from endomix.labels.readers import get_reader

    return get_reader(fmt)(Path(path))


def _match_gt(clip: ClipData, gts: dict[Path, GroundTruth]) -> GroundTruth | None:
    if not gts:
        return None
    if len(gts) == 1:
        return next(iter(gts.values()))
    src = clip_meta(clip.provenance).get("source") or ""
    for root, gt in gts.items():
        try:
            Path(src).resolve().relative_to(root)
            return gt
        except (ValueError, OSError):
            continue
    raise InputError(f"clip {clip.clip_id}: its source {src!r} is under none of the --ground-truth folders")


def focal_check_flag(focal: float, check: dict[str, Any]) -> str | None:
    """The self-audit's flag from a build's focal check (``quality["intrinsics"]["focal_check"]``,
    docs/sfm.md "Focal check"), or None: the clip does not determine its focal (independent
    SIMPLE_PINHOLE self-calibrations disagree, or fewer than two mapped), or it does and the clip's
    focal is more than the check's ``max_spread`` from theirs."""
    tol = float(check.get("max_spread", 0.1))
    fs = check.get("focals") or []
    if not check.get("determined"):
        got = ", ".join(f"{f:.1f}" for f in fs) or "none mapped"
        return (f"focal not determined by the clip: SIMPLE_PINHOLE self-calibrations from "
                f"{len(check.get('attempts', []))} initial focals gave {got} px"
                + (f" (spread {check['spread']:.0%} > {tol:.0%})" if check.get("spread") is not None else "")
                + f"; the focal {focal:.1f} px may be far off (pass --camera, or build it with other clips "
                "of its video for a shared camera)")
    rel = focal / float(check["median"]) - 1.0
    if abs(rel) > tol:
        return (f"focal {focal:.1f} px is {rel:+.0%} from the clip's own SIMPLE_PINHOLE self-calibrations "
                f"({', '.join(f'{f:.1f}' for f in fs)} px; limit {tol:.0%})")
    return None


def self_audit(clip: ClipData, sel: np.ndarray, cfg: AuditConfig) -> dict[str, Any]:
    """What a user can check without ground truth, for the pairs ``sel`` of one clip.

    From the labels' stored quality (``corr_quality``): the observed-keypoint residual (label point
    against the 3D point's own keypoint, in the source and target frames where it is observed),
    the share of labels observed in both frames, the triangulation angle; from the clip's quality:
    the focal length, its prior and how far the camera is trusted. ``flags`` lists what looks
    wrong (camera suspect or re-mapped, few registered frames, residual p95 above the limit for the
    clip's size, a share of labels observed in both frames below the limit for its size, no stored
    quality). The limits come from the simulator (docs/audit.md, "Calibration").
    """
    out: dict[str, Any] = {}
    flags = []
    intr = clip.quality.get("intrinsics") or {}
    if clip.K is not None:
        out["focal"] = float(np.median(clip.K[:, 0, 0]))
    prior = intr.get("prior") or {}
    if prior:
        out["focal_prior"] = [prior.get("f_min"), prior.get("f_max")]
    out["camera_status"] = intr.get("status")
    out["camera_source"] = intr.get("camera_source")
    if intr.get("suspect"):
        flags.append("camera suspect: " + "; ".join(intr.get("reasons", [])))
    elif intr.get("status") in ("remapped_pinhole", "fixed_at_prior"):
        flags.append(f"camera {intr['status']}: self-calibration was implausible")
    fc = intr.get("focal_check")
    if fc and clip.K is not None:
        out["focal_check"] = {k: fc.get(k) for k in ("median", "spread", "determined", "focals")}
        flag = focal_check_flag(out["focal"], fc)
        if flag:
            flags.append(flag)
    n_clip = clip_frame_count(clip)
    if n_clip and len(clip.frame_ids) / n_clip < cfg.min_registered_ratio:
        flags.append(f"registered {len(clip.frame_ids)}/{n_clip} frames")
    q = clip.corr_quality
    if q is None or "residual_s_px" not in q:
        flags.append("no per-label quality stored (rebuild with a current endomix)")
        out["flags"] = flags
        return out
    rows = np.concatenate([np.arange(clip.offsets[p], clip.offsets[p + 1]) for p in sel]) if len(sel) else []
    rows = np.asarray(rows, np.int64)
    r = np.concatenate([q["residual_s_px"][rows], q["residual_t_px"][rows]]).astype(np.float64)
    r = r[np.isfinite(r)]
    obs = q["observed"][rows]
    out["residual_median"] = float(np.median(r)) if len(r) else None
    out["residual_p95"] = float(np.percentile(r, 95)) if len(r) else None
    out["observed_both"] = float(np.mean(obs == 3)) if len(obs) else None
    out["tri_angle_median"] = float(np.median(q["tri_angle_deg"][rows])) if len(rows) else None
    # limits calibrated on builds like this one: with track completion (the default) or without
    completed = bool((clip.provenance.get("options") or {}).get("complete_tracks", False))
    out["track_completion"] = completed
    limit = cfg.residual_limit(clip.width, clip.height, completed)
    out["residual_p95_limit"] = limit
    if out["residual_p95"] is not None and out["residual_p95"] > limit:
        flags.append(f"residual p95 {out['residual_p95']:.2f} px above {limit:.2f} px (the limit at "
                     f"{clip.width}x{clip.height})")
    olim = cfg.observed_limit(clip.width, clip.height, completed)
    out["observed_both_limit"] = olim
    if out["observed_both"] is not None and out["observed_both"] < olim:
        flags.append(f"only {out['observed_both']:.1%} of labels observed in both frames "
                     f"(below {olim:.1%}, the limit at {clip.width}x{clip.height})")
    out["flags"] = flags
    return out


@dataclass
class AuditResult:
    """The report (``summary``, JSON-able) and every scored error (for plots)."""

    summary: dict[str, Any]
    errors: np.ndarray


def audit_dataset(
    dataset: str | Path, ground_truth: list[str | Path] | None, cfg: AuditConfig
) -> AuditResult:
    """Score a dataset's labels against ground truth (or, without it, report density and coverage)."""
    gts = {Path(p).resolve(): GroundTruth(_open_gt(Path(p), cfg.gt_format)) for p in (ground_truth or [])}
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0]))
    rows, all_err, all_status, all_gap, all_pair_gap = [], [], [], [], []
    sq_sum, n_cams = 0.0, 0
    clips = list(iter_clips(dataset))
    if not clips:
        raise InputError(f"{dataset} holds no clips")
    from endomix.progress import progress

    for clip in progress(clips, desc="audit", total=len(clips)):
        gt = _match_gt(clip, gts)
        sel = _pick_pairs(len(clip.pairs), cfg.max_pairs, rng)
        dens = [int(clip.offsets[p + 1] - clip.offsets[p]) for p in sel]
        cov = [coverage(clip.corr_of(p), clip.fov_masks[clip.pairs[p][0]], cfg.radius) for p in sel]
        n_clip = clip_frame_count(clip)
        row: dict[str, Any] = {
            "clip": clip.clip_id,
            "label_type": clip.label_type,
            "domain": clip.domain,
            "registered": f"{len(clip.frame_ids)}/{n_clip}",
            "registered_ratio": len(clip.frame_ids) / n_clip if n_clip else 0.0,
            "pairs": int(len(clip.pairs)),
            "pairs_scored": int(len(sel)),
            "corr_per_pair": float(np.mean(dens)) if dens else 0.0,
            "coverage": float(np.mean(cov)) if cov else 0.0,
        }
        if gt is not None:
            gidx = gt_frame_indices(clip)
            if gidx.min() < 0 or gidx.max() >= gt.seq.n_frames:
                raise InputError(
                    f"clip {clip.clip_id} refers to ground-truth frame {int(gidx.max())} but "
                    f"{gt.seq.sources.get('root')} has {gt.seq.n_frames} frames; wrong --ground-truth?"
                )
            w0, h0 = gt.seq.size
            sx, sy = clip.width / w0, clip.height / h0
            meta = clip_meta(clip.provenance)
            orig = meta.get("original_size")
            if orig and list(orig) != [w0, h0]:
                log.warning(
                    "clip %s was cut from %sx%s frames but the ground truth is %dx%d: check --ground-truth",
                    clip.clip_id,
                    orig[0],
                    orig[1],
                    w0,
                    h0,
                )
            errs, stats, gaps, per_pair_median = [], [], [], []
            for p in sel:
                s, t = (int(v) for v in clip.pairs[p])
                e, st = pair_errors(clip.corr_of(p), gt, int(gidx[s]), int(gidx[t]), sx, sy, cfg)
                errs.append(e)
                stats.append(st)
                gaps.append(np.full(len(e), int(clip.frame_ids[t]) - int(clip.frame_ids[s]), np.int64))
                if np.any(st != GT_UNSCORABLE):
                    per_pair_median.append(float(np.median(e[st != GT_UNSCORABLE])))
            err = np.concatenate(errs) if errs else np.zeros(0)
            status = np.concatenate(stats) if stats else np.zeros(0, np.int8)
            row.update(scored_stats(err, status))
            row["pair_median_of_medians"] = float(np.median(per_pair_median)) if per_pair_median else None
            all_err.append(err)
            all_status.append(status)
            all_gap.append(np.concatenate(gaps) if gaps else np.zeros(0, np.int64))
            all_pair_gap.append(np.abs(np.diff(clip.frame_ids[clip.pairs[sel]], axis=1)[:, 0]))
            if clip.cam_from_world is not None and len(clip.frame_ids) >= 3:
                al = align_trajectory(clip.cam_from_world, gt.seq.cam_from_world[gidx])
                if clip.K is not None:
                    K_gt = scale_intrinsics(gt.seq.K, sx, sy)
                    row["focal_rel_err"] = float(np.median(np.abs(clip.K[:, 0, 0] / K_gt[0, 0] - 1)))
                row.update(
                    {
                        "scale": al["scale"],
                        "ate_rmse": al["ate_rmse"],
                        "ate_rel": (
                            al["ate_rmse"] / al["gt_path_length"]
                            if al["ate_rmse"] is not None and al["gt_path_length"] > 0
                            else None
                        ),
                        "rot_err_deg": al["rot_err_deg_median"],
                        "align_method": al["method"],
                    }
                )
                row["alignment"] = {k: v for k, v in al.items() if k != "residuals_sq_sum"}
                sq_sum += al.get("residuals_sq_sum", 0.0)
                n_cams += al["frames"]
        row.update(self_audit(clip, sel, cfg))
        rows.append(row)
    err_all = np.concatenate(all_err) if all_err else np.zeros(0)
    status_all = np.concatenate(all_status) if all_status else np.zeros(0, np.int8)
    errors = err_all[status_all != GT_UNSCORABLE]
    flagged = [r["clip"] for r in rows if r.get("flags")]
    overall: dict[str, Any] = {
        "clips": len(rows),
        "pairs": int(sum(r["pairs"] for r in rows)),
        "pairs_scored": int(sum(r["pairs_scored"] for r in rows)),
        "registered_ratio": float(np.mean([r["registered_ratio"] for r in rows])),
        "corr_per_pair": float(
            np.average([r["corr_per_pair"] for r in rows], weights=[max(1, r["pairs_scored"]) for r in rows])
        ),
        "coverage": float(
            np.average([r["coverage"] for r in rows], weights=[max(1, r["pairs_scored"]) for r in rows])
        ),
        "clips_flagged": flagged,
    }
    if gts:
        overall.update(scored_stats(err_all, status_all))
        overall["by_gap"] = gap_table(
            np.concatenate(all_gap) if all_gap else np.zeros(0, np.int64), err_all, status_all,
            np.concatenate(all_pair_gap) if all_pair_gap else np.zeros(0, np.int64),
        )
        overall["ate_rmse"] = float(np.sqrt(sq_sum / n_cams)) if n_cams else None
        rots = [r["rot_err_deg"] for r in rows if r.get("rot_err_deg") is not None]
        overall["rot_err_deg"] = float(np.median(rots)) if rots else None
    summary = {
        "dataset": str(dataset),
        "ground_truth": [str(p) for p in gts],
        "config": {
            "gt_format": cfg.gt_format,
            "max_pairs": cfg.max_pairs,
            "radius": cfg.radius,
            "rel_threshold": cfg.rel_threshold,
            "neighbour_threshold": cfg.neighbour_threshold,
            "seed": cfg.seed,
            "residual_p95_limit": cfg.residual_p95_limit,
            "residual_p95_limits": [list(x) for x in cfg.residual_p95_limits],
            "min_observed_both": cfg.min_observed_both,
            "observed_both_limits": [list(x) for x in cfg.observed_both_limits],
        },
        "clips": rows,
        "overall": overall,
    }
    return AuditResult(summary=summary, errors=errors)


# ---- output --------------------------------------------------------------------------------------

TABLE_COLUMNS = [
    "clip",
    "registered",
    "pairs",
    "corr_per_pair",
    "coverage",
    "err_n",
    "err_median",
    "err_p95",
    "err_within_1px",
    "err_within_3px",
    "err_within_5px",
    "labels",
    "unscorable",
    "gt_hidden",
    "within_3px_of_all",
    "scale",
    "ate_rmse",
    "rot_err_deg",
    "focal",
    "camera_status",
    "residual_median",
    "residual_p95",
    "observed_both",
    "flags",
]


def table_rows(summary: dict[str, Any]) -> tuple[list[dict[str, Any]], list[str]]:
    """Rows (per clip, then 'overall') and the columns that have values, for a text table."""
    rows = [{k: ("-" if r.get(k) is None else r.get(k)) for k in TABLE_COLUMNS}
            | {"flags": len(r.get("flags", []))} for r in summary["clips"]]
    o = summary["overall"]
    rows.append(
        {k: ("-" if o.get(k) is None else o.get(k)) for k in TABLE_COLUMNS}
        | {"clip": "overall", "registered": f"{o['registered_ratio']:.3f}", "pairs": o["pairs"]}
    )
    cols = [c for c in TABLE_COLUMNS if any(r.get(c) not in ("-", "", None) for r in rows)]
    return rows, cols


GAP_COLUMNS = ["gap", "pairs", "labels_per_pair", "err_n", "err_median", "err_p95", "err_within_1px",
               "err_within_3px", "unscorable", "gt_hidden", "within_3px_of_all"]


def gap_rows(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """The overall figures by gap (empty without ground truth), for a text table."""
    return [{k: ("-" if r.get(k) is None else r.get(k)) for k in GAP_COLUMNS}
            for r in summary["overall"].get("by_gap", [])]


def write_plots(errors: np.ndarray, out_dir: str | Path, title: str = "label error") -> list[Path]:
    """Histogram and CDF of the label errors as one PNG (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if len(errors) == 0:
        raise InputError("no label could be scored against the ground truth, so there is nothing to plot")
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    hi = max(5.0, float(np.percentile(errors, 99)))
    a.hist(np.clip(errors, 0, hi), bins=60, range=(0, hi), color="#3a7bd5")
    a.set_xlabel("error (px)")
    a.set_ylabel("labels")
    a.set_title(f"{title}: histogram (clipped at {hi:.1f} px)")
    e = np.sort(errors)
    b.plot(e, np.arange(1, len(e) + 1) / len(e), color="#d53a3a")
    for t in THRESHOLDS_PX:
        b.axvline(t, color="grey", lw=0.5, ls="--")
    b.set_xscale("symlog", linthresh=1.0)
    b.set_xlabel("error (px)")
    b.set_ylabel("share of labels")
    b.set_ylim(0, 1)
    b.set_title(f"CDF (median {np.median(errors):.2f} px, n={len(errors)})")
    fig.tight_layout()
    path = out / "error_distribution.png"
    tmp = out / ".error_distribution.tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return [path]


def _colours(n: int) -> np.ndarray:
    hsv = np.stack(
        [np.linspace(0, 170, max(n, 1), endpoint=False), np.full(max(n, 1), 255), np.full(max(n, 1), 255)],
        axis=1,
    ).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0][:n]


def _write_png(path: Path, rgb: np.ndarray) -> None:
    tmp = path.with_name("." + path.name + ".tmp.png")
    if not imwrite(tmp, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise InputError(f"could not write {path}")
    tmp.replace(path)


_OVERLAY_MIN_WIDTH = 720  # small frames are enlarged so the title and legend stay readable
_INK, _PAPER = (235, 235, 235), (32, 32, 32)


def _titled(canvas: np.ndarray, lines: list[str], legend: bool) -> np.ndarray:
    """``canvas`` under a dark header with one text line each, and optionally the colour-order legend."""
    font, scale, step = cv2.FONT_HERSHEY_SIMPLEX, 0.45, 18
    w = canvas.shape[1]
    head = np.full((step * len(lines) + (26 if legend else 8), w, 3), _PAPER, np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(head, text, (6, step * (k + 1)), font, scale, _INK, 1, cv2.LINE_AA)
    if legend:
        y = step * len(lines) + 8
        bar = _colours(160)
        for i, col in enumerate(bar):
            head[y:y + 10, 6 + i] = col
        cv2.putText(head, "label colour: top row of the source ... bottom row (a line out of order is suspect)",
                    (172, y + 9), font, 0.4, _INK, 1, cv2.LINE_AA)
    return np.concatenate([head, canvas], axis=0)


def _enlarged(img: np.ndarray, k: int) -> np.ndarray:
    return img if k == 1 else cv2.resize(img, None, fx=k, fy=k, interpolation=cv2.INTER_NEAREST)


def _scaled(xy: np.ndarray, k: int) -> np.ndarray:
    # Integer pixel centres: pixel x covers [x-0.5, x+0.5], so after a k-fold enlargement its centre is k*x + (k-1)/2.
    return xy * k + (k - 1) / 2.0


def write_overlays(
    dataset: str | Path, out_dir: str | Path, max_pairs: int = 8, max_lines: int = 150, seed: int = 0
) -> list[Path]:
    """Draw labels for a visual check (no ground truth needed).

    Per clip, ``max_pairs`` sampled pairs: frames s and t side by side with up to ``max_lines``
    correspondences as lines, coloured by index after sorting by source row (so a wrong label
    shows as a line whose colour is out of place). And per stored frame, every label point that falls
    in it (x_s where it is a pair's source, x_t where it is the target): the shard stores no 3D points,
    and these are where the reconstruction's points project, as far as the labels go.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    written = []
    for clip in iter_clips(dataset):
        for p in _pick_pairs(len(clip.pairs), max_pairs, rng):
            s, t = (int(v) for v in clip.pairs[p])
            c = clip.corr_of(p)
            total = len(c)
            if len(c) > max_lines:
                c = c[np.sort(rng.choice(len(c), max_lines, replace=False))]
            c = c[np.lexsort((c[:, 0], c[:, 1]))]  # index runs top to bottom: crossings stand out
            k = max(1, int(np.ceil(_OVERLAY_MIN_WIDTH / (2 * clip.width))))
            a, b = _enlarged(clip.read_frame(s), k), _enlarged(clip.read_frame(t), k)
            canvas = np.concatenate([a, b], axis=1).copy()
            w = a.shape[1]
            for _k, (col, row) in enumerate(zip(_colours(len(c)), _scaled(c, k), strict=False)):
                colour = tuple(int(v) for v in col)
                p0 = (int(round(row[0])), int(round(row[1])))
                p1 = (int(round(row[2])) + w, int(round(row[3])))
                cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
                cv2.circle(canvas, p0, 2, colour, -1, cv2.LINE_AA)
                cv2.circle(canvas, p1, 2, colour, -1, cv2.LINE_AA)
            path = (
                out
                / f"{clip.clip_id}_pair{int(p):05d}_f{int(clip.frame_ids[s])}-{int(clip.frame_ids[t])}.png"
            )
            shown = f"all {total}" if len(c) == total else f"{len(c)} of {total} (random subsample)"
            canvas = _titled(canvas, [
                f"{clip.clip_id} ({clip.domain}, {clip.label_type}) pair {int(p)}: "
                f"frame {int(clip.frame_ids[s])} (left) -> frame {int(clip.frame_ids[t])} (right)",
                f"{shown} labels drawn", ], legend=True)
            _write_png(path, canvas)
            written.append(path)
        pts: dict[int, list[np.ndarray]] = {}
        for p in range(len(clip.pairs)):
            s, t = (int(v) for v in clip.pairs[p])
            c = clip.corr_of(p)
            pts.setdefault(s, []).append(c[:, :2])
            pts.setdefault(t, []).append(c[:, 2:])
        for i in sorted(pts)[:max_pairs]:
            k = max(1, int(np.ceil(_OVERLAY_MIN_WIDTH / clip.width)))
            img = _enlarged(clip.read_frame(i), k).copy()
            xy = np.unique(np.rint(np.concatenate(pts[i])).astype(np.int64), axis=0)
            for x, y in np.rint(_scaled(xy, k)).astype(np.int64):
                cv2.circle(img, (int(x), int(y)), max(1, k // 2), (0, 255, 0), -1)
            path = out / f"{clip.clip_id}_frame{int(clip.frame_ids[i]):06d}_points.png"
            img = _titled(img, [f"{clip.clip_id} ({clip.domain}) frame {int(clip.frame_ids[i])}",
                                f"green: the {len(xy)} pixels holding a label point of any pair"], legend=False)
            _write_png(path, img)
            written.append(path)
    return written


# ---- audit against a reference reconstruction (``--gt-format ddl`` / ``colmap``) --------------------

REFERENCE_FORMATS = ("ddl", "colmap")


def local_affine_transfer(src: np.ndarray, dst: np.ndarray, query: np.ndarray, k: int = 8,
                          max_dist: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Where the labels ``src -> dst`` (N,2 each) send each ``query`` point (Q,2): the affine map
    fitted (least squares) to the ``k`` labels nearest the query by ``src``. Also returns each fit's
    RMS residual on its own ``k`` labels. NaN where fewer than 3 labels, or a neighbour beyond
    ``max_dist`` px, or a degenerate (collinear) neighbourhood."""
    from scipy.spatial import cKDTree

    q = np.asarray(query, np.float64).reshape(-1, 2)
    out = np.full((len(q), 2), np.nan)
    res = np.full(len(q), np.nan)
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    k = min(int(k), len(src))
    if k < 3 or not len(q):
        return out, res
    dist, idx = cKDTree(src).query(q, k=k)
    dist, idx = dist.reshape(len(q), k), idx.reshape(len(q), k)
    s, d = src[idx], dst[idx]  # (Q,k,2)
    c = s.mean(axis=1, keepdims=True)
    A = np.concatenate([s - c, np.ones((len(q), k, 1))], axis=2)  # (Q,k,3)
    M = np.einsum("qki,qkj->qij", A, A)
    cov = M[:, :2, :2] / k
    spread = np.trace(cov, axis1=1, axis2=2)
    ok = (dist[:, -1] <= max_dist) & (np.linalg.det(cov) > 1e-6 * np.maximum(spread, 1e-12) ** 2)
    if ok.any():
        coef = np.linalg.solve(M[ok], np.einsum("qki,qkj->qij", A[ok], d[ok]))  # (n,3,2)
        qh = np.concatenate([q[ok] - c[ok, 0], np.ones((int(ok.sum()), 1))], axis=1)
        out[ok] = np.einsum("qi,qij->qj", qh, coef)
        fit = np.einsum("qki,qij->qkj", A[ok], coef) - d[ok]
        res[ok] = np.sqrt(np.mean(np.sum(fit**2, axis=2), axis=1))
    return out, res


def _reference_frame_map(clip: ClipData, ref: Any) -> np.ndarray:
    """Reference frame index of every stored frame of ``clip`` (-1 where the reference has none): by
    source frame number where both have them (frames named by number), else by source frame index."""
    meta = clip_meta(clip.provenance)
    nums = meta.get("source_frame_numbers")
    ref_nums = ref.frame_numbers
    if nums is not None and ref_nums is not None and len(nums) == len(clip.frame_ids):
        where = {int(n): i for i, n in enumerate(ref_nums)}
        return np.array([where.get(int(n), -1) for n in nums], np.int64)
    idx = gt_frame_indices(clip)
    return np.where((idx >= 0) & (idx < len(ref.frames)), idx, -1).astype(np.int64)


def reference_pair_errors(clip: ClipData, p: int, ref_model: Any, ref_s: int, ref_t: int, sx: float, sy: float,
                          k: int, max_dist: float) -> dict[str, np.ndarray]:
    """The 2-D check of one labelled pair against the reference: its 3-D points seen in both frames are
    projected with the reference cameras (full resolution), the source projection is scaled to the
    clip and sent through the local affine map of the pair's ``k`` nearest labels; the error is its
    distance to the target projection, in clip px and full-resolution px. Also the fits' residuals."""
    from endomix.labels.sfm.colmap import project

    m = ref_model
    tp = m.track_point
    in_s = np.zeros(len(m.points3D), bool)
    in_t = np.zeros(len(m.points3D), bool)
    in_s[tp[m.track_frames == ref_s]] = True
    in_t[tp[m.track_frames == ref_t]] = True
    pts = m.points3D[in_s & in_t]
    empty = {"err_clip": np.zeros(0), "err_full": np.zeros(0), "fit_clip": np.zeros(0), "fit_full": np.zeros(0)}
    if not len(pts):
        return empty
    xy = []
    for f in (ref_s, ref_t):
        T = m.pose(f)
        uv, z = project(pts @ T[:3, :3].T + T[:3, 3], m.camera_model, m.K, m.dist)
        uv[z <= 0] = np.nan
        xy.append(uv)
    corr = clip.corr_of(p).astype(np.float64)
    pred, fit = local_affine_transfer(corr[:, :2], corr[:, 2:], scale_points(xy[0], sx, sy), k, max_dist)
    ok = np.all(np.isfinite(pred), axis=1) & np.all(np.isfinite(xy[1]), axis=1)
    if not ok.any():
        return empty
    pred, fit, src_t = pred[ok], fit[ok], xy[1][ok]
    pred_full = scale_points(pred, 1.0 / sx, 1.0 / sy)  # the inverse of the resize's pixel map
    s_mean = (sx + sy) / 2.0
    return {"err_clip": np.linalg.norm(pred - scale_points(src_t, sx, sy), axis=1),
            "err_full": np.linalg.norm(pred_full - src_t, axis=1), "fit_clip": fit, "fit_full": fit / s_mean}


def _ref_stats(err: np.ndarray) -> dict[str, Any]:
    st = error_stats(err)
    return {"n": st["n"], "median": st["median"], "p95": st["p95"], "within_1px": st["within_1px"],
            "within_3px": st["within_3px"], "within_5px": st["within_5px"]}


def audit_against_reference(dataset: str | Path, reference: list[str | Path], fmt: str,
                            images: str | Path | None = None, max_pairs: int | None = None, seed: int = 0,
                            k: int = 8, max_dist_frac: float = 0.05) -> dict[str, Any]:
    """Audit a dataset's labels against a reference reconstruction (a ddl sequence or a COLMAP model;
    docs/audit.md, "Against a reference reconstruction").

    Per clip: the share of the sequence's frames registered in both, the focal against the
    reference's, the cameras aligned to the reference's (as :func:`align_trajectory`), and the 2-D
    check (:func:`reference_pair_errors`; neighbours within ``max_dist_frac`` of the clip's long
    side), by gap, in full-resolution and clip px. The check's floor: the reference's reprojection
    error of its own points (COLMAP: the median over its observations; ddl: not available, its
    observations are projections), and the residual of the local affine fits.
    """
    from endomix.labels.sfm.model_io import read_model

    if fmt not in REFERENCE_FORMATS:
        raise InputError(f"--gt-format {fmt}: a reference reconstruction is ddl or colmap")
    if images is not None and len(reference) > 1:
        raise InputError("--images names the image folder of one reference; pass one --ground-truth with it")
    refs = [read_model(r, fmt, images) for r in reference]
    rng = np.random.default_rng(seed)
    clips_out, pooled = [], {"err_full": [], "err_clip": [], "fit_full": [], "gap": []}
    for clip in iter_clips(dataset):
        if clip.label_type != "sfm" or clip.K is None or clip.cam_from_world is None:
            log.warning("%s: not an SfM clip with cameras; skipped", clip.clip_id)
            continue
        maps = [_reference_frame_map(clip, r) for r in refs]
        best = int(np.argmax([np.sum(mp >= 0) for mp in maps]))
        ref, fmap = refs[best], maps[best]
        if not np.any(fmap >= 0):
            raise InputError(f"clip {clip.clip_id}: none of its frames is in the reference {ref.provenance['path']} "
                             "(matched by frame number, else by frame index)")
        m = ref.model
        sx, sy = clip.width / m.width, clip.height / m.height
        ref_reg = set(int(f) for f in m.frame_ids)
        in_both = np.array([f >= 0 and int(f) in ref_reg for f in fmap])
        n_total = clip_frame_count(clip)
        # the focal against the reference's, at full resolution
        f_clip = float(clip.K[0][0, 0]) / sx
        f_ref = float(m.K[0, 0])
        both = np.flatnonzero(in_both)
        align = align_trajectory(clip.cam_from_world[both], np.stack([m.pose(int(fmap[i])) for i in both])) \
            if len(both) else {"frames": 0}
        errs: dict[str, list] = {"err_full": [], "err_clip": [], "fit_full": [], "fit_clip": [], "gap": []}
        sel = _pick_pairs(len(clip.pairs), max_pairs, rng)
        pair_gaps = []
        for p in sel:
            a, b = (int(v) for v in clip.pairs[p])
            if not (in_both[a] and in_both[b]):
                continue
            gap = abs(int(clip.frame_ids[b]) - int(clip.frame_ids[a]))
            pair_gaps.append(gap)
            r = reference_pair_errors(clip, int(p), m, int(fmap[a]), int(fmap[b]), sx, sy, k,
                                      max_dist_frac * max(clip.width, clip.height))
            for key in ("err_full", "err_clip", "fit_full", "fit_clip"):
                errs[key].append(r[key])
            errs["gap"].append(np.full(len(r["err_full"]), gap))
        cat = {key: (np.concatenate(v) if v else np.zeros(0)) for key, v in errs.items()}
        by_gap = []
        pg = np.asarray(pair_gaps, np.int64)
        for lo, hi in GAP_BINS:
            top = hi if hi is not None else np.iinfo(np.int64).max
            npairs = int(np.sum((pg >= lo) & (pg <= top)))
            if npairs == 0:
                continue
            g = (cat["gap"] >= lo) & (cat["gap"] <= top)
            by_gap.append({"gap": f"{lo}-{hi}" if hi is not None else f">={lo}", "pairs": npairs,
                           "points_per_pair": float(g.sum() / npairs),
                           "full_px": _ref_stats(cat["err_full"][g]), "clip_px": _ref_stats(cat["err_clip"][g])})
        floor = ref.provenance.get("reprojection_error_median_px")
        clips_out.append({
            "clip": clip.clip_id, "reference": ref.provenance["path"], "reference_format": ref.provenance["format"],
            "size": [clip.width, clip.height], "reference_size": [m.width, m.height],
            "frames_total": n_total, "registered": int(len(clip.frame_ids)), "reference_registered": len(ref_reg),
            "registered_both": int(in_both.sum()), "registered_both_ratio": float(in_both.sum() / max(n_total, 1)),
            "focal": f_clip, "reference_focal": f_ref, "focal_rel_err": f_clip / f_ref - 1.0,
            "alignment": align, "pairs_checked": int(len(pair_gaps)),
            "full_px": _ref_stats(cat["err_full"]), "clip_px": _ref_stats(cat["err_clip"]), "by_gap": by_gap,
            "floor": {"reference_reprojection_median_px": floor,
                      "reference_reprojection_note": None if floor is not None else
                      "not available: the ddl layout stores no 2-D observations (they are the points' projections)",
                      "affine_fit_residual_median_full_px": float(np.median(cat["fit_full"])) if len(cat["fit_full"])
                      else None,
                      "affine_fit_residual_median_clip_px": float(np.median(cat["fit_clip"])) if len(cat["fit_clip"])
                      else None},
        })
        for key in ("err_full", "err_clip", "fit_full", "gap"):
            pooled[key].append(cat[key])
    if not clips_out:
        raise InputError(f"{dataset}: no SfM clip with cameras to audit against the reference")
    allv = {key: (np.concatenate(v) if v else np.zeros(0)) for key, v in pooled.items()}
    overall = {"full_px": _ref_stats(allv["err_full"]), "clip_px": _ref_stats(allv["err_clip"]),
               "affine_fit_residual_median_full_px": float(np.median(allv["fit_full"])) if len(allv["fit_full"])
               else None}
    return {"dataset": str(dataset), "gt_format": fmt, "k": k, "max_dist_frac": max_dist_frac,
            "clips": clips_out, "overall": overall}


REFERENCE_COLUMNS = ["clip", "registered_both", "focal", "reference_focal", "focal_rel_err", "pairs_checked",
                     "n", "median_full_px", "within_3px_full", "median_clip_px", "within_1px_clip", "floor_full_px"]


def reference_rows(summary: dict[str, Any]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The printed tables of :func:`audit_against_reference`: one row per clip, one per (clip, gap)."""
    rows, gaps = [], []

    def fmt(v: Any) -> Any:
        return "-" if v is None else v

    for c in summary["clips"]:
        fl = c["floor"]
        rows.append({"clip": c["clip"], "registered_both": f"{c['registered_both']}/{c['frames_total']}",
                     "focal": round(c["focal"], 2), "reference_focal": round(c["reference_focal"], 2),
                     "focal_rel_err": f"{100 * c['focal_rel_err']:+.2f}%", "pairs_checked": c["pairs_checked"],
                     "n": c["full_px"]["n"], "median_full_px": fmt(c["full_px"]["median"]),
                     "within_3px_full": fmt(c["full_px"]["within_3px"]), "median_clip_px": fmt(c["clip_px"]["median"]),
                     "within_1px_clip": fmt(c["clip_px"]["within_1px"]),
                     "floor_full_px": fmt(fl["reference_reprojection_median_px"])})
        for g in c["by_gap"]:
            gaps.append({"clip": c["clip"], "gap": g["gap"], "pairs": g["pairs"],
                         "points_per_pair": round(g["points_per_pair"], 1),
                         "median_full_px": fmt(g["full_px"]["median"]),
                         "within_3px_full": fmt(g["full_px"]["within_3px"]),
                         "median_clip_px": fmt(g["clip_px"]["median"]), "p95_clip_px": fmt(g["clip_px"]["p95"])})
    return rows, gaps
