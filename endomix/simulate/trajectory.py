"""Smooth, seeded camera motion through the lumen.

The camera advances along the centreline at a speed that varies smoothly (never backwards), drifts
sideways in the cross-section, and looks ahead along the lumen; on top of that its orientation
follows a smooth rotation ``exp(k * omega(t))`` in the camera's own axes (pitch, yaw and a larger
roll). ``k`` is chosen so that, over a 5 s horizon (or the clip, if longer), the largest rotation
between the first frame and any other reaches the clip's target (75-100% of ``max_rotation_deg``).
A clip shorter than the horizon is the start of the same motion, so it rotates less.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from endomix.simulate.scene import TWO_PI, Lumen

HORIZON_S = 5.0  # the motion is drawn over at least this long, so shorter clips are its prefix


@dataclass(frozen=True)
class Trajectory:
    """Camera poses of a clip, with a summary for meta.json."""

    cam_from_world: np.ndarray  # (N,4,4) float64
    summary: dict


def _smooth(
    rng: np.random.Generator, n: int, freq: tuple[float, float], amp: float, t: np.ndarray
) -> np.ndarray:
    """A smooth zero-mean signal: ``n`` sinusoids with random frequencies (Hz), phases, amplitudes."""
    f = rng.uniform(*freq, size=n)
    ph = rng.uniform(0.0, TWO_PI, size=n)
    a = rng.uniform(0.5, 1.0, size=n)
    a = amp * a / a.sum()
    return (a[None, :] * np.sin(TWO_PI * f[None, :] * t[:, None] + ph[None, :])).sum(axis=1)


def rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """(N,3) rotation vectors (radians) to (N,3,3) matrices (Rodrigues, by scipy)."""
    return Rotation.from_rotvec(np.asarray(w, np.float64).reshape(-1, 3)).as_matrix()


def _angles_to_first(R: np.ndarray) -> np.ndarray:
    """Rotation angle (deg) between the first of (N,3,3) rotations and each."""
    rel = np.einsum("nij,kj->nik", R, R[0])  # R_i @ R_0^T
    c = (np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _step_angles(R: np.ndarray) -> np.ndarray:
    rel = np.einsum("nij,nkj->nik", R[1:], R[:-1])
    c = (np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def make_trajectory(
    lumen: Lumen,
    frames: int,
    fps: float,
    speed: float,
    max_rotation_deg: float,
    rng: np.random.Generator,
) -> Trajectory:
    """Camera poses for ``frames`` frames at ``fps`` moving at ``speed`` mm/s through ``lumen``."""
    n_h = max(frames, int(round(HORIZON_S * fps)) + 1)
    t = np.arange(n_h, dtype=np.float64) / fps
    R = lumen.radius

    # Advance: speed * (1 + v(t)) with |v| <= 0.4, integrated analytically so it is exact.
    f = rng.uniform(0.15, 0.6, size=3)
    ph = rng.uniform(0.0, TWO_PI, size=3)
    a = rng.uniform(0.08, 0.13, size=3)
    w = TWO_PI * f
    s_cam = speed * (t + ((a / w)[None, :] * (np.cos(ph)[None, :] - np.cos(w * t[:, None] + ph))).sum(axis=1))

    # Sideways drift in the cross-section, kept well inside the folds.
    lat_x = _smooth(rng, 3, (0.08, 0.4), 0.22 * R, t)
    lat_y = _smooth(rng, 3, (0.08, 0.4), 0.22 * R, t)
    X, Y, _, _ = lumen.centre(s_cam)
    pos = np.stack([X + lat_x, Y + lat_y, s_cam], axis=1)
    for _ in range(8):  # pull the camera toward the centreline wherever it is too close to the wall
        margin = lumen.inside_margin(pos)
        bad = margin < 0.35 * R
        if not bad.any():
            break
        pos[bad, 0] = X[bad] + 0.7 * (pos[bad, 0] - X[bad])
        pos[bad, 1] = Y[bad] + 0.7 * (pos[bad, 1] - Y[bad])

    # Base orientation: look at the lumen centre a few radii ahead; "down" follows world +y.
    ahead = s_cam + 3.0 * R
    Xa, Ya, _, _ = lumen.centre(ahead)
    fwd = np.stack([Xa, Ya, ahead], axis=1) - pos
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    down = np.array([0.0, 1.0, 0.0])
    right = np.cross(down[None, :], fwd)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down_v = np.cross(fwd, right)
    world_from_base = np.stack([right, down_v, fwd], axis=2)  # columns = camera axes in world

    # Look-around and roll in camera axes: pitch (x), yaw (y), roll (z) with a roll drift.
    pitch = _smooth(rng, 3, (0.1, 0.45), 1.0, t)
    yaw = _smooth(rng, 3, (0.1, 0.45), 1.0, t)
    roll = (
        _smooth(rng, 2, (0.05, 0.2), 1.0, t) + rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.2) * t / HORIZON_S
    )
    omega = np.stack([pitch - pitch[0], 0.8 * (yaw - yaw[0]), 1.6 * (roll - roll[0])], axis=1)
    target = float(max_rotation_deg * rng.uniform(0.75, 1.0))

    def rotations(k: float) -> np.ndarray:
        return world_from_base @ rotvec_to_matrix(k * omega)

    lo, hi = 0.0, 4.0
    if _angles_to_first(rotations(lo)).max() >= target:
        hi = 0.0
    else:
        while _angles_to_first(rotations(hi)).max() < target and hi < 64.0:
            hi *= 2.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            if _angles_to_first(rotations(mid)).max() < target:
                lo = mid
            else:
                hi = mid
    world_from_cam = rotations(hi)

    T = np.zeros((n_h, 4, 4))
    T[:, :3, :3] = np.transpose(world_from_cam, (0, 2, 1))
    T[:, :3, 3] = -np.einsum("nij,nj->ni", T[:, :3, :3], pos)
    T[:, 3, 3] = 1.0
    T = T[:frames]
    ang = _angles_to_first(world_from_cam[:frames])
    steps = np.linalg.norm(np.diff(pos[:frames], axis=0), axis=1) if frames > 1 else np.zeros(0)
    summary = {
        "rotation_max_deg": float(ang.max()),
        "rotation_end_deg": float(ang[-1]),
        "rotation_path_deg": float(_step_angles(world_from_cam[:frames]).sum()) if frames > 1 else 0.0,
        "rotation_target_deg": target,
        "horizon_rotation_max_deg": float(_angles_to_first(world_from_cam).max()),
        "translation_path_mm": float(steps.sum()),
        "step_mm_mean": float(steps.mean()) if len(steps) else 0.0,
        "step_mm_max": float(steps.max()) if len(steps) else 0.0,
        "s_range_mm": [float(s_cam[:frames].min()), float(s_cam[:frames].max())],
        "min_wall_margin_mm": float(lumen.inside_margin(pos[:frames]).min()),
    }
    return Trajectory(cam_from_world=T, summary=summary)
