"""C3VD (Bobrow et al., MedIA 2023): colonoscope video registered to a 3D colon model.

Layout of one registered sequence as published (e.g. ``cecum_t1_a/``)::

    cecum_t1_a/
      0000_color.png ...      # RGB (the release names them 0_color.png or 0000_color.png: both read)
      0000_depth.tiff ...     # uint16 z-depth: depth_mm = value / 65535 * 100; 0 and 65535 invalid
      pose.txt                # line i: 16 comma-separated numbers, camera-to-world of frame i, mm
      (0000_normals.tiff, 0000_flow.tiff, 0000_occlusion.png ... are not used)
      cam.txt                 # ours, not C3VD's: a pinhole K (see below)
      fov_mask.png | mask.png # optional, 0/255; without one the whole frame is the FOV

Poses: each line of ``pose.txt`` holds the 4x4 camera-to-world matrix in column-major order
(C3VD's README: "homogenous pose in column-major form"; its example loader reads the 16 numbers
row-major and multiplies row vectors from the left, which is the same thing): translation is values
13-15. So camera-to-world = reshape(4,4).T and cam_from_world is its inverse. The camera frame is
x right, y down, z forward, like ours.

Intrinsics: C3VD calibrates an omnidirectional (Scaramuzza) model, which this reader does not
implement. Undistort the frames and depth to a pinhole first and pass its K with ``--intrinsics``
(or put it in ``cam.txt``, 9 numbers, row-major, integer pixel centres).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from endomix.errors import InputError
from endomix.ingest.fov import read_mask
from endomix.labels.readers.common import (
    DepthSequence,
    depth_image_loader,
    frame_loader,
    matching_files,
    numbered_frames,
    poses_for_frames,
    read_matrix_txt,
    read_rgb,
    require_file,
    require_folder,
)

DEPTH_SCALE = 100.0 / 65535.0  # raw uint16 -> mm


def read_poses(path: Path) -> np.ndarray:
    """(N,4,4) cam_from_world from a C3VD pose.txt (column-major camera-to-world per line)."""
    require_file(path, "C3VD poses pose.txt")
    rows = []
    for k, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in re.split(r"[,\s]+", line.strip()) if v]
        except ValueError:
            raise InputError(f"{path} line {k + 1}: not numbers") from None
        if len(vals) != 16:
            raise InputError(f"{path} line {k + 1}: {len(vals)} values; a C3VD pose line has 16")
        rows.append(vals)
    if not rows:
        raise InputError(f"{path} holds no poses")
    c2w = np.array(rows, dtype=np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    if not np.allclose(c2w[:, 3], [0, 0, 0, 1], atol=1e-6):
        raise InputError(f"{path}: the last row of a pose must be 0 0 0 1 (column-major 4x4); wrong file?")
    return np.linalg.inv(c2w)


def open_sequence(
    path: Path, intrinsics: Path | None = None, depth_scale: float | None = None
) -> DepthSequence:
    """Open one C3VD sequence folder."""
    folder = Path(path)
    require_folder(folder, "C3VD source")
    ids, frame_paths = numbered_frames(
        folder,
        r"(\d+)_color\.png",
        missing=f"missing C3VD frames: no NNNN_color.png in {folder}",
        gaps=f"{folder}: color frame numbers are not consecutive",
    )
    depth_paths = matching_files(
        ids,
        folder,
        r"(\d+)_depth\.tiff?",
        lambda i: f"missing C3VD depth file: {folder / f'{i:04d}_depth.tiff'}",
    )
    pose_file = folder / "pose.txt"
    T = poses_for_frames(read_poses(pose_file), ids, pose_file)
    cam = Path(intrinsics) if intrinsics is not None else folder / "cam.txt"
    if not cam.is_file():
        raise InputError(
            f"missing C3VD intrinsics: {cam}; C3VD's own camera model is omnidirectional "
            "(not supported): undistort to a pinhole and pass its K with --intrinsics K.txt"
        )
    K = read_matrix_txt(cam)
    h, w = read_rgb(frame_paths[0]).shape[:2]
    mask = np.ones((h, w), bool)
    mask_path = next((folder / n for n in ("fov_mask.png", "mask.png") if (folder / n).is_file()), None)
    if mask_path is not None:
        mask = read_mask(mask_path, w, h, resize=False, what="FOV mask")
    scale = DEPTH_SCALE if depth_scale is None else float(depth_scale)
    # 65535 is invalid too: clipped at the 100 mm far plane.
    load_depth = depth_image_loader(depth_paths, (h, w), scale, channel=0)

    return DepthSequence(
        name=folder.name,
        n_frames=len(ids),
        K=K,
        cam_from_world=T,
        fov_mask=mask,
        depth_unit="mm",
        sources={
            "root": str(folder.resolve()),
            "format": "c3vd",
            "poses": str(pose_file),
            "intrinsics": str(cam),
            "first_frame_number": str(ids[0]),
        },
        frame_loader=frame_loader(frame_paths, (h, w)),
        depth_loader=load_depth,
    )
