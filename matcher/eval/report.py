"""The table of one evaluation: rows per method, rows per method and gap bucket, details and data."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from endomix.config import to_dict
from matcher.eval.config import EvalConfig
from matcher.eval.metrics import gap_bucket, keep_ratio, pose_auc
from matcher.eval.score import Scored


def gt_summary(records: Sequence[dict[str, Any]], cfg: EvalConfig) -> dict[str, Any]:
    """Ground-truth metrics over pair records: precision, correct@t, coverage, unscored share, pose AUC."""
    out: dict[str, Any] = {"gt_pairs": len(records)}
    for t in cfg.precision_thresholds:
        out[f"P@{t:g}"] = float(np.mean([r[f"P@{t:g}"] for r in records])) if records else None
    out[f"correct@{cfg.correct_threshold:g}"] = float(np.mean([r["correct"] for r in records])) if records else None
    cov = [r["coverage"] for r in records if r["coverage"] is not None]
    out["coverage"] = float(np.mean(cov)) if cov else None
    n_all = sum(r["N_pt"] for r in records)
    out["unscored"] = 100.0 * (n_all - sum(r["scored"] for r in records)) / n_all if n_all else None
    poses = [r["pose_error"] for r in records if r["pose_error"] is not None]
    out["pose_pairs"] = len(poses)
    for k, v in pose_auc(poses, cfg.pose_thresholds).items():
        out[k] = v if poses else None
    return out


@dataclass
class EvalReport:
    """The table: ``rows`` (one per method, ``columns`` in order; None = the method or data cannot give
    it) and ``buckets`` (one row per method and gap bucket, ``bucket_columns``), per-method details
    (``details[name]["pairs"]`` holds every ground-truth pair record), the data and the config."""

    rows: list[dict[str, Any]]
    columns: list[str]
    details: dict[str, Any]
    data: dict[str, Any]
    config: dict[str, Any]
    buckets: list[dict[str, Any]] = field(default_factory=list)
    bucket_columns: list[str] = field(default_factory=list)


#: Columns measured without ground truth (the paper's protocol: RANSAC self-consistency, speed).
NO_GROUND_TRUTH = ("pairs", "N_pt", "N_inlier", "KR", "FPS", "FPS/1K")


def build_report(scored: Scored, cfg: EvalConfig) -> EvalReport:
    """The report of scored methods: the columns the data allows, then one row per method."""
    accs, data = scored.accs, scored.data
    sequences = any(s.kind == "sequence" for s in scored.sources)
    motion = any(s.kind == "motion" for s in scored.sources)
    has_hea = scored.has_hea
    has_gt = any(acc.gt for acc in accs)
    has_pose = any(r["pose_error"] is not None for acc in accs for r in acc.gt)
    has_pck = any(acc.pck for acc in accs)
    gt_cols = []
    if has_gt:
        gt_cols += [f"P@{t:g}" for t in cfg.precision_thresholds]
        gt_cols += [f"correct@{cfg.correct_threshold:g}", "coverage", "unscored"]
    if has_pose:
        gt_cols += [f"AUC@{t:g}" for t in cfg.pose_thresholds]
    columns = ["method"]
    if sequences or has_gt:
        columns += ["pairs", "N_pt", "N_inlier", "KR"]
    columns += gt_cols
    if has_pck:
        columns += [f"PCK@{t:g}" for t in cfg.pck_thresholds]
    if has_hea:
        columns += [f"HEA@{t:g}" for t in cfg.hea_thresholds]
    if motion:
        columns += ["MDPA"]
    columns += ["FPS", "FPS/1K"]
    rows, details, buckets = [], {}, []
    bucket_columns = ["method", "gap", "gt_pairs", *gt_cols, "N_pt", "KR"]
    for name, dense, acc in zip(scored.names, scored.dense, accs, strict=True):
        row: dict[str, Any] = {"method": name}
        if sequences or has_gt:
            row.update(pairs=len(acc.npt), N_pt=float(np.mean(acc.npt)) if acc.npt else 0.0,
                       N_inlier=float(np.mean(acc.ninl)) if acc.ninl else 0.0,
                       KR=float(np.mean(acc.kr)) if acc.kr else 0.0)
        if has_gt:
            summary = gt_summary(acc.gt, cfg)
            row.update({c: summary.get(c) for c in gt_cols})
            order = [gap_bucket(lo, cfg.gap_buckets) for lo, _ in cfg.gap_buckets] + ["other", "synthetic"]
            for b in order:
                recs = [r for r in acc.gt if r["bucket"] == b]
                if recs:
                    bs = gt_summary(recs, cfg)
                    buckets.append({"method": name, "gap": b, "gt_pairs": len(recs),
                                    **{c: bs.get(c) for c in gt_cols},
                                    "N_pt": float(np.mean([r["N_pt"] for r in recs])),
                                    "KR": float(np.mean([keep_ratio(r["N_inlier"], r["N_pt"]) for r in recs]))})
        pck = acc.pck_summary(cfg.pck_thresholds)
        if has_pck:
            for t in cfg.pck_thresholds:
                row[f"PCK@{t:g}"] = pck["mean"][f"pck@{t:g}"] if pck else None
        if has_hea:
            for t in cfg.hea_thresholds:
                row[f"HEA@{t:g}"] = float(np.mean([h[f"HEA@{t:g}"] for h in acc.hea])) if acc.hea else 0.0
        if motion:
            row["MDPA"] = 100.0 * float(np.mean(acc.mdpa)) if acc.mdpa else 0.0
        fps = acc.timed_pairs / acc.time_s if acc.time_s > 0 else 0.0
        mean_matches = acc.timed_matches / acc.timed_pairs if acc.timed_pairs else 0.0
        row["FPS"] = fps
        row["FPS/1K"] = fps * mean_matches / 1000.0
        rows.append(row)
        details[name] = {**acc.details, "timed_pairs": acc.timed_pairs, "time_s": acc.time_s,
                         "mean_matches": mean_matches, "pck": pck,
                         "pck_at": "labelled points" if dense else "own matches",
                         "pairs": acc.gt}
    data["no_ground_truth"] = [c for c in columns if c in NO_GROUND_TRUTH]
    return EvalReport(rows, columns, details, data, to_dict(cfg), buckets, bucket_columns if buckets else [])
