"""Aligning SfM cameras to reference cameras by a similarity on their centres (scale, ATE, rotation error)."""

from __future__ import annotations

from typing import Any

import numpy as np

from endomix.errors import InputError
from endomix.geometry import rotation_angle_deg


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |dst - (s R src + t)|^2 (Umeyama 1991); points (N,3)."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if len(src) != len(dst) or len(src) < 2:
        raise InputError("alignment needs at least 2 matching points")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def camera_centres(cam_from_world: np.ndarray) -> np.ndarray:
    """(N,3) camera centres in the world frame."""
    R = cam_from_world[:, :3, :3]
    t = cam_from_world[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)


def align_trajectory(sfm_cam_from_world: np.ndarray, gt_cam_from_world: np.ndarray) -> dict[str, Any]:
    """Align SfM cameras to the ground truth by a similarity on camera centres; errors after it.

    When the centres are nearly collinear (a scope moving straight), the rotation about the line is
    not determined by them: the rotation is then taken from the camera orientations instead (the
    chordal mean of R_gt R_sfm^T) and scale and translation refitted. ``method`` says which.
    """
    c_sfm = camera_centres(sfm_cam_from_world)
    c_gt = camera_centres(gt_cam_from_world)
    n = len(c_sfm)
    if n < 3:
        return {
            "frames": n,
            "method": "none",
            "scale": None,
            "ate_rmse": None,
            "rot_err_deg_median": None,
            "rot_err_deg_max": None,
        }
    s, R, t = umeyama(c_sfm, c_gt)
    sv = np.linalg.svd(c_sfm - c_sfm.mean(0), compute_uv=False)
    method = "umeyama"
    if sv[0] <= 0 or sv[1] / sv[0] < 1e-2:
        # R_gt_c2w = R_align R_sfm_c2w  =>  R_align ~ R_gt_c2w R_sfm_c2w^T = R_gt_cw^T R_sfm_cw
        M = np.einsum("nji,njk->ik", gt_cam_from_world[:, :3, :3], sfm_cam_from_world[:, :3, :3])
        U, _, Vt = np.linalg.svd(M)
        R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        xs, xd = c_sfm - c_sfm.mean(0), c_gt - c_gt.mean(0)
        denom = float((xs**2).sum())
        s = float(np.sum(xd * (xs @ R.T)) / denom) if denom > 0 else 1.0
        t = c_gt.mean(0) - s * R @ c_sfm.mean(0)
        method = "orientation"
    aligned = (s * (R @ c_sfm.T)).T + t
    res = np.linalg.norm(aligned - c_gt, axis=1)
    rot = [
        rotation_angle_deg(gt_cam_from_world[i, :3, :3] @ R @ sfm_cam_from_world[i, :3, :3].T)
        for i in range(n)
    ]
    path = float(np.linalg.norm(np.diff(c_gt, axis=0), axis=1).sum())
    return {
        "frames": n,
        "method": method,
        "scale": s,
        "rotation": R.tolist(),
        "translation": t.tolist(),
        "ate_rmse": float(np.sqrt(np.mean(res**2))),
        "ate_max": float(res.max()),
        "gt_path_length": path,
        "rot_err_deg_median": float(np.median(rot)),
        "rot_err_deg_max": float(max(rot)),
        "residuals_sq_sum": float(np.sum(res**2)),
    }

