"""`endomix eval`: matching metrics against ground truth and the paper's, export-then-score.

Modules, in dependency order: ``config`` (EvalConfig), ``groundtruth`` (PairTruth: where source
points truly go), ``metrics`` (KR, HEA, precision, coverage, pose AUC: pure functions), ``motion``
(motion labels, MDPA direction), ``baselines`` and ``methods`` (what is evaluated), ``sources`` (the
pairs of each data source), ``export`` (matches to files), ``score`` (metrics from the files),
``report`` (the table), ``runner`` (``evaluate`` = export then score). See docs/evaluation.md and
the docstring of :mod:`matcher.eval.runner` for the Python API.
"""

from endomix.geometry import project_h
from matcher.eval.config import EvalConfig
from matcher.eval.export import export_matches
from matcher.eval.methods import EndoMatcherMethod, build_methods, endomatcher_name
from matcher.eval.metrics import estimate_homography, gap_bucket, homography_accuracy, keep_ratio
from matcher.eval.motion import (
    DIRECTIONS,
    MotionItem,
    direction_from_figures,
    load_motion_labels,
    motion_figures,
    predict_direction,
)
from matcher.eval.report import NO_GROUND_TRUTH, EvalReport, gt_summary
from matcher.eval.runner import evaluate, score
from matcher.eval.sources import depth_pairs

__all__ = ["DIRECTIONS", "NO_GROUND_TRUTH", "EndoMatcherMethod", "EvalConfig", "EvalReport", "MotionItem",
           "build_methods", "depth_pairs", "direction_from_figures", "endomatcher_name", "estimate_homography",
           "evaluate", "export_matches", "gap_bucket", "gt_summary", "homography_accuracy", "keep_ratio",
           "load_motion_labels", "motion_figures", "predict_direction", "project_h", "score"]
