"""Liu et al.'s SfM training layout (the EndoMatcher authors' trainer reads it too), written as text.

One folder per sequence (``bag_N/_start_S_end_E_stride_K_segment_M/``, docs/interop.md) holding the
frames ``%08d.jpg`` (named by frame number) and:

- ``camera_intrinsics_per_view``: ``fx``, ``fy``, ``cx``, ``cy`` of the (undistorted, pinhole)
  camera, one value a line, one block for the whole sequence as in the sample;
- ``motion.yaml``: one pose per registered view, **camera-to-world**, ``position`` x y z and
  ``orientation`` quaternion x y z w, in the order of ``visible_view_indexes``, with the sample's
  exact formatting (ROS-style header, trailing spaces after the mapping keys);
- ``visible_view_indexes``: the frame numbers of the registered views, ascending;
- ``selected_indexes``: the frame numbers selected for the sequence (here: the exported views);
- ``structure.ply``: the 3-D points, ASCII PLY with the sample's PCL header (``x y z`` per vertex,
  then PCL's one-line ``camera`` element);
- ``view_indexes_per_point``: for each point, ``-1`` then the frame numbers that see it;
- ``undistorted_mask.bmp``: 8-bit grey, 255 inside the field of view.

The writers here take plain arrays and return text; :mod:`endomix.labels.sfm.export` gathers the
arrays from a dataset. Numbers are written with up to 9 significant digits (``%.9g``): the sample's
own values (6 significant digits in motion.yaml and the intrinsics, 8 in the PLY) are written back
byte for byte (tested), ours keep float32-level precision.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

MOTION_YAML = "motion.yaml"
INTRINSICS = "camera_intrinsics_per_view"
VISIBLE = "visible_view_indexes"
SELECTED = "selected_indexes"
STRUCTURE = "structure.ply"
VIEWS_PER_POINT = "view_indexes_per_point"
MASK = "undistorted_mask.bmp"
TEXT_FILES = (INTRINSICS, MOTION_YAML, VISIBLE, SELECTED, STRUCTURE, VIEWS_PER_POINT)


def frame_name(number: int) -> str:
    """The layout's file name of frame ``number`` (``00004584.jpg``)."""
    return f"{int(number):08d}.jpg"


def num(v: float) -> str:
    """A number as the layout writes it: at most 9 significant digits, C++ stream style (%g)."""
    return f"{float(v):.9g}"


def intrinsics_text(params: Sequence[float]) -> str:
    """``fx``, ``fy``, ``cx``, ``cy``, one value a line (the principal point as the caller gives it)."""
    if len(params) != 4:
        raise ValueError("camera_intrinsics_per_view holds fx, fy, cx, cy")
    return "".join(num(v) + "\n" for v in params)


def quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, with w >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat()  # scipy: (x, y, z, w)
    return -q if q[3] < 0 else q


def motion_text(positions: np.ndarray, quaternions_xyzw: np.ndarray) -> str:
    """motion.yaml from camera-to-world positions (N,3) and orientations (N,4, x y z w)."""
    lines = ["header: ", "  seq: 0", "  stamp: 0.000000000", "  frame_id: ", "poses[]:"]
    for i, (p, q) in enumerate(zip(np.asarray(positions).reshape(-1, 3), np.asarray(quaternions_xyzw).reshape(-1, 4),
                                   strict=True)):
        lines += [f"  poses[{i}]: ", "    position: ", f"      x: {num(p[0])}", f"      y: {num(p[1])}",
                  f"      z: {num(p[2])}", "    orientation: ", f"      x: {num(q[0])}", f"      y: {num(q[1])}",
                  f"      z: {num(q[2])}", f"      w: {num(q[3])}"]
    return "\n".join(lines) + "\n"


def motion_from_world_from_cam(world_from_cam: np.ndarray) -> str:
    """motion.yaml from camera-to-world 4x4 poses (N,4,4)."""
    T = np.asarray(world_from_cam, np.float64).reshape(-1, 4, 4)
    quats = np.stack([quaternion_xyzw(t[:3, :3]) for t in T]) if len(T) else np.zeros((0, 4))
    return motion_text(T[:, :3, 3], quats)


def indexes_text(numbers: Sequence[int]) -> str:
    """visible_view_indexes / selected_indexes: one frame number a line."""
    return "".join(f"{int(n)}\n" for n in numbers)


def views_per_point_text(views: Sequence[Sequence[int]]) -> str:
    """view_indexes_per_point: for each point ``-1``, then the frame numbers that see it."""
    out = []
    for v in views:
        out.append("-1\n")
        out.extend(f"{int(n)}\n" for n in v)
    return "".join(out)


_PLY_CAMERA = ("view_px", "view_py", "view_pz", "x_axisx", "x_axisy", "x_axisz", "y_axisx", "y_axisy", "y_axisz",
               "z_axisx", "z_axisy", "z_axisz", "focal", "scalex", "scaley", "centerx", "centery")


def structure_text(points: np.ndarray) -> str:
    """structure.ply (ASCII) of points (P,3), with the header PCL writes (as in the sample)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    head = ["ply", "format ascii 1.0", "comment PCL generated", f"element vertex {len(pts)}",
            "property float x", "property float y", "property float z", "element camera 1",
            *(f"property float {n}" for n in _PLY_CAMERA), "property int viewportx", "property int viewporty",
            "property float k1", "property float k2", "end_header"]
    body = [f"{num(x)} {num(y)} {num(z)}" for x, y, z in pts]
    # PCL's default viewpoint: at the origin, axes aligned, viewport = the cloud's width x height (P x 1)
    camera = f"0 0 0 1 0 0 0 1 0 0 0 1 0 0 0 0 0 {len(pts)} 1 0 0"
    return "\n".join([*head, *body, camera]) + "\n"
