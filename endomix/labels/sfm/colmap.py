"""Every pycolmap call of the toolkit: database, two-view geometry, incremental mapping, export, similarity.

COLMAP puts pixel centres at +0.5; our convention (docs/conventions.md) puts them at integer
coordinates. This module adds 0.5 to keypoints written to the database and subtracts it from
everything read back (observations, principal point), and nowhere else in the toolkit does that.
What comes out is a plain-numpy :class:`SparseModel`: poses as cam_from_world 4x4, K in our
convention plus the distortion parameters of the camera model. :func:`project`, :func:`unproject`
and :func:`distort_normalized` run any COLMAP camera model through ``pycolmap.Camera`` (the
labelling projects with them), so COLMAP's distortion maths exists only in COLMAP.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endomix.errors import InputError
from endomix.features.keypoints import KeypointGraph
from endomix.labels.sfm.config import CAMERA_MODELS, MappingConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CameraSpec:
    """The shared camera of a clip: a COLMAP model to estimate, or fixed intrinsics (``K`` given)."""

    model: str
    K: np.ndarray | None = None  # our convention; when set the intrinsics are held fixed
    dist: np.ndarray | None = None  # a fixed camera's distortion (the model's extra parameters)

    @property
    def fixed(self) -> bool:
        """Whether the intrinsics are known and held fixed."""
        return self.K is not None

    def to_dict(self) -> dict:
        """A fixed camera as JSON: model, K (our convention) and distortion (a video's shared camera)."""
        return {"model": self.model, "K": np.asarray(self.K).tolist(), "dist": np.asarray(self.dist).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> CameraSpec:
        """The inverse of :meth:`to_dict`."""
        return cls(str(d["model"]), np.asarray(d["K"], np.float64).reshape(3, 3),
                   np.asarray(d["dist"], np.float64).reshape(-1))


DIST_PARAMS = {"PINHOLE": 0, "SIMPLE_RADIAL": 1, "OPENCV": 4}


def parse_camera(camera: str, width: int, height: int) -> CameraSpec:
    """``SIMPLE_RADIAL`` / ``PINHOLE`` / ``OPENCV``, or known intrinsics held fixed: a K.txt (3x3, at
    the clip's size, no distortion) or a camera.json ``{"model": M, "K": 3x3, "dist": [...]}`` with M
    one of those models and its distortion (SIMPLE_RADIAL: [k], fx = fy; OPENCV: [k1, k2, p1, p2]).
    K is in our convention (pixel centres at integers); the +0.5 is added here only."""
    if camera in CAMERA_MODELS:
        return CameraSpec(camera)
    p = Path(camera).expanduser()
    if not p.is_file():
        raise InputError(f"--camera {camera}: not a camera model ({', '.join(CAMERA_MODELS)}) and no such "
                         "file; pass a model name, a K.txt with a 3x3 intrinsics matrix or a camera.json")
    model, dist = "PINHOLE", np.zeros(0)
    try:
        if p.suffix == ".json":
            spec = json.loads(p.read_text())
            model = str(spec.get("model", "PINHOLE"))
            K = np.asarray(spec["K"], np.float64).reshape(3, 3)
            dist = np.asarray(spec.get("dist", []), np.float64).reshape(-1)
        else:
            K = np.load(p) if p.suffix == ".npy" else np.loadtxt(p)
            K = np.asarray(K, np.float64).reshape(3, 3)
    except (ValueError, OSError, KeyError, TypeError):
        raise InputError(f"--camera {p}: could not read a 3x3 matrix (9 numbers, row-major; in a .json: "
                         '{"model": ..., "K": [[...], [...], [...]], "dist": [...]})') from None
    if model not in DIST_PARAMS or len(dist) != DIST_PARAMS[model]:
        raise InputError(f"--camera {p}: model {model!r} with {len(dist)} distortion values; use PINHOLE (0), "
                         "SIMPLE_RADIAL (1: k) or OPENCV (4: k1 k2 p1 p2)")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or not np.all(np.isfinite(dist)):
        raise InputError(f"--camera {p}: not an intrinsics matrix (need fx, fy > 0 and last row 0 0 1)")
    if model == "SIMPLE_RADIAL" and not np.isclose(K[0, 0], K[1, 1]):
        raise InputError(f"--camera {p}: SIMPLE_RADIAL has one focal length but fx != fy; use OPENCV")
    if not (-0.5 <= K[0, 2] <= width - 0.5 and -0.5 <= K[1, 2] <= height - 0.5):
        raise InputError(f"--camera {p}: principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) is outside the "
                         f"{width}x{height} clip; K must be given at the clip's size")
    return CameraSpec(model, K, dist)


def colmap_params(model: str, K: np.ndarray, dist: np.ndarray) -> list[float]:
    """COLMAP's parameter vector of a camera in our convention (principal point moved by +0.5)."""
    cx, cy = float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
    d = [float(v) for v in np.asarray(dist, np.float64).reshape(-1)]
    if model in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE"):
        return [float(K[0, 0]), cx, cy, *d]
    return [float(K[0, 0]), float(K[1, 1]), cx, cy, *d]


def _normalised_camera(model: str, dist: np.ndarray):
    """A pycolmap.Camera of any COLMAP ``model`` with unit focal length, principal point 0 and the
    model's extra parameters ``dist`` (empty = no distortion): its img_from_cam is the model's
    distortion of normalised coordinates, cam_from_img its inverse.

    K is applied outside (in numpy, our convention) rather than through COLMAP's focal and principal
    point: a K whose fx != fy or with skew is applied as given, whatever focal layout the model has,
    and no pixel-centre shift enters (normalised coordinates have none).
    """
    import pycolmap

    dist = np.asarray(dist, np.float64).reshape(-1)
    try:
        # Width and height do not enter img_from_cam / cam_from_img.
        cam = pycolmap.Camera.create_from_model_name(1, model, 1.0, 1, 1)
    except Exception as e:  # pycolmap's own error type for an unknown model name
        raise ValueError(f"camera model {model} is not a COLMAP camera model") from e
    params = np.asarray(cam.params, np.float64).copy()
    ei = list(cam.extra_params_idxs())
    if len(dist) not in (0, len(ei)):
        raise ValueError(f"camera model {model} has {len(ei)} distortion parameters, got {len(dist)}")
    params[list(cam.focal_length_idxs())] = 1.0
    params[list(cam.principal_point_idxs())] = 0.0
    params[ei] = dist if len(dist) else 0.0
    cam.params = params
    return cam


def distort_normalized(u: np.ndarray, v: np.ndarray, model: str,
                       dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply a COLMAP camera model's distortion to normalised image coordinates ``(u, v)``
    (``pycolmap.Camera.img_from_cam``; any COLMAP model, fisheye ones included)."""
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    if u.size == 0:
        return u.copy(), v.copy()
    p = np.stack([u.reshape(-1), v.reshape(-1), np.ones(u.size)], axis=1)
    with np.errstate(invalid="ignore"):
        d = np.asarray(_normalised_camera(model, dist).img_from_cam(p, check_cheirality=False), np.float64)
    return d[:, 0].reshape(u.shape), d[:, 1].reshape(v.shape)


def project(points_cam: np.ndarray, model: str, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N,3) to pixels (N,2) through a COLMAP camera ``model``, and z-depths (N,).

    ``K`` and the returned pixels are in our convention (integer pixel centres). Points behind the
    camera are projected too, through ``(x/z, y/z)``: callers keep ``z > 0``.
    """
    p = np.asarray(points_cam, np.float64).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = p[:, 0] / z, p[:, 1] / z
    ud, vd = distort_normalized(u, v, model, dist)
    x = K[0, 0] * ud + K[0, 1] * vd + K[0, 2]
    y = K[1, 1] * vd + K[1, 2]
    return np.stack([x, y], axis=1), z


def unproject(xy: np.ndarray, model: str, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels (N,2) in our convention to undistorted normalised camera coordinates (N,2), the rays
    ``(x, y, 1)`` (``pycolmap.Camera.cam_from_img``); the inverse of :func:`project`."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if not len(xy):
        return np.zeros((0, 2))
    K = np.asarray(K, np.float64)
    vd = (xy[:, 1] - K[1, 2]) / K[1, 1]
    ud = (xy[:, 0] - K[0, 2] - K[0, 1] * vd) / K[0, 0]
    return np.asarray(_normalised_camera(model, dist).cam_from_img(np.stack([ud, vd], axis=1)), np.float64)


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


def _camera(spec: CameraSpec, width: int, height: int, focal_factor: float):
    import pycolmap

    if spec.fixed:
        K = spec.K
        cam = pycolmap.Camera.create_from_model_name(1, spec.model, float(K[0, 0]), width, height)
        cam.params = colmap_params(spec.model, K, spec.dist if spec.dist is not None else np.zeros(0))
        cam.has_prior_focal_length = True
        return cam
    f = focal_factor * max(width, height)
    return pycolmap.Camera.create_from_model_name(1, spec.model, f, width, height)


def _mapping_progress(n_images: int):
    """A callback for COLMAP's mapper: logs the registered frames so far (2 at the initial pair, then +1)."""
    state = {"registered": 2}
    step = max(1, n_images // 10)

    def on_next_image() -> None:
        state["registered"] += 1
        n = state["registered"]
        if n % step == 0 or n >= n_images:
            log.info("SfM mapping: %d of %d frames registered", min(n, n_images), n_images)

    return on_next_image


def _seeded_pipeline(o, cfg: MappingConfig, seed: int):
    """Settings both mappers share: single-threaded and seeded, several models, our minimum sizes."""
    o.num_threads = 1  # determinism: the same inputs give the same model in any process
    o.random_seed = int(seed)
    o.multiple_models = True
    o.min_model_size = cfg.min_registered
    o.min_num_matches = cfg.min_num_matches
    o.mapper.num_threads = 1
    o.mapper.random_seed = int(seed)
    return o


def mapper_options(cfg: MappingConfig, seed: int, fixed_intrinsics: bool):
    """IncrementalPipelineOptions relaxed for forward-moving endoscopy, single-threaded and seeded."""
    import pycolmap

    o = _seeded_pipeline(pycolmap.IncrementalPipelineOptions(), cfg, seed)
    o.extract_colors = False
    m = o.mapper
    m.init_min_tri_angle = cfg.init_min_tri_angle
    m.init_max_forward_motion = cfg.init_max_forward_motion
    m.init_min_num_inliers = cfg.init_min_num_inliers
    m.abs_pose_min_num_inliers = cfg.abs_pose_min_num_inliers
    m.filter_min_tri_angle = cfg.filter_min_tri_angle
    m.filter_max_reproj_error = cfg.filter_max_reproj_error
    o.triangulation.min_angle = cfg.tri_min_angle
    o.triangulation.random_seed = int(seed)
    # Global BA runs each time the model grows by these ratios; the local BA of every new frame
    # keeps it accurate in between (docs/sfm.md, "Speed"). COLMAP's defaults: 1.1, 1.1, 5.
    o.ba_global_frames_ratio = cfg.ba_global_frames_ratio
    o.ba_global_points_ratio = cfg.ba_global_points_ratio
    o.ba_global_max_refinements = cfg.ba_global_max_refinements
    if fixed_intrinsics:
        o.ba_refine_focal_length = False
        o.ba_refine_principal_point = False
        o.ba_refine_extra_params = False
        m.abs_pose_refine_focal_length = False
        m.abs_pose_refine_extra_params = False
    return o


def global_mapper_options(cfg: MappingConfig, seed: int, fixed_intrinsics: bool):
    """GlobalPipelineOptions (GLOMAP) with our triangulation angles, single-threaded and seeded."""
    import pycolmap

    o = _seeded_pipeline(pycolmap.GlobalPipelineOptions(), cfg, seed)
    m = o.mapper
    m.min_tri_angle_deg = cfg.tri_min_angle
    m.retriangulation.min_angle = cfg.tri_min_angle
    m.retriangulation.random_seed = int(seed)
    m.rotation_averaging.random_seed = int(seed)
    m.global_positioning.random_seed = int(seed)
    m.global_positioning.use_gpu = False
    m.bundle_adjustment.ceres.use_gpu = False
    if fixed_intrinsics:
        m.bundle_adjustment.refine_focal_length = False
        m.bundle_adjustment.refine_principal_point = False
        m.bundle_adjustment.refine_extra_params = False
    return o


def _set_colmap_logging() -> None:
    import pycolmap

    # COLMAP logs every mapping step at INFO through glog; only our --verbose wants that.
    verbose = logging.getLogger("endomix").isEnabledFor(logging.DEBUG)
    pycolmap.logging.minloglevel = 0 if verbose else 2


def mapping_focal_factors(cfg: MappingConfig, fixed_intrinsics: bool) -> tuple[float, ...]:
    """Initial focal factors of the mapping attempts: ``init_focal_factor``, then the retries.

    Fixed intrinsics have nothing to retry. Retries equal to an earlier factor are skipped.
    """
    if fixed_intrinsics:
        return (0.0,)
    out: list[float] = []
    for f in (cfg.init_focal_factor, *cfg.retry_focal_factors):
        if float(f) not in out:
            out.append(float(f))
    return tuple(out)


def reconstruct(graph: KeypointGraph, frame_ids: np.ndarray, width: int, height: int, camera: CameraSpec,
                cfg: MappingConfig, seed: int, export_dir: str | Path | None = None,
                frames: list[np.ndarray] | None = None) -> SparseModel:
    """Write the keypoint graph to a COLMAP database, verify pairs, map, keep the largest model.

    ``frame_ids[i]`` is the clip frame index of graph image ``i``. Mapping starts from a focal of
    ``init_focal_factor * max(W, H)``; when the largest model registers fewer than
    ``ceil(retry_min_registered_ratio * n)`` frames, mapping is run again (same database, same seed)
    from each of ``retry_focal_factors`` in turn, until one reaches that count; the model with the
    most registered frames is kept, ties going to the earlier attempt (docs/sfm.md, "Retries").
    Raises :class:`InputError` when no model is found. With ``export_dir`` the model is also written
    there in COLMAP's binary format (cameras.bin, images.bin, points3D.bin, ...) next to the
    ``database.db`` it was mapped from (cameras, images, keypoints, matches, two-view geometries);
    with ``frames`` (RGB, graph order) each point's colour is the mean of its observations' pixels.
    """
    import pycolmap

    _set_colmap_logging()
    frame_ids = np.asarray(frame_ids, np.int64)
    n_images = len(graph.keypoints)
    factors = mapping_focal_factors(cfg, camera.fixed)
    with tempfile.TemporaryDirectory(prefix="endomix-sfm-") as tmp:
        db_path = Path(tmp) / "database.db"
        image_dir = Path(tmp) / "images"
        image_dir.mkdir()
        cam = _camera(camera, width, height, factors[0])
        tv_opts = pycolmap.TwoViewGeometryOptions()
        tv_opts.ransac.max_error = cfg.verify_max_error_px
        tv_opts.ransac.random_seed = int(seed)
        tv_opts.min_num_inliers = cfg.verify_min_inliers
        tv_opts.detect_watermark = False  # FOV-masked endoscopy has static dark borders, not watermarks
        image_ids: list[int] = []
        n_verified = 0
        with pycolmap.Database.open(str(db_path)) as db:
            cam_id = db.write_camera(cam)
            cam = db.read_camera(cam_id)
            rig = pycolmap.Rig()
            rig.add_ref_sensor(cam.sensor_id)
            rig_id = db.write_rig(rig)
            for i, kp in enumerate(graph.keypoints):
                iid = db.write_image(pycolmap.Image(name=f"{int(frame_ids[i]):06d}.png", camera_id=cam_id))
                img = db.read_image(iid)
                fr = pycolmap.Frame()
                fr.rig_id = rig_id
                fr.add_data_id(img.data_id)
                db.write_frame(fr)
                db.write_keypoints(iid, np.asarray(kp, np.float32).reshape(-1, 2) + 0.5)
                image_ids.append(iid)
            for tvg, (a, b), m in _two_view_geometries(graph, cam, tv_opts, cfg):
                ia, ib = image_ids[int(a)], image_ids[int(b)]
                db.write_matches(ia, ib, m)
                if tvg is not None and len(tvg.inlier_matches) >= cfg.verify_min_inliers:
                    db.write_two_view_geometry(ia, ib, tvg)
                    n_verified += 1
        log.debug("%d of %d pairs verified", n_verified, len(graph.pairs))
        if n_verified == 0:
            raise InputError("SfM failed: no image pair passed geometric verification (too few or "
                             "inconsistent matches)")
        opts = (global_mapper_options if cfg.mapper == "global" else mapper_options)(cfg, seed, camera.fixed)
        run_mapper = pycolmap.global_mapping if cfg.mapper == "global" else pycolmap.incremental_mapping
        enough = int(np.ceil(cfg.retry_min_registered_ratio * n_images))
        best = None  # (registered, attempt, factor, recs, key)
        attempts = 0
        for attempt, factor in enumerate(factors):
            if attempt > 0:
                log.info("SfM registered %d of %d frames from focal %.2f x max(W, H); retrying from %.2f",
                         best[0] if best else 0, n_images, factors[attempt - 1], factor)
                with pycolmap.Database.open(str(db_path)) as db:
                    c = db.read_camera(cam_id)
                    c.params = _camera(camera, width, height, factor).params
                    db.update_camera(c)
            out_dir = Path(tmp) / f"sparse{attempt}"
            out_dir.mkdir()
            # the incremental mapper reports progress (registered frames); GLOMAP has no such callback
            progress = {} if cfg.mapper == "global" else {"next_image_callback": _mapping_progress(n_images)}
            recs = run_mapper(str(db_path), str(image_dir), str(out_dir), opts, **progress)
            attempts += 1
            if recs:
                # Largest model; ties go to the first index, so the choice is deterministic.
                key = max(sorted(recs), key=lambda k: recs[k].num_reg_images())
                n_reg = recs[key].num_reg_images()
                if best is None or n_reg > best[0]:
                    best = (n_reg, attempt, factor, recs, key)
            if best is not None and best[0] >= enough:
                break
        if best is None:
            raise InputError(f"SfM failed: {cfg.mapper} mapping found no model (no usable initial pair)")
        n_reg, attempt, factor, recs, key = best
        if attempt > 0:
            log.info("SfM kept attempt %d (focal %.2f x max(W, H)): %d of %d frames registered",
                     attempt + 1, factor, n_reg, n_images)
        rec = recs[key]
        id_to_frame = {iid: int(frame_ids[i]) for i, iid in enumerate(image_ids)}
        model = _to_numpy(rec, id_to_frame, width, height, num_models=len(recs))
        model.init_focal_factor = factor
        model.mapping_attempts = attempts
        if export_dir is not None:
            Path(export_dir).mkdir(parents=True, exist_ok=True)
            if frames is not None:
                _colour_points(rec, {iid: frames[i] for i, iid in enumerate(image_ids)})
            rec.write(str(export_dir))
            shutil.copyfile(db_path, Path(export_dir) / "database.db")
    return model


def _two_view_geometries(graph: KeypointGraph, cam, tv_opts, cfg: MappingConfig):
    """(geometry or None, pair, matches) of every pair with matches, in the graph's order.

    Each pair's RANSAC is seeded and independent of the others, so ``verify_threads`` threads
    (pycolmap releases the GIL) give the same geometries as one; the database is written by the
    caller in pair order.
    """
    import copy
    from concurrent.futures import ThreadPoolExecutor

    import pycolmap

    # pycolmap 4 verifies a pair of one camera without a prior focal by a relative pose with a
    # shared unknown focal (a 6-point solver, LO-RANSAC refinement); for another camera id it
    # fits F and H, as COLMAP 3 did, at a fifth of the CPU. Both give the database one camera.
    cam_b = cam
    if cfg.verify_model == "fundamental" and not cam.has_prior_focal_length:
        cam_b = copy.copy(cam)
        cam_b.camera_id = cam.camera_id + 1

    def one(i: int):
        a, b = graph.pairs[i]
        m = np.asarray(graph.matches[i], np.uint32).reshape(-1, 2)
        if len(m) < cfg.verify_min_inliers:
            return None, (a, b), m
        p0 = graph.keypoints[int(a)].astype(np.float64) + 0.5
        p1 = graph.keypoints[int(b)].astype(np.float64) + 0.5
        # Without a prior focal neither model uses the focal guess, so the retries can reuse
        # these geometries.
        return pycolmap.estimate_two_view_geometry(cam, p0, cam_b, p1, m, tv_opts), (a, b), m

    todo = [i for i, m in enumerate(graph.matches) if len(m)]
    with ThreadPoolExecutor(max(1, cfg.verify_threads)) as ex:
        yield from ex.map(one, todo)


def _colour_points(rec, image_of: dict[int, np.ndarray]) -> None:
    """Set every 3D point's colour to the mean RGB of the frame pixels at its observations."""
    for pid in rec.points3D:
        p = rec.points3D[pid]
        acc = np.zeros(3)
        n = 0
        for e in p.track.elements:
            img = image_of[e.image_id]
            x, y = rec.images[e.image_id].points2D[e.point2D_idx].xy - 0.5  # COLMAP -> integer centres
            c, r = int(round(x)), int(round(y))
            if 0 <= r < img.shape[0] and 0 <= c < img.shape[1]:
                acc += img[r, c, :3]
                n += 1
        if n:
            p.color = np.clip(np.rint(acc / n), 0, 255).astype(np.uint8)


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
    o = model.track_offsets
    for p in range(len(model.points3D)):
        els = [j for j in range(o[p], o[p + 1]) if keep[j]]
        if len(els) < 2:
            continue
        track = pycolmap.Track()
        for j in els:
            track.add_element(int(model.frame_ids[fi[j]]) + 1, int(slot[j]))
        rec.add_point3D(model.points3D[p], track)
    return rec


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


def _adjust(rec, opts) -> None:
    """Global bundle adjustment of every registered image, gauge fixed by two cameras: what
    ``pycolmap.bundle_adjustment`` does (same bytes, tested on the simulator), without its INFO
    lines, which that wrapper writes whatever the log level."""
    import pycolmap

    cfg = pycolmap.BundleAdjustmentConfig()
    for iid in sorted(rec.reg_image_ids()):
        cfg.add_image(iid)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(opts, cfg, rec).solve()


def bundle_adjust(model: SparseModel, track_xy: np.ndarray, fixed_intrinsics: bool,
                  max_reproj_error: float, keep: np.ndarray | None = None, iterations: int = 50,
                  export_dir: str | Path | None = None, frames: list[np.ndarray] | None = None,
                  function_tolerance: float = 0.0, refine_principal_point: bool = False) -> SparseModel:
    """Bundle adjustment of ``model`` with its observations replaced by ``track_xy`` (our convention,
    aligned with ``model.track_xy``; only those where ``keep``): poses, points and (unless
    ``fixed_intrinsics``) the focal length and distortion are refined, single-threaded (deterministic).
    Observations reprojecting beyond ``max_reproj_error`` px afterwards are removed, points left with
    fewer than 2 observations too, and the rest adjusted once more; points whose mean error then
    exceeds ``max_reproj_error`` are removed. Returns the adjusted model (same
    frames; points renumbered); with ``export_dir`` its cameras.bin, images.bin and points3D.bin
    replace those there (point colours from ``frames``, indexed by clip frame index, when given)."""
    import pycolmap

    _set_colmap_logging()
    keep = np.ones(len(track_xy), bool) if keep is None else np.asarray(keep, bool)
    rec = _from_numpy(model, track_xy, keep)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    opts.refine_focal_length = not fixed_intrinsics
    opts.refine_extra_params = not fixed_intrinsics
    opts.refine_principal_point = bool(refine_principal_point) and not fixed_intrinsics
    opts.ceres.solver_options.num_threads = 1
    opts.ceres.solver_options.max_num_iterations = int(iterations)  # COLMAP's global BA: 50
    # COLMAP's 0 runs every iteration; a positive value stops once the cost changes by less than it
    # (relative), Ceres's own criterion
    opts.ceres.solver_options.function_tolerance = float(function_tolerance)
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    id_to_frame = {int(f) + 1: int(f) for f in model.frame_ids}
    _adjust(rec, opts)
    # drop the observations the adjusted model does not explain (COLMAP's filter), adjust again
    mid = _to_numpy(rec, id_to_frame, model.width, model.height, num_models=model.num_models)
    keep = reprojection_residuals(mid) <= max_reproj_error
    log.debug("bundle adjustment: %d of %d observations beyond %.2f px removed", int((~keep).sum()), len(keep),
              max_reproj_error)
    rec = _from_numpy(mid, mid.track_xy, keep)
    _adjust(rec, opts)
    rec.update_point_3d_errors()
    # a point the second adjustment left unexplained (its mean error beyond the filter, or one that
    # diverged: errors of 1e38 px were seen) is no surface point: it gets no labels
    bad = [pid for pid, p in rec.points3D.items() if not np.isfinite(p.error) or p.error > max_reproj_error]
    for pid in bad:
        rec.delete_point3D(pid)
    log.debug("bundle adjustment: %d points beyond %.2f px after the second pass removed", len(bad), max_reproj_error)
    if export_dir is not None:
        if frames is not None:
            _colour_points(rec, {iid: frames[f] for iid, f in id_to_frame.items()})
        rec.write(str(export_dir))
    out = _to_numpy(rec, id_to_frame, model.width, model.height, num_models=model.num_models)
    out.init_focal_factor = model.init_focal_factor
    out.mapping_attempts = model.mapping_attempts
    return out


def _to_numpy(rec, id_to_frame: dict[int, int], width: int, height: int, num_models: int) -> SparseModel:
    cam = next(iter(rec.cameras.values()))
    K = np.asarray(cam.calibration_matrix(), np.float64).copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    params = np.asarray(cam.params, np.float64).copy()
    dist = params[list(cam.extra_params_idxs())] if len(cam.extra_params_idxs()) else np.zeros(0)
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


def scale_camera_params(model: str, params: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """COLMAP's parameter vector of a camera after resizing its images by ``(sx, sy)``: focal lengths
    scaled, the principal point (COLMAP's, at +0.5) scaled as ``c * s`` (which is
    ``(c' + 0.5) * s - 0.5`` in our convention, then +0.5), distortion of normalised coordinates kept."""
    import pycolmap

    cam = pycolmap.Camera.create_from_model_name(1, model, 1.0, 1, 1)
    out = np.asarray(params, np.float64).copy()
    fi, pi = list(cam.focal_length_idxs()), list(cam.principal_point_idxs())
    if len(fi) == 1:
        if not np.isclose(sx, sy, rtol=1e-2):
            raise InputError(f"camera model {model} has one focal length; resize keeping the aspect ratio")
        out[fi[0]] *= float(np.sqrt(sx * sy))  # the two differ by the rounding of the size only
    else:
        out[fi[0]] *= sx
        out[fi[1]] *= sy
    out[pi[0]] *= sx
    out[pi[1]] *= sy
    return out


def _off_origin(points: np.ndarray) -> np.ndarray:
    """A shift that moves ``points``' centroid off the origin along the normal of their best-fit plane."""
    q = points - points.mean(axis=0)
    normal = np.linalg.svd(q, full_matrices=False)[2][-1]
    radius = float(np.sqrt(np.mean(np.sum(q**2, axis=1))))
    return -points.mean(axis=0) + (radius if radius > 0 else 1.0) * normal


def estimate_sim3(src_points: np.ndarray, dst_points: np.ndarray) -> tuple[float, np.ndarray, np.ndarray] | None:
    """The similarity ``(s, R, t)`` minimising ``sum |dst - (s R src + t)|^2`` over (N,3) point sets, N >= 3:
    Umeyama's least squares, as COLMAP computes it (``pycolmap.estimate_sim3d``). None where it is not
    determined: either set lies on a line (or is one point)."""
    import pycolmap

    src = np.asarray(src_points, np.float64)
    dst = np.asarray(dst_points, np.float64)
    if src.ndim != 2 or src.shape[1:] != (3,) or src.shape != dst.shape or len(src) < 3:
        raise InputError(f"a similarity needs two matching (N,3) point sets with N >= 3, got {src.shape} and "
                         f"{dst.shape}")
    # COLMAP checks the rank of the raw coordinates, so it refuses a plane through the origin, which
    # determines a similarity as well as any plane. Umeyama centres both sets first: moving each off the
    # origin changes nothing else, and the translation is corrected for the moves below.
    a, b = _off_origin(src), _off_origin(dst)
    sim = pycolmap.estimate_sim3d(src + a, dst + b)
    if sim is None:
        return None
    s = float(sim.scale)
    R = np.asarray(sim.rotation.matrix(), np.float64)
    # dst + b = s R (src + a) + t'  =>  dst = s R src + (t' + s R a - b)
    t = np.asarray(sim.translation, np.float64) + s * R @ a - b
    return s, R, t
