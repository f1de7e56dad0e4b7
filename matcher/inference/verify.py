"""Geometric verification: RANSAC on the fundamental matrix or a homography."""

from __future__ import annotations

import cv2
import numpy as np


def ransac_inliers(xy0: np.ndarray, xy1: np.ndarray, method: str = "fundamental", threshold: float = 5.0,
                   confidence: float = 0.999, max_iters: int = 10000) -> np.ndarray:
    """RANSAC inlier mask (M,) bool: fundamental matrix (>= 8 matches) or homography (>= 4).

    Too few matches, or a failed estimate, gives no inliers. OpenCV's RANSAC seeds its own
    generator on every call, so the mask is deterministic.
    """
    n = len(xy0)
    need = 8 if method == "fundamental" else 4
    if n < need:
        return np.zeros(n, bool)
    p0 = np.ascontiguousarray(xy0, np.float64)
    p1 = np.ascontiguousarray(xy1, np.float64)
    if method == "fundamental":
        _, mask = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, threshold, confidence, max_iters)
    else:
        _, mask = cv2.findHomography(p0, p1, cv2.RANSAC, threshold, maxIters=max_iters, confidence=confidence)
    if mask is None or len(mask) != n:
        return np.zeros(n, bool)
    return mask.ravel().astype(bool)
