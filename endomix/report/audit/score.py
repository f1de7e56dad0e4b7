"""Scoring labels against ground-truth depth and poses (:func:`audit_dataset`) and its tables."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.geometry import relative_pose, scale_intrinsics, scale_points
from endomix.labels.depth import reproject, sample_depth_checked, target_checks
from endomix.report.audit.align import align_trajectory
from endomix.report.audit.clips import ClipData, clip_frame_count, clip_meta, gt_frame_indices, iter_clips, pick_pairs
from endomix.report.audit.config import AuditConfig
from endomix.report.audit.self_audit import self_audit

log = logging.getLogger(__name__)

THRESHOLDS_PX = (1.0, 3.0, 5.0)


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
        sel = pick_pairs(len(clip.pairs), cfg.max_pairs, rng)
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

