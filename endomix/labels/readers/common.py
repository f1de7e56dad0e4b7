"""What the dataset readers share: :class:`DepthSequence` (one sequence with depth and poses) and the
helpers that find, read and check a layout's files (the registry is :mod:`endomix.labels.readers`).

A reader knows one dataset's published layout and conventions and converts them, there and only
there, to ours (docs/conventions.md): RGB uint8 frames, z-depth float32 (0 or NaN where invalid), a
3x3 ``K`` with integer pixel centres and ``cam_from_world`` 4x4 poses (x right, y down, z forward).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from endomix.errors import InputError
from endomix.imagefiles import imread


@dataclass(frozen=True, eq=False)
class DepthSequence:
    """One sequence with per-frame depth and poses, read lazily frame by frame.

    Attributes:
        name: a short name for clip ids (usually the folder name).
        n_frames: number of frames.
        K: (3,3) intrinsics of the full-resolution frames, integer pixel centres.
        cam_from_world: (N,4,4) float64 poses.
        fov_mask: (H,W) bool, true inside the field of view.
        depth_unit: the unit of depth and pose translations ("mm", "cm", "m", ...).
        sources: where it came from: {"root": folder, "format": name, ...} (JSON-able strings).
        frame_loader, depth_loader: functions i -> frame i (RGB uint8) and i -> depth i (float32).
    """

    name: str
    n_frames: int
    K: np.ndarray
    cam_from_world: np.ndarray
    fov_mask: np.ndarray
    depth_unit: str
    sources: dict[str, str]
    frame_loader: Callable[[int], np.ndarray] = field(repr=False)
    depth_loader: Callable[[int], np.ndarray] = field(repr=False)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the full-resolution frames."""
        return int(self.fov_mask.shape[1]), int(self.fov_mask.shape[0])

    def _check(self, i: int) -> int:
        if not 0 <= int(i) < self.n_frames:
            raise IndexError(f"frame {i} out of range [0, {self.n_frames}) in {self.name}")
        return int(i)

    def read_frame(self, i: int) -> np.ndarray:
        """Frame ``i`` as RGB uint8 (H,W,3)."""
        return self.frame_loader(self._check(i))

    def read_depth(self, i: int) -> np.ndarray:
        """Z-depth of frame ``i``, float32 (H,W); 0 or NaN where there is no valid depth."""
        return self.depth_loader(self._check(i))


class SequenceReader(Protocol):
    def __call__(
        self, path: Path, intrinsics: Path | None = None, depth_scale: float | None = None
    ) -> DepthSequence: ...


# ---- helpers shared by the readers -------------------------------------------------------------


def numbered_files(folder: Path, pattern: str) -> dict[int, Path]:
    """Files in ``folder`` whose name matches ``pattern`` (a regex with one integer group), by number."""
    rx = re.compile(pattern)
    out: dict[int, Path] = {}
    if not folder.is_dir():
        return out
    for p in folder.iterdir():
        m = rx.fullmatch(p.name)
        if m:
            out[int(m.group(1))] = p
    return dict(sorted(out.items()))


def numbered_frames(
    folder: Path, pattern: str, missing: str, gaps: str, first: int | None = None
) -> tuple[list[int], list[Path]]:
    """Frame numbers and paths of the files in ``folder`` matching ``pattern``, checked for gaps.

    The numbers must run consecutively from the lowest one (from ``first`` when given); ``missing``
    and ``gaps`` are the reader's own error messages for no frames and for a gap.
    """
    frames = numbered_files(folder, pattern)
    if not frames:
        raise InputError(missing)
    ids = list(frames)
    start = ids[0] if first is None else first
    if ids != list(range(start, start + len(ids))):
        raise InputError(gaps)
    return ids, [frames[i] for i in ids]


def matching_files(ids: list[int], folder: Path, pattern: str, missing: Callable[[int], str]) -> list[Path]:
    """The files in ``folder`` matching ``pattern`` numbered ``ids``; ``missing(i)`` is the error for one."""
    found = numbered_files(folder, pattern)
    for i in ids:
        if i not in found:
            raise InputError(missing(i))
    return [found[i] for i in ids]


def frame_loader(paths: list[Path], shape: tuple[int, int]) -> Callable[[int], np.ndarray]:
    """i -> frame ``paths[i]`` as RGB uint8, checked to be (H, W) = ``shape`` like the first one."""

    def load_frame(i: int) -> np.ndarray:
        img = read_rgb(paths[i])
        if img.shape[:2] != shape:
            raise InputError(f"{paths[i]}: frames change size within the sequence")
        return img

    return load_frame


