"""Auditing labels against a reference reconstruction (``--gt-format ddl`` / ``colmap``)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from endomix.errors import InputError
from endomix.geometry import scale_points
from endomix.report.audit.align import align_trajectory
from endomix.report.audit.clips import ClipData, clip_frame_count, clip_meta, gt_frame_indices, iter_clips, pick_pairs
from endomix.report.audit.score import GAP_BINS, error_stats

log = logging.getLogger(__name__)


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
        sel = pick_pairs(len(clip.pairs), max_pairs, rng)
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
