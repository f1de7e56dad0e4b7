"""Aligning SfM cameras to reference cameras by a similarity on their centres (scale, ATE, rotation error)."""

from __future__ import annotations

from typing import Any

import numpy as np

from endomix.errors import InputError
from endomix.geometry import rotation_angle_deg
from endomix.labels.sfm.colmap import estimate_sim3


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |dst - (s R src + t)|^2 (Umeyama 1991; COLMAP's, through
    :func:`endomix.labels.sfm.colmap.estimate_sim3`); points (N,3), N >= 3, neither set on a line."""
    est = estimate_sim3(src, dst)
    if est is None:
        raise InputError("the points to align lie on a line (or are one point), which leaves the rotation about "
                         "it free; align at least 3 points that are not collinear")
    return est


def camera_centres(cam_from_world: np.ndarray) -> np.ndarray:
    """(N,3) camera centres in the world frame."""
    R = cam_from_world[:, :3, :3]
    t = cam_from_world[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)


def align_trajectory(sfm_cam_from_world: np.ndarray, gt_cam_from_world: np.ndarray) -> dict[str, Any]:
    """Align SfM cameras to the ground truth by a similarity on camera centres; errors after it.

    The similarity is Umeyama's (COLMAP's, :func:`umeyama`). When the centres are nearly collinear (a
    scope moving straight; or the ground truth's are exactly), the rotation about the line is not
    determined by them: the rotation is then taken from the camera orientations instead (the chordal
    mean of R_gt R_sfm^T) and scale and translation refitted. ``method`` says which.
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
    sv = np.linalg.svd(c_sfm - c_sfm.mean(0), compute_uv=False)
    est = None if sv[0] <= 0 or sv[1] / sv[0] < 1e-2 else estimate_sim3(c_sfm, c_gt)
    if est is not None:
        s, R, t = est
        method = "umeyama"
    else:  # SfM (or ground-truth) centres on a line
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

