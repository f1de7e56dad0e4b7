"""Camera conventions, implemented once (see docs/conventions.md).

- Pixel centres sit at integer coordinates: pixel (row r, column c) covers [c-0.5, c+0.5) in x and
  its centre is x = c, y = r. (COLMAP's +0.5 convention is converted only in the pycolmap adapter.)
- Intrinsics are a 3x3 matrix K. Poses are ``cam_from_world`` 4x4 matrices: X_cam = T @ X_world.
- Depth is z-depth along the optical axis, in the scene's length unit.
"""

from __future__ import annotations

import cv2
import numpy as np


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """x and y coordinates of every pixel centre, each of shape (height, width), float64."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    return xs, ys


def backproject(xy: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Points (N,2) with z-depths (N,) to camera-frame 3D points (N,3)."""
    xy = np.asarray(xy, dtype=np.float64)
    z = np.asarray(depth, dtype=np.float64)
    x = (xy[:, 0] - K[0, 2]) / K[0, 0]
    y = (xy[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * z, y * z, z], axis=1)


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N,3) to pixels (N,2) and their z-depths (N,)."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = K[0, 0] * p[:, 0] / z + K[0, 2]
        y = K[1, 1] * p[:, 1] / z + K[1, 2]
    return np.stack([x, y], axis=1), z


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N,3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def relative_pose(cam_from_world_a: np.ndarray, cam_from_world_b: np.ndarray) -> np.ndarray:
    """T_b<-a: maps points in camera a's frame to camera b's frame."""
    return cam_from_world_b @ invert_pose(cam_from_world_a)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing an image by (sx, sy), with integer pixel centres.

    A pixel centre x maps to (x + 0.5) * sx - 0.5, so the principal point shifts by the half-pixel
    term as well as scaling.
    """
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    if K.shape == (3, 3):
        K2[0, 1] *= sx
    return K2


def scale_points(xy: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Pixel coordinates after resizing an image by (sx, sy), with integer pixel centres."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([(xy[:, 0] + 0.5) * sx - 0.5, (xy[:, 1] + 0.5) * sy - 0.5], axis=1)


def project_h(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to (N, 2) points; points sent to infinity come back as inf."""
    p = np.asarray(xy, np.float64) @ H[:, :2].T + H[:, 2]
    w = p[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = p[:, :2] / w
    out[~np.isfinite(out).all(axis=1) | (np.abs(w[:, 0]) < 1e-12)] = np.inf
    return out


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, in degrees."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def bilinear_sample(img: np.ndarray, xy: np.ndarray, outside: str = "nan") -> np.ndarray:
    """Sample a (H,W) or (H,W,C) array at (N,2) pixel coordinates, bilinearly: (N,) or (N,C) float64.

    The one bilinear sampler of the toolkit. A point outside [0, W-1] x [0, H-1] gets NaN
    (``outside="nan"``) or, with ``"clamp"``, the value at the nearest point of that rectangle (the
    border value, as for a displacement field). A non-finite point gets NaN either way.
    """
    if outside not in ("nan", "clamp"):
        raise ValueError(f"outside must be 'nan' or 'clamp', got {outside!r}")
    h, w = img.shape[:2]
    x, y = xy[:, 0], xy[:, 1]
    if outside == "clamp":
        x, y = np.clip(x, 0, w - 1), np.clip(y, 0, h - 1)
    out = np.full((len(xy), *img.shape[2:]), np.nan)
    ok = (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    x0 = np.floor(x[ok]).astype(np.int64)
    y0 = np.floor(y[ok]).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx, fy = x[ok] - x0, y[ok] - y0
    if img.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    a = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    b = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    out[ok] = a * (1 - fy) + b * fy
    return out


def inside_mask(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Whether each (N,2) point's nearest pixel centre lies in the image and is true in ``mask``."""
    h, w = mask.shape
    c = np.rint(xy[:, 0])
    r = np.rint(xy[:, 1])
    ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)  # NaN compares false: never inside
    out = np.zeros(len(xy), bool)
    out[ok] = mask[r[ok].astype(np.int64), c[ok].astype(np.int64)]
    return out


def erode_mask(mask: np.ndarray, px: int) -> np.ndarray:
    """A boolean mask shrunk by ``px`` pixels, the image border counting as outside."""
    m = np.asarray(mask, bool)
    if px <= 0:
        return m.copy()
    padded = np.pad(m.astype(np.uint8), px, constant_values=0)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.erode(padded, k)[px:-px, px:-px].astype(bool)


def ransac_inliers(xy0: np.ndarray, xy1: np.ndarray, method: str = "fundamental", threshold: float = 5.0,
                   confidence: float = 0.999, max_iters: int = 10000, seed: int | None = None) -> np.ndarray:
    """RANSAC inlier mask (M,) bool of matches ``xy0`` -> ``xy1``: fundamental matrix (>= 8 matches) or
    homography (>= 4), ``threshold`` in pixels.

    Too few matches, or a failed estimate, gives no inliers. ``seed`` seeds OpenCV's global generator
    first (``cv2.setRNGSeed``), for callers that pin it per pair.
    """
    n = len(xy0)
    need = 8 if method == "fundamental" else 4
    if n < need:
        return np.zeros(n, bool)
    p0 = np.ascontiguousarray(xy0, np.float64)
    p1 = np.ascontiguousarray(xy1, np.float64)
    if seed is not None:
        cv2.setRNGSeed(int(seed))
    if method == "fundamental":
        model, mask = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, threshold, confidence, max_iters)
    else:
        model, mask = cv2.findHomography(p0, p1, cv2.RANSAC, threshold, maxIters=max_iters, confidence=confidence)
    if model is None or mask is None or len(mask) != n:
        return np.zeros(n, bool)
    return mask.ravel().astype(bool)
