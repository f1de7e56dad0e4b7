"""`endomix eval`: the paper's matching metrics and the metrics against ground truth (docs/evaluation.md)."""

from matcher.eval.runner import (
    EndoMatcherMethod,
    EvalConfig,
    EvalReport,
    build_methods,
    evaluate,
    homography_accuracy,
    keep_ratio,
    load_motion_labels,
    predict_direction,
    project_h,
)

__all__ = ["EndoMatcherMethod", "EvalConfig", "EvalReport", "build_methods", "evaluate", "homography_accuracy",
           "keep_ratio", "load_motion_labels", "predict_direction", "project_h"]
