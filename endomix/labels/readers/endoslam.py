"""EndoSLAM (Ozyoruk et al., MedIA 2021), synthetic part (UnityCam): capsule views rendered in Unity.

Layout of one synthetic organ sequence as published (``UnityCam/Colon``, ``UnityCam/Stomach``, ...)::

    UnityCam/
      Calibration/cam.txt               # 3x3 K, 9 numbers, row-major (commas or spaces)
      Colon/
        Frames/image_0000.png ...       # RGB, 320x320
        Pixelwise Depths/aov_image_0000.png ...  # 8-bit; the red channel holds the depth
        Poses/colon_position_rotation.csv        # header, then tX,tY,tZ,rX,rY,rZ,rW,time per frame

Conventions, as far as public readers of the data agree (not checked on the real data here):
- row i of the pose table is frame i: camera position (tX, tY, tZ) and orientation quaternion
  (rX, rY, rZ, rW), camera-to-world in Unity's left-handed world, converted like SimCol3D (the same
  engine): P' = F P F with F = diag(1,-1,1,1), cam_from_world = inv(P'). Rows that do not parse
  (the published files end with a truncated line) are dropped.
- depth: the red channel is z-depth in cm while the poses are in metres, so depth (in pose units)
  = value * 0.01 by default; pass ``--depth-scale`` to change that factor. 0 is invalid. 8-bit depth
  is coarse: raise ``rel_threshold`` for this format (pipelines/endoslam.toml does).
- intrinsics: ``cam.txt`` in the sequence folder, in ``Calibration/`` beside or above it, or
  ``--intrinsics``; the whole image is the field of view.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endomix.errors import InputError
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
    unity_cam_from_world,
)

DEPTH_SCALE = 0.01  # red channel (cm) -> pose units (m)
DEPTH_DIR = "Pixelwise Depths"


def read_poses(path: Path) -> np.ndarray:
    """(N,4,4) cam_from_world from an EndoSLAM pose table (tX,tY,tZ,rX,rY,rZ,rW[,time])."""
    require_file(path, "EndoSLAM pose table")
    rows = []
    for line in path.read_text().splitlines():
        parts = [p.strip() for p in line.replace(";", ",").split(",") if p.strip()]
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            continue  # the header, or a damaged line
        if len(vals) >= 7 and np.all(np.isfinite(vals[:7])):
            rows.append(vals[:7])
    if not rows:
        raise InputError(f"{path}: no pose rows (expected tX,tY,tZ,rX,rY,rZ,rW[,time] per line)")
    a = np.array(rows, dtype=np.float64)
    return unity_cam_from_world(a[:, :3], a[:, 3:7])


def _find_intrinsics(folder: Path) -> Path:
    for c in (
        folder / "cam.txt",
        folder / "Calibration" / "cam.txt",
        folder.parent / "Calibration" / "cam.txt",
        folder.parent.parent / "Calibration" / "cam.txt",
    ):
        if c.is_file():
            return c
    raise InputError(
        f"missing EndoSLAM intrinsics: no cam.txt in {folder}, {folder / 'Calibration'} or "
        f"{folder.parent / 'Calibration'}; pass --intrinsics K.txt"
    )


def open_sequence(
    path: Path, intrinsics: Path | None = None, depth_scale: float | None = None
) -> DepthSequence:
    """Open one EndoSLAM synthetic sequence folder (holding Frames/, Pixelwise Depths/, Poses/)."""
    folder = Path(path)
    require_folder(folder, "EndoSLAM source")
    ids, frame_paths = numbered_frames(
        folder / "Frames",
        r"image_(\d+)\.(?:png|jpg)",
        missing=f"missing EndoSLAM frames: no image_NNNN.png in {folder / 'Frames'}",
        gaps=f"{folder / 'Frames'}: frame numbers are not consecutive",
    )
    depth_paths = matching_files(
        ids,
        folder / DEPTH_DIR,
        r"aov_image_(\d+)\.png",
        lambda i: f"missing EndoSLAM depth file: {folder / DEPTH_DIR / f'aov_image_{i:04d}.png'}",
    )
    tables = sorted((folder / "Poses").glob("*.csv")) if (folder / "Poses").is_dir() else []
    if not tables:
        raise InputError(f"missing EndoSLAM pose table: no .csv in {folder / 'Poses'}")
    if len(tables) > 1:
        raise InputError(f"{folder / 'Poses'}: several .csv files; keep the one pose table of this sequence")
    T = poses_for_frames(read_poses(tables[0]), ids, tables[0])
    cam = Path(intrinsics) if intrinsics is not None else _find_intrinsics(folder)
    K = read_matrix_txt(cam)
    h, w = read_rgb(frame_paths[0]).shape[:2]
    scale = DEPTH_SCALE if depth_scale is None else float(depth_scale)
    # OpenCV loads BGR(A): channel 2 is red. Only 0 is invalid (255 is a depth here).
    load_depth = depth_image_loader(depth_paths, (h, w), scale, channel=2, saturated_invalid=False)

    return DepthSequence(
        name=folder.name.replace(" ", "_"),
        n_frames=len(ids),
        K=K,
        cam_from_world=T,
        fov_mask=np.ones((h, w), bool),
        depth_unit="m",
        sources={
            "root": str(folder.resolve()),
            "format": "endoslam",
            "poses": str(tables[0]),
            "intrinsics": str(cam),
            "first_frame_number": str(ids[0]),
        },
        frame_loader=frame_loader(frame_paths, (h, w)),
        depth_loader=load_depth,
    )
