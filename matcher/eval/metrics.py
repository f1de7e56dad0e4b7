"""Metrics of matches: the paper's KR and HEA, and against ground truth precision, correct matches,
coverage, relative pose AUC (pure functions of matches, ground truth and thresholds).

Definitions (docs/evaluation.md, "Metrics against ground truth"):

- the **error** of a match ``(x_s, x_t)`` is ``|| x_t - GT(x_s) ||`` in model-input pixels (both
  measured in the ``size x size`` input every method sees, as PCK); a match whose source point has
  no ground truth (:meth:`matcher.eval.groundtruth.PairTruth.transfer`) is *unscorable* and counted
  apart;
- **precision@t** (t = 1, 3, 5 px): correct matches / scorable matches of a pair; a pair without
  any scorable match scores 0 (returning nothing is not rewarded);
- **correct@3**: the number of matches within 3 px;
- **coverage**: the source image is cut into cells of ``cell`` model-input px (16: a 24 x 24 grid
  at 384); a cell is *shared* when a grid point in it (every cell / 4 px) has ground truth, and
  *covered* when it holds the source point of a correct (3 px) match; coverage = covered / shared;
- **pose error**: the essential matrix from the matches (``cv2.findEssentialMat`` on points
  normalised by K, RANSAC threshold ``threshold_px`` divided by the mean focal length, the best of
  its solutions by ``cv2.recoverPose`` inliers), then ``max(angle(R, R_gt), angle(t, t_gt))`` in
  degrees with the translation's sign ambiguity removed (``min(e, 180 - e)``): the definition of
  LoFTR and glue-factory. Fewer than 5 matches or a failed estimate: infinite error;
- **pose AUC@t** (t = 5, 10, 20 deg): the area under the recall-error curve up to t, divided by t
  (LoFTR's ``error_auc``: errors sorted with a leading 0, recall from 0 to 1, trapezoids).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.geometry import project_h
from matcher.eval.groundtruth import PairTruth, shared_grid


def match_errors(truth: PairTruth, xy0: np.ndarray, xy1: np.ndarray, size: int) -> np.ndarray:
    """Error (N,) of each match in model-input px (``size x size``); NaN where unscorable."""
    gt, ok = truth.transfer(xy0)
    h, w = truth.mask_t.shape
    d = (np.asarray(xy1, np.float64).reshape(-1, 2) - gt) * np.array([size / w, size / h])
    err = np.linalg.norm(d, axis=1)
    err[~ok] = np.nan
    return err


def precision(err: np.ndarray, thresholds: Sequence[float]) -> dict[str, float]:
    """Precision@t in percent over the scorable matches (0 when none is scorable)."""
    e = err[np.isfinite(err)]
    return {f"P@{t:g}": (100.0 * float(np.mean(e <= t)) if len(e) else 0.0) for t in thresholds}


def _cells(xy: np.ndarray, shape: tuple[int, int], size: int, cell: float) -> np.ndarray:
    h, w = shape
    # Model-input pixel u = (x + 0.5) * size / w - 0.5; cell k covers u + 0.5 in [k cell, (k + 1) cell).
    cx = np.floor((xy[:, 0] + 0.5) * size / w / cell).astype(np.int64)
    cy = np.floor((xy[:, 1] + 0.5) * size / h / cell).astype(np.int64)
    return cy * 100003 + cx


def shared_cells(truth: PairTruth, size: int, cell: float) -> np.ndarray:
    """Ids of the source cells (``cell`` model-input px) that hold ground truth."""
    h, w = truth.mask_s.shape
    step = cell / 4.0 * min(w, h) / size
    xy = shared_grid(truth.mask_s, step)
    _, ok = truth.transfer(xy)
    return np.unique(_cells(xy[ok], (h, w), size, cell))


def coverage(truth: PairTruth, xy0: np.ndarray, err: np.ndarray, size: int, cell: float = 16.0,
             threshold: float = 3.0, shared: np.ndarray | None = None) -> float | None:
    """Share (percent) of the shared source cells holding a correct match; None without shared cells."""
    shared = shared_cells(truth, size, cell) if shared is None else shared
    if len(shared) == 0:
        return None
    good = np.isfinite(err) & (err <= threshold)
    hit = np.unique(_cells(np.asarray(xy0, np.float64).reshape(-1, 2)[good], truth.mask_s.shape, size, cell))
    return 100.0 * float(np.isin(shared, hit).sum()) / len(shared)


def estimate_relative_pose(xy0: np.ndarray, xy1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                           threshold_px: float = 1.0, confidence: float = 0.99999
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(R, t, inliers) of camera 1 from camera 0 via the essential matrix; None when it fails."""
    if len(xy0) < 5:
        return None
    p0 = (np.asarray(xy0, np.float64) - K0[[0, 1], [2, 2]]) / K0[[0, 1], [0, 1]]
    p1 = (np.asarray(xy1, np.float64) - K1[[0, 1], [2, 2]]) / K1[[0, 1], [0, 1]]
    thr = threshold_px / np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    try:
        E, mask = cv2.findEssentialMat(p0, p1, np.eye(3), threshold=thr, prob=confidence, method=cv2.RANSAC)
        if E is None or mask is None:
            return None
        best, ret = 0, None
        for Ei in np.split(E, len(E) // 3):
            n, R, t, _ = cv2.recoverPose(Ei, p0, p1, np.eye(3), 1e9, mask=mask.copy())
            if n > best:
                best, ret = n, (R, t[:, 0], mask.ravel() > 0)
    except cv2.error:  # degenerate input (e.g. x_t = x_s for every match): no pose
        return None
    return ret


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two vectors (0 when one is zero)."""
    n = np.linalg.norm(a) * np.linalg.norm(b)
    if n < 1e-12:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / n, -1.0, 1.0))))


def relative_pose_error(T_ts: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """(rotation error, translation direction error) in degrees, LoFTR's definition."""
    t_err = angle_between(t, T_ts[:3, 3])
    t_err = min(t_err, 180.0 - t_err)  # the essential matrix fixes t only up to sign
    if np.linalg.norm(T_ts[:3, 3]) < 1e-12:  # no baseline: the direction is undefined
        t_err = 0.0
    cos = (np.trace(R.T @ T_ts[:3, :3]) - 1.0) / 2.0
    r_err = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return r_err, t_err


def pose_error(truth: PairTruth, xy0: np.ndarray, xy1: np.ndarray, threshold_px: float = 1.0,
               confidence: float = 0.99999) -> float:
    """max(rotation, translation) angular error (deg) of the pose from the matches; inf on failure."""
    est = estimate_relative_pose(xy0, xy1, truth.K_s, truth.K_t, threshold_px, confidence)
    if est is None:
        return float("inf")
    r_err, t_err = relative_pose_error(truth.T_ts, est[0], est[1])
    return max(r_err, t_err)


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = (5.0, 10.0, 20.0)) -> dict[str, float]:
    """AUC@t in percent of the pose-error recall curve (LoFTR's / glue-factory's integration)."""
    e = np.sort(np.nan_to_num(np.asarray(errors, np.float64), nan=np.inf))
    if len(e) == 0:
        return {f"AUC@{t:g}": 0.0 for t in thresholds}
    e = np.concatenate([[0.0], e])
    recall = np.linspace(0.0, 1.0, len(e))
    out = {}
    for t in thresholds:
        last = int(np.searchsorted(e, t))
        x = np.concatenate([e[:last], [t]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        out[f"AUC@{t:g}"] = 100.0 * float(np.trapezoid(y, x)) / t
    return out


def keep_ratio(n_inlier: int, n_pt: int) -> float:
    """KR in percent: 100 * N_inlier / N_pt (0 when there is no match)."""
    return 100.0 * n_inlier / n_pt if n_pt > 0 else 0.0


def homography_accuracy(H_est: np.ndarray | None, H_true: np.ndarray, mask: np.ndarray,
                        thresholds: Sequence[float] = (3.0, 5.0)) -> dict[str, float]:
    """HEA@t in percent: share of the reference image's FOV pixels (``mask`` true) whose projection by
    ``H_est`` lies within t px of their projection by ``H_true``. A missing estimate scores 0."""
    if H_est is None:
        return {f"HEA@{t:g}": 0.0 for t in thresholds}
    ys, xs = np.nonzero(np.asarray(mask, bool))
    if len(xs) == 0:
        raise InputError("HEA needs a non-empty FOV mask of the reference image")
    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    err = np.linalg.norm(project_h(H_est, pts) - project_h(H_true, pts), axis=1)
    err[~np.isfinite(err)] = np.inf
    return {f"HEA@{t:g}": 100.0 * float(np.mean(err <= t)) for t in thresholds}


def estimate_homography(xy0: np.ndarray, xy1: np.ndarray, threshold: float = 3.0, max_iters: int = 10000,
                        confidence: float = 0.999) -> np.ndarray | None:
    """cv2.findHomography with RANSAC on the matches; None with fewer than 4 or on failure."""
    if len(xy0) < 4:
        return None
    H, _ = cv2.findHomography(np.asarray(xy0, np.float64), np.asarray(xy1, np.float64), cv2.RANSAC, threshold,
                              maxIters=max_iters, confidence=confidence)
    if H is None or not np.all(np.isfinite(H)):
        return None
    return H


def gap_bucket(gap: int | None, buckets: Sequence[tuple[int, int]]) -> str:
    """The bucket label of a frame gap: "1-5", ...; "synthetic" without a gap; "other" outside all."""
    if gap is None:
        return "synthetic"
    for lo, hi in buckets:
        if lo <= abs(gap) <= hi:
            return f"{lo}-{hi}"
    return "other"
