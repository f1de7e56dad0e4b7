"""Reading existing reconstructions (a reference SfM) as our own :class:`SparseModel`.

Two layouts (docs/sfm.md, "Labels from an existing reconstruction"):

- ``colmap``: a COLMAP sparse model, ``cameras`` / ``images`` / ``points3D`` as .bin or .txt (read
  through pycolmap in :mod:`endomix.labels.sfm.colmap`), with its image folder.
- ``ddl``: a sequence in the layout of Liu et al.'s SfM training data (also read by the EndoMatcher
  authors' trainer): ``camera_intrinsics_per_view`` (fx, fy, cx, cy, one number a line, per view or
  once), ``motion.yaml`` (one camera-to-world pose per registered view: position x y z, orientation
  quaternion x y z w), ``visible_view_indexes`` (the frame numbers of the registered views, in pose
  order), ``structure.ply`` (the 3-D points, ASCII PLY), ``view_indexes_per_point`` (per point: -1, then
  the frame numbers that see it), ``undistorted_mask.bmp`` (the valid region) and the frames, named by
  frame number (``00004584.jpg``), already undistorted (a PINHOLE camera). The layout stores no 2-D
  observations: **the observation of point p in view v is its projection** through the layout's own
  camera, so its reprojection error is 0 by construction and the layout carries no floor of its own.
  Its K is read as given (integer pixel centres, as the authors' code indexes pixels by rounding the
  projection); the poses are inverted to cam_from_world here, at the boundary.

:func:`read_model` returns an :class:`ImportedModel` at the images' full resolution; frame index ``i``
(``model.frame_ids``) is the ``i``-th frame of the sequence (``frames[i]``), in frame-number order for
ddl and in natural image-name order for colmap. :func:`scale_model` takes it to the size of a build.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from endomix.errors import InputError
from endomix.geometry import invert_pose, scale_intrinsics, scale_points
from endomix.labels.sfm.colmap import SparseModel, colmap_params

FORMATS = ("auto", "colmap", "ddl")
DDL_FILES = ("camera_intrinsics_per_view", "motion.yaml", "visible_view_indexes", "structure.ply",
             "view_indexes_per_point")
DDL_MASK = "undistorted_mask.bmp"


@dataclass(frozen=True)
class ImportedModel:
    """A reconstruction read by :func:`read_model`.

    ``model``: the :class:`SparseModel` in our conventions at the images' resolution (frame ids are
    frame indices, keys of ``frames``); ``frames``: every frame of the sequence by frame index (the
    registered ones and the rest); ``mask``: the valid-region mask file, or None; ``provenance``:
    JSON-able, what was read (``format``, ``path``, ``files`` with their SHA-256, ``frame_names``,
    ``frame_numbers`` or None, ``observations``: ``stored`` or ``projected``, counts).
    """

    model: SparseModel
    frames: dict[int, Path]
    mask: Path | None
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def frame_numbers(self) -> list[int] | None:
        """Source frame number of each frame index (from the file names), or None."""
        return self.provenance.get("frame_numbers")


def detect_format(path: str | Path) -> str:
    """``ddl`` where motion.yaml and structure.ply are, ``colmap`` where cameras.bin/.txt is."""
    p = Path(path)
    if (p / "motion.yaml").is_file() and (p / "structure.ply").is_file():
        return "ddl"
    if any((p / f"cameras{e}").is_file() for e in (".bin", ".txt")):
        return "colmap"
    raise InputError(f"{p}: neither a COLMAP sparse model (cameras.bin/.txt) nor a ddl sequence "
                     "(motion.yaml + structure.ply); pass the model's folder or --model-format")


def read_model(path: str | Path, fmt: str = "auto", images: str | Path | None = None) -> ImportedModel:
    """Read a reconstruction (``fmt``: auto, colmap or ddl) with its frames (``images``: the image
    folder; default: ddl, the sequence folder itself; colmap, ``images/`` next to the model or one or
    two levels up, COLMAP's project layout). Raises InputError naming the file for missing images, an
    unsupported camera or degenerate poses."""
    p = Path(path)
    if not p.is_dir():
        raise InputError(f"{p}: no such folder; pass a COLMAP sparse model or a ddl sequence folder")
    if fmt not in FORMATS:
        raise InputError(f"--model-format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "auto":
        fmt = detect_format(p)
    out = _read_ddl(p, images) if fmt == "ddl" else _read_colmap(p, images)
    _check_poses(out.model, out.provenance["pose_file"])
    return out


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _frame_numbers(names: list[str]) -> list[int] | None:
    nums = []
    for n in names:
        m = re.search(r"(\d+)$", Path(n).stem)
        if not m:
            return None
        nums.append(int(m.group(1)))
    return nums if len(set(nums)) == len(nums) else None


def _check_image(path: Path, listed_in: str, images_dir: Path) -> None:
    if not path.is_file():
        raise InputError(f"{listed_in}: image {path.name} is not in {images_dir}; pass --images with the "
                         "model's image folder")


def _image_size(path: Path) -> tuple[int, int]:
    from endomix.imagefiles import imread

    img = imread(path)
    if img is None:
        raise InputError(f"{path}: cannot read it as an image")
    return int(img.shape[1]), int(img.shape[0])


def _check_poses(model: SparseModel, pose_file: str) -> None:
    """Degenerate poses: fewer than 2, not finite, not rotations, or all at one camera centre."""
    T = model.cam_from_world
    if len(T) < 2:
        raise InputError(f"{pose_file}: {len(T)} registered frame(s); labels need at least 2 posed frames")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{pose_file}: a pose is not finite (NaN or inf); the model's poses are degenerate")
    R = T[:, :3, :3]
    orth = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((orth > 1e-4) | (det < 0.5))
    if len(bad):
        raise InputError(f"{pose_file}: the pose of frame index {int(model.frame_ids[bad[0]])} is not a rotation "
                         "(zero or non-unit quaternion?); the model's poses are degenerate")
    c = -np.einsum("nji,nj->ni", R, T[:, :3, 3])
    extent = np.linalg.norm(model.points3D - np.median(model.points3D, axis=0), axis=1)
    scale = float(np.median(extent)) if len(extent) else 1.0
    if np.linalg.norm(c - c[0], axis=1).max() <= 1e-9 * max(scale, 1e-12):
        raise InputError(f"{pose_file}: every camera is at the same centre (no baseline); the model's poses "
                         "are degenerate")


# --- COLMAP ----------------------------------------------------------------------------------------


def _colmap_images_dir(p: Path, images: str | Path | None) -> Path:
    if images is not None:
        d = Path(images)
        if not d.is_dir():
            raise InputError(f"--images {d}: no such folder")
        return d
    for d in (p / "images", p.parent / "images", p.parent.parent / "images"):
        if d.is_dir():
            return d
    raise InputError(f"{p}: no images/ folder next to the COLMAP model; pass --images with its image folder")


def _read_colmap(p: Path, images: str | Path | None) -> ImportedModel:
    from endomix.labels.sfm.colmap import read_colmap_model, reprojection_residuals

    imp = read_colmap_model(p)
    img_dir = _colmap_images_dir(p, images)
    frames = {}
    for i, name in enumerate(imp.names):
        f = img_dir / name
        _check_image(f, imp.files["images"], img_dir)
        frames[i] = f
    m = imp.model
    size = _image_size(frames[int(m.frame_ids[0])] if len(m.frame_ids) else frames[0])
    if size != (m.width, m.height):
        raise InputError(f"{frames[int(m.frame_ids[0])]}: the image is {size[0]}x{size[1]} but the camera in "
                         f"{imp.files['cameras']} is {m.width}x{m.height}; pass the model's own images")
    res = reprojection_residuals(m)
    if len(m.point_errors) and np.any(m.point_errors < 0):
        # a model written without errors (-1): the mean residual of each point's track
        tp = m.track_point
        sums = np.bincount(tp, np.where(np.isfinite(res), res, 0.0), len(m.points3D))
        m = replace(m, point_errors=sums / np.maximum(np.diff(m.track_offsets), 1))
    names = list(imp.names)
    prov = {"format": "colmap", "path": str(p.resolve()), "images": str(img_dir.resolve()),
            "pose_file": imp.files["images"],
            "files": {Path(f).name: _sha256(Path(f)) for f in imp.files.values()},
            "frame_names": names, "frame_numbers": _frame_numbers(names), "observations": "stored",
            "camera_model": m.camera_model, "K": m.K.tolist(), "dist": m.dist.tolist(),
            "width": m.width, "height": m.height, "frames": len(names), "registered": int(len(m.frame_ids)),
            "points3D": int(len(m.points3D)), "observations_count": int(len(m.track_frames)),
            "reprojection_error_median_px": float(np.median(res[np.isfinite(res)])) if np.isfinite(res).any()
            else None, "mean_reprojection_error": float(m.mean_reprojection_error)}
    return ImportedModel(m, frames, None, prov)


# --- ddl (Liu et al.'s layout) ---------------------------------------------------------------------


def _numbers(path: Path, kind: type = float) -> list:
    try:
        return [kind(float(t)) if kind is int else kind(t) for t in path.read_text().split()]
    except (OSError, ValueError):
        raise InputError(f"{path}: cannot read it as a list of numbers") from None


def read_motion_yaml(path: Path) -> np.ndarray:
    """(N,4,4) camera-to-world poses of a motion.yaml, in ``poses[i]`` order."""
    poses: dict[int, dict[str, dict[str, float]]] = {}
    cur, part = None, None
    try:
        for line in path.read_text().splitlines():
            s = line.strip()
            if m := re.fullmatch(r"poses\[(\d+)\]:", s):
                cur = poses.setdefault(int(m.group(1)), {})
            elif cur is not None and s in ("position:", "orientation:"):
                part = cur.setdefault(s[:-1], {})
            elif cur is not None and part is not None and (m := re.fullmatch(r"([xyzw]):\s*(\S+)", s)):
                part[m.group(1)] = float(m.group(2))
    except (OSError, ValueError):
        raise InputError(f"{path}: cannot read the poses (poses[i]: position x y z, orientation x y z w)") from None
    if not poses or sorted(poses) != list(range(len(poses))):
        raise InputError(f"{path}: no poses[0..N-1] entries; not a motion.yaml of the ddl layout")
    out = np.tile(np.eye(4), (len(poses), 1, 1))
    for i in range(len(poses)):
        try:
            pos, q = poses[i]["position"], poses[i]["orientation"]
            qv = np.array([q["x"], q["y"], q["z"], q["w"]])
            n = float(np.linalg.norm(qv))
            if not np.isfinite(n) or abs(n - 1.0) > 1e-2:
                raise InputError(f"{path}: poses[{i}] has an orientation of norm {n:g}, not a unit quaternion "
                                 "(not a rotation); the model's poses are degenerate")
            out[i, :3, :3] = Rotation.from_quat(qv / n).as_matrix()  # x, y, z, w: scipy's order too
            out[i, :3, 3] = [pos["x"], pos["y"], pos["z"]]
        except KeyError:
            raise InputError(f"{path}: poses[{i}] lacks a position x y z or an orientation x y z w") from None
    return out


def read_ascii_ply(path: Path) -> np.ndarray:
    """(P,3) x y z of the vertices of an ASCII PLY (other elements and properties ignored)."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        raise InputError(f"{path}: cannot read it") from None
    if not lines or lines[0].strip() != "ply" or not any(ln.startswith("format ascii") for ln in lines[:3]):
        raise InputError(f"{path}: not an ASCII PLY file (binary PLY is not read; convert it to ASCII)")
    elements: list[tuple[str, int, list[str]]] = []
    body = None
    for i, ln in enumerate(lines[1:], start=1):
        t = ln.split()
        if not t:
            continue
        if t[0] == "element":
            elements.append((t[1], int(t[2]), []))
        elif t[0] == "property" and elements:
            elements[-1][2].append(t[-1])
        elif t[0] == "end_header":
            body = i + 1
            break
    if body is None:
        raise InputError(f"{path}: no end_header; not a PLY file")
    start = body
    for name, count, props in elements:
        if name == "vertex":
            try:
                ix = [props.index(a) for a in ("x", "y", "z")]
                rows = np.array([lines[start + k].split() for k in range(count)], np.float64).reshape(count, -1)
            except (ValueError, IndexError):
                raise InputError(f"{path}: the vertex element is not {count} rows of x y z") from None
            return rows[:, ix]
        start += count
    raise InputError(f"{path}: no vertex element")


def _read_ddl(p: Path, images: str | Path | None) -> ImportedModel:
    from endomix.ingest.decode import frame_files

    for f in DDL_FILES:
        if not (p / f).is_file():
            raise InputError(f"{p / f}: missing; a ddl sequence needs {', '.join(DDL_FILES)}")
    img_dir = Path(images) if images is not None else p
    if not img_dir.is_dir():
        raise InputError(f"--images {img_dir}: no such folder")
    ff = frame_files(img_dir)
    number_to_index = {n: i for i, n in enumerate(ff.numbers)}
    visible = _numbers(p / "visible_view_indexes", int)
    for n in visible:
        if n not in number_to_index:
            raise InputError(f"{p / 'visible_view_indexes'}: frame {n} has no image in {img_dir} (frames are "
                             "named by frame number, e.g. 00004584.jpg); pass --images with the sequence's frames")
    # the camera: fx, fy, cx, cy per view (or once); one camera for the sequence
    intr = np.asarray(_numbers(p / "camera_intrinsics_per_view"), np.float64)
    f_intr = p / "camera_intrinsics_per_view"
    if len(intr) == 0 or len(intr) % 4:
        raise InputError(f"{f_intr}: {len(intr)} numbers; need fx fy cx cy (4 a view)")
    per_view = intr.reshape(-1, 4)
    if not np.allclose(per_view, per_view[0], rtol=1e-6, atol=1e-6):
        raise InputError(f"{f_intr}: the views have different intrinsics; EndoMix labels a sequence of one "
                         "camera (unsupported camera)")
    fx, fy, cx, cy = per_view[0]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    first = ff.frames[number_to_index[visible[0]]]
    w, h = _image_size(first)
    if not (fx > 0 and fy > 0 and -0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise InputError(f"{f_intr}: fx {fx:g}, fy {fy:g}, principal point ({cx:g}, {cy:g}) is no camera of the "
                         f"{w}x{h} images (unsupported camera)")
    world_from_cam = read_motion_yaml(p / "motion.yaml")
    if len(world_from_cam) != len(visible):
        raise InputError(f"{p / 'motion.yaml'}: {len(world_from_cam)} poses for {len(visible)} visible views "
                         f"({p / 'visible_view_indexes'}); they must correspond one to one")
    with np.errstate(all="ignore"):
        cam_from_world = np.stack([np.linalg.inv(T) if np.all(np.isfinite(T)) and abs(np.linalg.det(T)) > 1e-12
                                   else np.full((4, 4), np.nan) for T in world_from_cam])
    xyz = read_ascii_ply(p / "structure.ply")
    views: list[list[int]] = []
    for n in _numbers(p / "view_indexes_per_point", int):
        if n < 0:
            views.append([])
        elif not views:
            raise InputError(f"{p / 'view_indexes_per_point'}: does not start with -1")
        else:
            views[-1].append(n)
    if len(views) != len(xyz):
        raise InputError(f"{p / 'view_indexes_per_point'}: {len(views)} points but structure.ply has {len(xyz)}")
    order = sorted(range(len(visible)), key=lambda k: number_to_index[visible[k]])
    frame_ids = np.array([number_to_index[visible[k]] for k in order], np.int64)
    T = cam_from_world[order]
    pose_of = {visible[k]: cam_from_world[k] for k in range(len(visible))}
    # observations: each point's projection into the views that see it (the layout stores none)
    offs, tf, txy, keep_pts = [0], [], [], []
    dropped = 0
    for pi, vs in enumerate(views):
        fr, xy = [], []
        for n in sorted(set(vs), key=lambda v: number_to_index.get(v, -1)):
            if n not in pose_of:
                dropped += 1
                continue
            Xc = pose_of[n][:3, :3] @ xyz[pi] + pose_of[n][:3, 3]
            if not np.all(np.isfinite(Xc)) or Xc[2] <= 0:
                dropped += 1
                continue
            u = K[0, 0] * Xc[0] / Xc[2] + K[0, 2]
            v = K[1, 1] * Xc[1] / Xc[2] + K[1, 2]
            if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
                dropped += 1
                continue
            fr.append(number_to_index[n])
            xy.append((u, v))
        if len(fr) < 2:
            dropped += len(fr)
            continue
        keep_pts.append(pi)
        tf.extend(fr)
        txy.extend(xy)
        offs.append(len(tf))
    model = SparseModel(
        width=w, height=h, frame_ids=frame_ids, cam_from_world=T, K=K, camera_model="PINHOLE",
        camera_params=np.asarray(colmap_params("PINHOLE", K, np.zeros(0)), np.float64), dist=np.zeros(0),
        points3D=xyz[keep_pts].reshape(-1, 3), point_errors=np.zeros(len(keep_pts)),
        track_offsets=np.array(offs, np.int64), track_frames=np.array(tf, np.int64),
        track_xy=np.array(txy, np.float32).reshape(-1, 2), mean_reprojection_error=0.0,
    )
    frames = {i: f for i, f in enumerate(ff.frames)}
    mask = p / DDL_MASK if (p / DDL_MASK).is_file() else None
    names = [f.name for f in ff.frames]
    files = [p / f for f in DDL_FILES] + ([mask] if mask is not None else [])
    prov = {"format": "ddl", "path": str(p.resolve()), "images": str(img_dir.resolve()),
            "pose_file": str(p / "motion.yaml"),
            "files": {f.name: _sha256(f) for f in files},
            "frame_names": names, "frame_numbers": list(ff.numbers),
            "observations": "projected",
            "observations_note": "the ddl layout stores which views see a point, not where: each observation "
                                 "is the point's projection, so the reprojection error is 0 by construction",
            "camera_model": "PINHOLE", "K": K.tolist(), "dist": [], "width": w, "height": h,
            "frames": len(names), "registered": int(len(frame_ids)), "points3D": int(len(keep_pts)),
            "points3D_in_file": int(len(xyz)), "observations_count": int(len(tf)),
            "observations_dropped": int(dropped), "reprojection_error_median_px": None,
            "mean_reprojection_error": None}
    return ImportedModel(model, frames, mask, prov)


# --- resizing --------------------------------------------------------------------------------------


def scale_model(model: SparseModel, width: int, height: int) -> SparseModel:
    """The model for frames resized to ``width`` x ``height``: K and the observations mapped by
    ``x -> (x + 0.5) * s - 0.5`` (docs/conventions.md), COLMAP's parameter vector likewise, errors
    scaled by the mean of the two factors; poses and points unchanged."""
    from endomix.labels.sfm.colmap import scale_camera_params

    if (width, height) == (model.width, model.height):
        return model
    sx, sy = width / model.width, height / model.height
    s = (sx + sy) / 2.0
    return replace(
        model, width=int(width), height=int(height), K=scale_intrinsics(model.K, sx, sy),
        camera_params=scale_camera_params(model.camera_model, model.camera_params, sx, sy),
        track_xy=scale_points(model.track_xy, sx, sy).astype(np.float32).reshape(-1, 2),
        point_errors=np.asarray(model.point_errors, np.float64) * s,
        mean_reprojection_error=float(model.mean_reprojection_error) * s,
    )


def world_from_cam(model: SparseModel) -> np.ndarray:
    """(R,4,4) camera-to-world poses (the ddl layout's motion.yaml convention)."""
    return np.stack([invert_pose(T) for T in model.cam_from_world])
