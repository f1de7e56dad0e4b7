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

Modules, by job: ``config`` (:class:`AuditConfig`, the self-audit's calibrated limits), ``clips``
(the clips as read back, mapped to their source frames), ``align`` (the similarity alignment of
cameras), ``score`` (scoring against ground truth: :func:`audit_dataset` and its tables),
``reference`` (against a ddl or COLMAP reconstruction: :func:`audit_against_reference`),
``self_audit`` (the flags without ground truth) and ``plots`` (error plots, label overlays). This
package re-exports their public names, so ``from endomix.report.audit import ...`` is the API.
"""

from endomix.report.audit.align import align_trajectory, camera_centres, umeyama
from endomix.report.audit.clips import ClipData, clip_frame_count, clip_meta, gt_frame_indices, iter_clips, pick_pairs
from endomix.report.audit.config import (
    OBSERVED_BOTH_LIMITS,
    OBSERVED_BOTH_LIMITS_UNCOMPLETED,
    RESIDUAL_P95_LIMITS,
    RESIDUAL_P95_LIMITS_UNCOMPLETED,
    AuditConfig,
)
from endomix.report.audit.plots import write_overlays, write_plots
from endomix.report.audit.reference import (
    REFERENCE_COLUMNS,
    REFERENCE_FORMATS,
    audit_against_reference,
    local_affine_transfer,
    reference_pair_errors,
    reference_rows,
)
from endomix.report.audit.score import (
    GAP_BINS,
    GAP_COLUMNS,
    GT_HIDDEN,
    GT_UNSCORABLE,
    GT_VISIBLE,
    TABLE_COLUMNS,
    THRESHOLDS_PX,
    AuditResult,
    GroundTruth,
    _open_gt,
    audit_dataset,
    coverage,
    error_stats,
    gap_rows,
    gap_table,
    pair_errors,
    scored_stats,
    table_rows,
)
from endomix.report.audit.self_audit import focal_check_flag, self_audit

__all__ = [
    "GAP_BINS", "GAP_COLUMNS", "GT_HIDDEN", "GT_UNSCORABLE", "GT_VISIBLE", "OBSERVED_BOTH_LIMITS",
    "OBSERVED_BOTH_LIMITS_UNCOMPLETED", "REFERENCE_COLUMNS", "REFERENCE_FORMATS", "RESIDUAL_P95_LIMITS",
    "RESIDUAL_P95_LIMITS_UNCOMPLETED", "TABLE_COLUMNS", "THRESHOLDS_PX", "AuditConfig", "AuditResult", "ClipData",
    "GroundTruth", "_open_gt", "align_trajectory", "audit_against_reference", "audit_dataset", "camera_centres",
    "clip_frame_count", "clip_meta", "coverage", "error_stats", "focal_check_flag", "gap_rows", "gap_table",
    "gt_frame_indices", "iter_clips", "local_affine_transfer", "pair_errors", "pick_pairs", "reference_pair_errors",
    "reference_rows", "scored_stats", "self_audit", "table_rows", "umeyama", "write_overlays", "write_plots",
]