def depth_image_loader(
    paths: list[Path],
    shape: tuple[int, int],
    scale: float,
    channel: int | None = None,
    saturated_invalid: bool = True,
) -> Callable[[int], np.ndarray]:
    """i -> depth image ``paths[i]`` as float32 ``raw * scale``, 0 where the raw value is invalid.

    ``channel`` picks the channel of a multi-channel image (OpenCV's BGR(A) order); without it the
    image must be single-channel. Raw 0 is invalid, and so is the dtype's maximum of an unsigned
    image (saturated) when ``saturated_invalid``.
    """
    h, w = shape

    def load_depth(i: int) -> np.ndarray:
        raw = read_raw(paths[i])
        if channel is None:
            if raw.ndim != 2 or raw.shape != shape:
                raise InputError(f"{paths[i]}: depth must be single-channel {w}x{h}")
        else:
            if raw.ndim == 3:
                raw = raw[..., channel]
            if raw.shape != shape:
                raise InputError(f"{paths[i]}: depth is {raw.shape[1]}x{raw.shape[0]}, frames {w}x{h}")
        d = raw.astype(np.float32) * np.float32(scale)
        invalid = raw == 0
        if saturated_invalid and raw.dtype.kind == "u":
            invalid |= raw == np.iinfo(raw.dtype).max
        d[invalid] = 0.0
        return d

    return load_depth


def require_file(path: Path, what: str) -> Path:
    """``path`` if it is a file, else a one-line InputError naming it."""
    if not path.is_file():
        raise InputError(f"missing {what}: {path} (see docs/depth.md for the expected layout)")
    return path


def require_folder(path: Path, what: str) -> Path:
    """``path`` if it is a folder, else a one-line InputError saying whether it is missing or a file."""
    if not path.exists():
        raise InputError(f"{what} {path} not found; check the path")
    if not path.is_dir():
        raise InputError(f"{what} {path} is a file, not a folder; pass the sequence folder")
    return path


def read_rgb(path: Path) -> np.ndarray:
    """Read an image file as RGB uint8; 16-bit images are reduced to their high byte."""
    img = imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read image {path}; is it a valid image file?")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(f"{path}: unsupported image dtype {img.dtype}; expected 8- or 16-bit")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_raw(path: Path) -> np.ndarray:
    """Read an image file with its own dtype and channels (depth images)."""
    img = imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read depth image {path}; is it a valid image file?")
    return img


def read_matrix_txt(path: Path, what: str = "intrinsics") -> np.ndarray:
    """A 3x3 matrix from a text file of 9 numbers (spaces, commas or newlines), row-major."""
    require_file(path, what)
    try:
        vals = [float(v) for v in re.split(r"[\s,;]+", path.read_text().strip()) if v]
    except ValueError:
        raise InputError(f"{path}: {what} must be 9 numbers (a row-major 3x3 matrix)") from None
    if len(vals) != 9:
        raise InputError(f"{path}: {what} must be 9 numbers (a row-major 3x3 matrix), found {len(vals)}")
    K = np.array(vals, dtype=np.float64).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise InputError(f"{path}: not an intrinsics matrix (need fx, fy > 0 and last row 0 0 1)")
    return K


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N,4) quaternions (x, y, z, w: scipy's order) to (N,3,3) rotation matrices, normalised first;
    NaN where a quaternion has no direction (zero or not finite), so the pose check refuses it."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    ok = np.isfinite(norm) & (norm > 0)
    R = np.full((len(q), 3, 3), np.nan)
    if ok.any():
        R[ok] = Rotation.from_quat(q[ok]).as_matrix()
    return R


# Unity's world and camera frames are left-handed with y up; conjugating a pose with F = diag(1,-1,1,1)
# gives a right-handed frame whose camera axes are x right, y down, z forward (ours).
UNITY_FLIP = np.diag([1.0, -1.0, 1.0, 1.0])


def unity_cam_from_world(positions: np.ndarray, quats_xyzw: np.ndarray, flip: bool = True) -> np.ndarray:
    """Unity camera positions and orientations (camera-to-world, left-handed) to our cam_from_world.

    P = [R(q) | t] is camera-to-world in Unity's frame; P' = F P F is the same pose in a right-handed
    frame, and cam_from_world = inv(P'). ``flip=False`` skips the conversion (only for checking that
    it matters).
    """
    n = len(positions)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = quat_xyzw_to_matrix(quats_xyzw)
    P[:, :3, 3] = positions
    if flip:
        P = UNITY_FLIP @ P @ UNITY_FLIP
    return np.linalg.inv(P)


def check_poses(T: np.ndarray, n: int, path: Path) -> np.ndarray:
    """Check (N,4,4) rigid poses: count, finiteness and orthonormal rotations."""
    if len(T) < n:
        raise InputError(f"{path}: {len(T)} poses for {n} frames; every frame needs a pose")
    T = np.asarray(T[:n], dtype=np.float64)
    if not np.all(np.isfinite(T)):
        raise InputError(f"{path}: non-finite values in the poses")
    R = T[:, :3, :3]
    err = np.abs(R @ np.transpose(R, (0, 2, 1)) - np.eye(3)).max() if n else 0.0
    if err > 1e-3:
        raise InputError(
            f"{path}: pose rotations are not orthonormal (error {err:.2g}); wrong file or layout?"
        )
    return T


def poses_for_frames(T_all: np.ndarray, ids: list[int], path: Path) -> np.ndarray:
    """The checked poses of frame numbers ``ids`` when pose line i belongs to frame number i."""
    if ids[-1] >= len(T_all):
        raise InputError(f"{path}: {len(T_all)} poses but frames go up to number {ids[-1]}")
    return check_poses(T_all[ids[0] : ids[-1] + 1], len(ids), path)
