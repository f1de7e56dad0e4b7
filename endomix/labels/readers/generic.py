"""The ``generic`` ground-truth layout (docs/layouts.md), written by ``endomix simulate``.

::

    DIR/
      frames/000000.png ...   # RGB, lossless (video.mp4 beside it is not read: it is lossy)
      depth.npy               # (N,H,W) float32 z-depth; 0 or inf where there is no surface
      cam_from_world.npy      # (N,4,4) float64
      K.txt                   # 3x3 intrinsics, row-major, integer pixel centres
      fov_mask.png            # uint8 0/255 (optional here: without it the whole frame is the FOV)
      meta.json               # units etc. (optional here; "units" or "depth_unit" gives the unit)

Everything is already in our conventions; this reader only checks shapes. ``depth.npy`` is
memory-mapped, so a long sequence is not loaded at once.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from endomix.errors import InputError
from endomix.ingest.fov import read_mask
from endomix.labels.readers.common import (
    DepthSequence,
    check_poses,
    frame_loader,
    numbered_frames,
    read_matrix_txt,
    read_rgb,
    require_file,
    require_folder,
)


def _unit(meta: dict) -> str:
    u = meta.get("depth_unit", meta.get("units", "mm"))
    if isinstance(u, dict):
        u = u.get("length", u.get("depth", "mm"))
    return str(u)


def open_sequence(
    path: Path, intrinsics: Path | None = None, depth_scale: float | None = None
) -> DepthSequence:
    """Open a generic-layout folder."""
    folder = Path(path)
    require_folder(folder, "generic source")
    ids, frame_paths = numbered_frames(
        folder / "frames",
        r"(\d+)\.png",
        missing=f"missing frames: no NNNNNN.png in {folder / 'frames'} (generic layout, docs/layouts.md)",
        gaps=f"{folder / 'frames'}: frames must be numbered 0..N-1 without gaps",
        first=0,
    )
    depth_path = require_file(folder / "depth.npy", "depth")
    try:
        depth = np.load(depth_path, mmap_mode="r")
    except (ValueError, OSError, EOFError) as exc:  # EOFError: an empty or truncated file
        why = "it is empty, 0 bytes" if depth_path.stat().st_size == 0 else exc
        raise InputError(f"{depth_path} is not a readable .npy file ({why})") from None
    pose_path = require_file(folder / "cam_from_world.npy", "poses")
    try:
        T = np.load(pose_path)
    except (ValueError, OSError, EOFError) as exc:
        why = "it is empty, 0 bytes" if pose_path.stat().st_size == 0 else exc
        raise InputError(f"{pose_path} is not a readable .npy file ({why})") from None
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"{pose_path}: expected (N,4,4), got {T.shape}")
    n = len(ids)
    if depth.ndim != 3 or len(depth) != n:
        raise InputError(f"{depth_path}: expected ({n},H,W) for {n} frames, got {depth.shape}")
    T = check_poses(T, n, pose_path)
    cam = Path(intrinsics) if intrinsics is not None else folder / "K.txt"
    K = read_matrix_txt(cam)
    h, w = read_rgb(frame_paths[0]).shape[:2]
    if depth.shape[1:] != (h, w):
        raise InputError(f"{depth_path}: depth is {depth.shape[2]}x{depth.shape[1]} but frames are {w}x{h}")
    mask = (
        read_mask(folder / "fov_mask.png", w, h, resize=False, what="FOV mask")
        if (folder / "fov_mask.png").is_file()
        else np.ones((h, w), bool)
    )
    meta = {}
    if (folder / "meta.json").is_file():
        try:
            meta = json.loads((folder / "meta.json").read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{folder / 'meta.json'} is not valid JSON ({exc})") from None
    scale = 1.0 if depth_scale is None else float(depth_scale)

    def load_depth(i: int) -> np.ndarray:
        d = np.array(depth[i], dtype=np.float32)
        d[~np.isfinite(d) | (d <= 0)] = 0.0
        if scale != 1.0:
            d *= np.float32(scale)
        return d

    return DepthSequence(
        name=folder.name,
        n_frames=n,
        K=K,
        cam_from_world=T,
        fov_mask=mask,
        depth_unit=_unit(meta),
        sources={
            "root": str(folder.resolve()),
            "format": "generic",
            "depth": str(depth_path),
            "poses": str(pose_path),
            "intrinsics": str(cam),
        },
        frame_loader=frame_loader(frame_paths, (h, w)),
        depth_loader=load_depth,
    )
