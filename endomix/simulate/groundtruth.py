"""Reader of the ``generic`` ground-truth layout (docs/layouts.md), as written by ``endomix simulate``."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.imagefiles import imread


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """One clip's exact ground truth. Depth is z-depth (0 = no surface); poses are cam_from_world."""

    frames_dir: Path
    depth: np.ndarray  # (N,H,W) float32
    cam_from_world: np.ndarray  # (N,4,4) float64
    K: np.ndarray  # (3,3) float64, integer pixel centres
    fov_mask: np.ndarray  # (H,W) bool
    meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.depth.shape[0])

    @property
    def frame_paths(self) -> list[Path]:
        """Frame files in order (``frames/000000.png`` ...)."""
        return [self.frames_dir / f"{i:06d}.png" for i in range(self.n_frames)]

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as RGB uint8 (H,W,3)."""
        bgr = imread(self.frame_paths[i], cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(
                f"cannot read frame {self.frame_paths[i]}; the ground-truth folder is incomplete"
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_ground_truth(path: str | Path, mmap: bool = False) -> GroundTruth:
    """Read a ``generic`` ground-truth folder, checking every file's presence and shape.

    ``mmap=True`` memory-maps ``depth.npy`` instead of reading it. Raises InputError naming the
    first missing or inconsistent file.
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError(
            f"ground-truth folder not found: {root} (make one with `endomix simulate --out DIR`)"
        )
    need = ["depth.npy", "cam_from_world.npy", "K.txt", "fov_mask.png", "meta.json"]
    for name in need:
        if not (root / name).is_file():
            raise InputError(f"{root} has no {name}; it is not a complete generic ground-truth folder")
    frames_dir = root / "frames"
    if not frames_dir.is_dir():
        raise InputError(f"{root} has no frames/ folder; it is not a complete generic ground-truth folder")
    try:
        meta = json.loads((root / "meta.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{root / 'meta.json'} is not valid JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise InputError(f"{root / 'meta.json'} must hold a JSON object")
    arrays = {}
    for name in ("depth.npy", "cam_from_world.npy", "K.txt"):
        try:
            if name == "K.txt":
                arrays[name] = np.loadtxt(root / name, dtype=np.float64, ndmin=2)
            else:
                arrays[name] = np.load(root / name, mmap_mode="r" if mmap and name == "depth.npy" else None,
                                       allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:  # EOFError: an empty or truncated .npy
            why = "it is empty, 0 bytes" if (root / name).stat().st_size == 0 else exc
            raise InputError(f"cannot read {root / name}: {why}") from None
    depth, poses, K = arrays["depth.npy"], arrays["cam_from_world.npy"], arrays["K.txt"]
    if depth.ndim != 3 or depth.dtype.kind != "f":
        raise InputError(
            f"{root / 'depth.npy'} must be a float (N,H,W) array, got {depth.dtype} {depth.shape}"
        )
    n, h, w = depth.shape
    if poses.shape != (n, 4, 4):
        raise InputError(
            f"{root / 'cam_from_world.npy'} must have shape ({n}, 4, 4) to match depth, got {poses.shape}"
        )
    if K.shape != (3, 3):
        raise InputError(f"{root / 'K.txt'} must hold a 3x3 matrix, got shape {K.shape}")
    mask = imread(root / "fov_mask.png", cv2.IMREAD_GRAYSCALE)
    if mask is None or mask.shape != (h, w):
        got = None if mask is None else mask.shape
        raise InputError(f"{root / 'fov_mask.png'} must be a {h}x{w} grey image to match depth, got {got}")
    n_png = len(list(frames_dir.glob("*.png")))
    if n_png != n or not (frames_dir / f"{n - 1:06d}.png").is_file():
        raise InputError(
            f"{frames_dir} must hold {n} frames 000000.png..{n - 1:06d}.png to match depth, found {n_png}"
        )
    return GroundTruth(
        frames_dir=frames_dir,
        depth=depth if mmap else depth.astype(np.float32, copy=False),
        cam_from_world=poses.astype(np.float64, copy=False),
        K=K,
        fov_mask=mask > 127,
        meta=meta,
    )
