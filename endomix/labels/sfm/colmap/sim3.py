"""The similarity between two point sets (Umeyama, ``pycolmap.estimate_sim3d``): the audit's alignment
of SfM cameras to the ground truth."""

from __future__ import annotations

import numpy as np

from endomix.errors import InputError


def _off_origin(points: np.ndarray) -> np.ndarray:
    """A shift that moves ``points``' centroid off the origin along the normal of their best-fit plane."""
    q = points - points.mean(axis=0)
    normal = np.linalg.svd(q, full_matrices=False)[2][-1]
    radius = float(np.sqrt(np.mean(np.sum(q**2, axis=1))))
    return -points.mean(axis=0) + (radius if radius > 0 else 1.0) * normal


def estimate_sim3(src_points: np.ndarray, dst_points: np.ndarray) -> tuple[float, np.ndarray, np.ndarray] | None:
    """The similarity ``(s, R, t)`` minimising ``sum |dst - (s R src + t)|^2`` over (N,3) point sets, N >= 3:
    Umeyama's least squares, as COLMAP computes it (``pycolmap.estimate_sim3d``). None where it is not
    determined: either set lies on a line (or is one point)."""
    import pycolmap

    src = np.asarray(src_points, np.float64)
    dst = np.asarray(dst_points, np.float64)
    if src.ndim != 2 or src.shape[1:] != (3,) or src.shape != dst.shape or len(src) < 3:
        raise InputError(f"a similarity needs two matching (N,3) point sets with N >= 3, got {src.shape} and "
                         f"{dst.shape}")
    # COLMAP checks the rank of the raw coordinates, so it refuses a plane through the origin, which
    # determines a similarity as well as any plane. Umeyama centres both sets first: moving each off the
    # origin changes nothing else, and the translation is corrected for the moves below.
    a, b = _off_origin(src), _off_origin(dst)
    sim = pycolmap.estimate_sim3d(src + a, dst + b)
    if sim is None:
        return None
    s = float(sim.scale)
    R = np.asarray(sim.rotation.matrix(), np.float64)
    # dst + b = s R (src + a) + t'  =>  dst = s R src + (t' + s R a - b)
    t = np.asarray(sim.translation, np.float64) + s * R @ a - b
    return s, R, t
