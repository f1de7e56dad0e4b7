"""The self-audit: what a user can check without ground truth (stored label quality, camera trust),
and the flags it raises."""

from __future__ import annotations

from typing import Any

import numpy as np

from endomix.report.audit.clips import ClipData, clip_frame_count
from endomix.report.audit.config import AuditConfig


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

