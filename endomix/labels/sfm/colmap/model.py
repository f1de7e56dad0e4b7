"""Sparse models: :class:`SparseModel` (plain numpy, our convention) and its conversion to and from a
``pycolmap.Reconstruction`` (observations and principal point -0.5 on the way out, +0.5 on the way
in), reading an exported model (:func:`load_model`) or any COLMAP model (:func:`read_colmap_model`),
reprojection residuals, and what mapping and bundle adjustment share (point colours, COLMAP's log level).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endomix.errors import InputError
from endomix.labels.sfm.colmap.camera import project


@dataclass
class SparseModel:
    """A reconstruction in plain numpy, in our conventions.

    ``frame_ids`` (R,) int64 sorted clip frame indices of the registered frames, ``cam_from_world``
    (R,4,4); ``K`` (3,3) with integer pixel centres, ``camera_model`` and ``dist`` (SIMPLE_RADIAL:
    [k]; OPENCV: [k1, k2, p1, p2]; PINHOLE: []). ``points3D`` (P,3) with per-point ``point_errors``;
    tracks in CSR form: point p is observed at ``track_xy[o[p]:o[p+1]]`` in frames
    ``track_frames[o[p]:o[p+1]]`` (clip frame indices), ``o = track_offsets``.
    """

    width: int
    height: int
    frame_ids: np.ndarray
    cam_from_world: np.ndarray
    K: np.ndarray
    camera_model: str
    camera_params: np.ndarray  # COLMAP's own parameter vector (principal point at +0.5)
    dist: np.ndarray
    points3D: np.ndarray
    point_errors: np.ndarray
    track_offsets: np.ndarray
    track_frames: np.ndarray
    track_xy: np.ndarray
    mean_reprojection_error: float
    num_models: int = 1
    init_focal_factor: float = 0.0  # initial focal / max(W, H) of the kept attempt (0: fixed intrinsics)
    mapping_attempts: int = 1       # incremental mapping runs (1 + retries, see ``reconstruct``)

    @property
    def track_point(self) -> np.ndarray:
        """Point id of every track element (L,)."""
        return np.repeat(np.arange(len(self.points3D)), np.diff(self.track_offsets))

    def pose(self, frame_id: int) -> np.ndarray:
        """cam_from_world of a registered clip frame."""
        i = np.searchsorted(self.frame_ids, frame_id)
        if i >= len(self.frame_ids) or self.frame_ids[i] != frame_id:
            raise KeyError(f"frame {frame_id} is not registered")
        return self.cam_from_world[i]


def _set_colmap_logging() -> None:
    import pycolmap

    # COLMAP logs every mapping step at INFO through glog; only our --verbose wants that.
    verbose = logging.getLogger("endomix").isEnabledFor(logging.DEBUG)
    pycolmap.logging.minloglevel = 0 if verbose else 2


def _camera_of(rec) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
    """The first camera of ``rec``, its K (integer pixel centres), parameter vector and distortion."""
    cam = next(iter(rec.cameras.values()))
    K = np.asarray(cam.calibration_matrix(), np.float64).copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    params = np.asarray(cam.params, np.float64).copy()
    dist = params[list(cam.extra_params_idxs())] if len(cam.extra_params_idxs()) else np.zeros(0)
    return cam, K, params, dist


def _to_numpy(rec, id_to_frame: dict[int, int], width: int, height: int, num_models: int) -> SparseModel:
    cam, K, params, dist = _camera_of(rec)
    reg = sorted((id_to_frame[iid], iid) for iid, im in rec.images.items() if im.has_pose)
    frame_ids = np.array([f for f, _ in reg], np.int64)
    poses = np.stack([np.asarray(rec.images[iid].cam_from_world().matrix(), np.float64) for _, iid in reg])
    T = np.tile(np.eye(4), (len(reg), 1, 1))
    T[:, :3, :4] = poses
    pids = sorted(rec.points3D)
    xyz = np.zeros((len(pids), 3))
    err = np.zeros(len(pids))
    offs = [0]
    tf: list[int] = []
    txy: list[tuple[float, float]] = []
    for k, pid in enumerate(pids):
        p = rec.points3D[pid]
        xyz[k] = p.xyz
        err[k] = p.error
        els = sorted((id_to_frame[e.image_id], e.image_id, e.point2D_idx) for e in p.track.elements)
        for f, iid, idx in els:
            xy = rec.images[iid].points2D[idx].xy
            tf.append(f)
            txy.append((xy[0] - 0.5, xy[1] - 0.5))
        offs.append(len(tf))
    return SparseModel(
        width=width, height=height, frame_ids=frame_ids, cam_from_world=T, K=K,
        camera_model=str(cam.model_name), camera_params=params, dist=np.asarray(dist, np.float64),
        points3D=xyz, point_errors=err, track_offsets=np.array(offs, np.int64),
        track_frames=np.array(tf, np.int64), track_xy=np.array(txy, np.float32).reshape(-1, 2),
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()), num_models=num_models,
    )


def _from_numpy(model: SparseModel, track_xy: np.ndarray, keep: np.ndarray):
    """A pycolmap.Reconstruction of ``model`` with the observations ``track_xy`` (our convention) where
    ``keep``: one camera, one trivial frame per registered image (image id = clip frame index + 1, the
    build's database ids), whose 2D points are the tracks' observations, one 3D point per track with at
    least 2 kept observations."""
    import pycolmap

    cam = pycolmap.Camera.create_from_model_name(1, model.camera_model, float(model.K[0, 0]), model.width,
                                                 model.height)
    cam.params = np.asarray(model.camera_params, np.float64)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    fi = np.searchsorted(model.frame_ids, model.track_frames)
    # every observation is a 2D point of its image (kept or not), numbered in track order
    order = np.lexsort((np.arange(len(fi)), fi))
    slot = np.empty(len(fi), np.int64)
    starts = np.searchsorted(fi[order], np.arange(len(model.frame_ids)))
    slot[order] = np.arange(len(fi)) - starts[fi[order]]
    xy = np.asarray(track_xy, np.float64) + 0.5  # our convention -> COLMAP's
    for i, fid in enumerate(model.frame_ids):
        sel = order[fi[order] == i]
        img = pycolmap.Image(name=f"{int(fid):06d}.png", keypoints=xy[sel].reshape(-1, 2), camera_id=1,
                             image_id=int(fid) + 1)
        T = model.cam_from_world[i]
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
    # each point's kept observations as plain ints (numpy scalars per element were most of the time)
    kept = np.flatnonzero(np.asarray(keep, bool))
    point = model.track_point[kept]
    image = (model.frame_ids[fi[kept]] + 1).tolist()
    slots = slot[kept].tolist()
    bounds = np.searchsorted(point, np.arange(len(model.points3D) + 1)).tolist()
    for p in range(len(model.points3D)):
        a, b = bounds[p], bounds[p + 1]
        if b - a < 2:
            continue
        track = pycolmap.Track()
        for j in range(a, b):
            track.add_element(image[j], slots[j])
        rec.add_point3D(model.points3D[p], track)
    return rec


def _read_adjusted(rec, model: SparseModel, track_xy: np.ndarray, keep: np.ndarray) -> SparseModel:
    """``rec`` = ``_from_numpy(model, track_xy, keep)`` after bundle adjustment (and point deletions)
    back as a :class:`SparseModel`, equal to :func:`_to_numpy` of it (tested) without reading its
    tracks: an adjustment moves poses, points and intrinsics but no observation, so the tracks are
    the kept observations of the points that remain. Reading them observation by observation was most
    of the time of a track completion's adjustment."""
    cam, K, params, dist = _camera_of(rec)
    T = np.tile(np.eye(4), (len(model.frame_ids), 1, 1))
    for i, fid in enumerate(model.frame_ids):
        T[i, :3, :4] = np.asarray(rec.images[int(fid) + 1].cam_from_world().matrix(), np.float64)
    keep = np.asarray(keep, bool)
    tp = model.track_point
    n_kept = np.bincount(tp[keep], minlength=len(model.points3D))
    made = np.flatnonzero(n_kept >= 2)              # the points _from_numpy added, ids 1, 2, ... in order
    alive = np.array([rec.exists_point3D(int(k) + 1) for k in range(len(made))], bool)
    src = made[alive]
    pids = np.flatnonzero(alive) + 1
    xyz = np.array([rec.points3D[int(q)].xyz for q in pids], np.float64).reshape(-1, 3)
    err = np.array([rec.points3D[int(q)].error for q in pids], np.float64)
    new_id = np.full(len(model.points3D), -1)
    new_id[src] = np.arange(len(src))
    obs = np.flatnonzero(keep & (new_id[tp] >= 0))
    # each track by frame, then observation order (as _to_numpy sorts by frame, image, 2D point)
    obs = obs[np.lexsort((obs, model.track_frames[obs], new_id[tp[obs]]))]
    counts = np.bincount(new_id[tp[obs]], minlength=len(src))
    xy = (np.asarray(track_xy, np.float64)[obs] + 0.5) - 0.5   # as COLMAP holds them, then ours
    return SparseModel(
        width=model.width, height=model.height, frame_ids=model.frame_ids.copy(), cam_from_world=T, K=K,
        camera_model=str(cam.model_name), camera_params=params, dist=np.asarray(dist, np.float64),
        points3D=xyz, point_errors=err, track_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        track_frames=model.track_frames[obs].astype(np.int64), track_xy=xy.astype(np.float32),
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()), num_models=model.num_models,
    )


