"""SimCol3D (Rau et al., MICCAI 2022): synthetic colonoscopy rendered in Unity.

Layout (the published one, and the sample in ../shared/data/simcol3d-colon/, which is flat)::

    SyntheticColon_I/
      cam.txt                          # 9 numbers, see below
      SavedPosition_S1.txt             # line i: camera position x y z (cm), Unity world
      SavedRotationQuaternion_S1.txt   # line i: camera orientation qx qy qz qw, Unity world
      Frames_S1/
        FrameBuffer_0000.png ...       # RGBA (8- or 16-bit)
        Depth_0000.png ...             # uint16, depth_cm = value / 255 / 256 * 20

The pose and camera files are looked for in the frame folder, then in its parent; the sequence
name (S1) comes from the ``Frames_<S>`` folder name or from the only ``SavedPosition_*.txt`` there.

Conventions (checked by reprojecting depth between frames, ../shared/data/README.md):
- ``cam.txt`` is not a row-major K: fx = fy = value 1 (= value 3) and cx = value 5, cy = value 6,
  i.e. fx = fy = 227.60416, cx = cy = 237.5 for the 475x475 images; no distortion. Taken as given
  in our integer-centre convention: 237.5 is not the pixel-corner centre to be moved to 237.0, since
  the images agree better with 237.5 than with 237.0 (warped through depth and poses; the peak is
  near 238.2; ``benchmarks/checks/check_principal_point.py``, docs/depth.md).
- depth is z-depth in cm; 0 (and the saturated 65535) is invalid.
- poses are camera-to-world in Unity's left-handed frame: P' = F P F, F = diag(1,-1,1,1), then
  cam_from_world = inv(P').
- the field of view is the whole image.
"""

from __future__ import annotations

import re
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

DEPTH_SCALE = 20.0 / (255.0 * 256.0)  # raw uint16 -> cm


def _find(folder: Path, name: str) -> Path | None:
    for d in (folder, folder.parent):
        if (d / name).is_file():
            return d / name
    return None


def _sequence_tag(folder: Path) -> str:
    m = re.fullmatch(r"Frames_(\w+)", folder.name)
    if m:
        return m.group(1)
    found = sorted({p.name for d in (folder, folder.parent) for p in d.glob("SavedPosition_*.txt")})
    if len(found) == 1:
        return found[0][len("SavedPosition_") : -len(".txt")]
    if not found:
        raise InputError(
            f"missing SavedPosition_<S>.txt next to {folder} or in its parent "
            "(SimCol3D poses; see docs/depth.md)"
        )
    raise InputError(
        f"{folder}: several SavedPosition_*.txt files ({', '.join(found)}); pass the "
        "Frames_<S> folder of one sequence"
    )


def read_intrinsics(path: Path) -> np.ndarray:
    """K from SimCol3D's cam.txt (its own layout: fx, 0, fy, 0, cx, cy, 0, 0, 1)."""
    require_file(path, "SimCol3D camera file cam.txt")
    try:
        v = [float(x) for x in path.read_text().split()]
    except ValueError:
        raise InputError(f"{path}: cam.txt must hold 9 numbers") from None
    if len(v) != 9:
        raise InputError(f"{path}: cam.txt must hold 9 numbers, found {len(v)}")
    return np.array([[v[0], 0.0, v[4]], [0.0, v[2], v[5]], [0.0, 0.0, 1.0]])


def read_poses(position_file: Path, rotation_file: Path, flip: bool = True) -> np.ndarray:
    """(N,4,4) cam_from_world from SimCol3D's position and quaternion files.

    ``flip=False`` leaves out the left- to right-handed conversion (for checking that it matters).
    """
    require_file(position_file, "SimCol3D positions")
    require_file(rotation_file, "SimCol3D rotations")
    try:
        pos = np.loadtxt(position_file, ndmin=2)
        quat = np.loadtxt(rotation_file, ndmin=2)
    except ValueError as exc:
        raise InputError(
            f"cannot parse SimCol3D pose files {position_file.name}/{rotation_file.name}: {exc}"
        ) from None
    if pos.shape[1] != 3 or quat.shape[1] != 4:
        raise InputError(
            f"{position_file.parent}: positions need 3 columns and quaternions 4 "
            f"(got {pos.shape[1]} and {quat.shape[1]})"
        )
    n = min(len(pos), len(quat))
    return unity_cam_from_world(pos[:n], quat[:n], flip=flip)


def open_sequence(
    path: Path, intrinsics: Path | None = None, depth_scale: float | None = None
) -> DepthSequence:
    """Open one SimCol3D sequence folder (the one holding FrameBuffer_*.png and Depth_*.png)."""
    folder = Path(path)
    require_folder(folder, "SimCol3D source")
    ids, frame_paths = numbered_frames(
        folder,
        r"FrameBuffer_(\d+)\.png",
        missing=f"missing SimCol3D frames: no FrameBuffer_*.png in {folder}",
        gaps=f"{folder}: FrameBuffer numbers are not consecutive",
    )
    depth_paths = matching_files(
        ids,
        folder,
        r"Depth_(\d+)\.png",
        lambda i: f"missing SimCol3D depth file: {folder / f'Depth_{i:04d}.png'}",
    )
    tag = _sequence_tag(folder)
    pos_file = _find(folder, f"SavedPosition_{tag}.txt") or folder / f"SavedPosition_{tag}.txt"
    rot_file = (
        _find(folder, f"SavedRotationQuaternion_{tag}.txt") or folder / f"SavedRotationQuaternion_{tag}.txt"
    )
    # Pose line i belongs to frame number i (the files start at frame 0).
    T = poses_for_frames(read_poses(pos_file, rot_file), ids, pos_file)
    if intrinsics is not None:
        K = read_matrix_txt(Path(intrinsics))
        cam = Path(intrinsics)
    else:
        cam = _find(folder, "cam.txt") or folder / "cam.txt"
        K = read_intrinsics(cam)
    first = read_rgb(frame_paths[0])
    h, w = first.shape[:2]
    scale = DEPTH_SCALE if depth_scale is None else float(depth_scale)
    # 65535 is invalid too: saturated, beyond the 20 cm range.
    load_depth = depth_image_loader(depth_paths, (h, w), scale)
    name = folder.name if not folder.name.startswith("Frames_") else f"{folder.parent.name}_{tag}"
    return DepthSequence(
        name=name,
        n_frames=len(ids),
        K=K,
        cam_from_world=T,
        fov_mask=np.ones((h, w), bool),
        depth_unit="cm",
        sources={
            "root": str(folder.resolve()),
            "format": "simcol3d",
            "positions": str(pos_file),
            "rotations": str(rot_file),
            "intrinsics": str(cam),
            "first_frame_number": str(ids[0]),
        },
        frame_loader=frame_loader(frame_paths, (h, w)),
        depth_loader=load_depth,
    )