def reprojection_residuals(model: SparseModel) -> np.ndarray:
    """(L,) distance in px between each observation and its point's projection through the camera."""
    fi = np.searchsorted(model.frame_ids, model.track_frames)
    tp = model.track_point
    out = np.full(len(fi), np.inf)
    for i in np.unique(fi):
        sel = np.flatnonzero(fi == i)
        T = model.cam_from_world[i]
        xy, z = project(model.points3D[tp[sel]] @ T[:3, :3].T + T[:3, 3], model.camera_model, model.K, model.dist)
        d = np.linalg.norm(xy - model.track_xy[sel], axis=1)
        out[sel] = np.where((z > 0) & np.isfinite(d), d, np.inf)
    return out


def point_colours(model: SparseModel, frames: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Each point's colour, the mean RGB of the frame pixels at its observations (rounded to the
    nearest pixel, those inside the frame; ``frames`` by clip frame index): ``(colours (P,3) uint8,
    coloured (P,) bool)``, False where no observation fell inside its frame."""
    n = len(model.points3D)
    acc = np.zeros((n, 3))
    cnt = np.zeros(n, np.int64)
    tp = model.track_point
    xy = np.asarray(model.track_xy, np.float64)
    for f in np.unique(model.track_frames):
        img = frames[int(f)]
        sel = np.flatnonzero(model.track_frames == f)
        c, r = np.rint(xy[sel, 0]).astype(np.int64), np.rint(xy[sel, 1]).astype(np.int64)
        ok = (r >= 0) & (r < img.shape[0]) & (c >= 0) & (c < img.shape[1])
        sel, c, r = sel[ok], c[ok], r[ok]
        # sums of integers: exact in float64 whatever the order
        np.add.at(acc, tp[sel], img[r, c, :3].astype(np.float64))
        np.add.at(cnt, tp[sel], 1)
    coloured = cnt > 0
    out = np.zeros((n, 3), np.uint8)
    out[coloured] = np.clip(np.rint(acc[coloured] / cnt[coloured, None]), 0, 255).astype(np.uint8)
    return out, coloured


def _colour_points(rec, model: SparseModel, frames: dict[int, np.ndarray]) -> None:
    """Set the colour of every 3D point of ``rec`` (point ids in the order of ``model``'s points, as
    :func:`_to_numpy` reads them) to :func:`point_colours`."""
    colours, coloured = point_colours(model, frames)
    for k, pid in enumerate(sorted(rec.points3D)):
        if coloured[k]:
            rec.points3D[pid].color = colours[k]


def load_model(model_dir: str | Path, width: int, height: int) -> SparseModel:
    """Read a model that :func:`reconstruct` exported (``DATASET/colmap/<clip_id>/``) back as a
    :class:`SparseModel`, so labelling can be re-run without matching and mapping again. Image names
    are ``<clip frame index>.png`` (what the export writes)."""
    import pycolmap

    p = Path(model_dir)
    if not (p / "images.bin").is_file() and not (p / "images.txt").is_file():
        raise InputError(f"{p} holds no COLMAP model (images.bin); pass DATASET/colmap/<clip_id>")
    rec = pycolmap.Reconstruction(str(p))
    try:
        id_to_frame = {iid: int(Path(im.name).stem) for iid, im in rec.images.items()}
    except ValueError:
        raise InputError(f"{p}: image names are not clip frame indices (000123.png); not an endomix export") from None
    return _to_numpy(rec, id_to_frame, width, height, num_models=1)



# Camera models an imported model may use: those the labelling and the shard format describe
# (docs/format.md, ``distortion``).
IMPORT_CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


@dataclass(frozen=True)
class ColmapImport:
    """A COLMAP sparse model read by :func:`read_colmap_model`: the model in our conventions, the image
    names of its frames (frame index ``i`` = ``names[i]``, every image of the model, registered or
    not, in natural name order) and the files it was read from."""

    model: SparseModel
    names: tuple[str, ...]
    files: dict[str, str]  # role (cameras, images, points3D) -> path


def read_colmap_model(model_dir: str | Path) -> ColmapImport:
    """Any COLMAP sparse model (``cameras``, ``images``, ``points3D`` as .bin or .txt) as a
    :class:`SparseModel`: one camera (several cameras are accepted only with identical intrinsics),
    of a model in :data:`IMPORT_CAMERA_MODELS`; observations and principal point moved to integer
    pixel centres (-0.5). Frame indices are the images' positions in natural name order. Raises
    InputError naming the file for a model that cannot be read or a camera that is not supported."""
    import pycolmap

    from endomix.paths import natural_key

    p = Path(model_dir)
    ext = ".bin" if (p / "images.bin").is_file() else ".txt"
    files = {k: str(p / f"{k}{ext}") for k in ("cameras", "images", "points3D")}
    for f in files.values():
        if not Path(f).is_file():
            raise InputError(f"{f}: missing; a COLMAP sparse model needs cameras, images and points3D "
                             "(.bin or .txt)")
    try:
        rec = pycolmap.Reconstruction(str(p))
    except Exception as exc:  # pycolmap raises its own error types for unreadable files
        raise InputError(f"{p}: cannot read the COLMAP model ({str(exc).splitlines()[0] if str(exc) else exc})"
                         ) from None
    cams = list(rec.cameras.values())
    if not cams:
        raise InputError(f"{files['cameras']}: no camera; the model has nothing to label")
    first = cams[0]
    model = str(first.model_name)
    if model not in IMPORT_CAMERA_MODELS:
        raise InputError(f"{files['cameras']}: camera model {model} is not supported; undistort the images "
                         f"and their model (colmap image_undistorter) or use one of {', '.join(IMPORT_CAMERA_MODELS)}")
    for c in cams[1:]:
        if (str(c.model_name) != model or (c.width, c.height) != (first.width, first.height)
                or not np.allclose(np.asarray(c.params), np.asarray(first.params), rtol=1e-9, atol=1e-9)):
            raise InputError(f"{files['cameras']}: {len(cams)} cameras with different intrinsics; EndoMix "
                             "labels a sequence of one camera (split the model or share the camera)")
    names = tuple(sorted((im.name for im in rec.images.values()), key=natural_key))
    index = {n: i for i, n in enumerate(names)}
    id_to_frame = {iid: index[im.name] for iid, im in rec.images.items()}
    # _to_numpy reads the first camera: every image's camera has the same intrinsics (checked above)
    out = _to_numpy(rec, id_to_frame, int(first.width), int(first.height), num_models=1)
    return ColmapImport(out, names, files)
