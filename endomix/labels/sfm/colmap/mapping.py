"""Mapping: the keypoint graph written to a COLMAP database, two-view verification, COLMAP's
incremental mapper or GLOMAP (seeded, single-threaded) with the focal retries, the largest model kept
(:func:`reconstruct`).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np

from endomix.errors import InputError
from endomix.features.keypoints import KeypointGraph
from endomix.labels.sfm.colmap.camera import CameraSpec, _camera
from endomix.labels.sfm.colmap.model import SparseModel, _colour_points, _set_colmap_logging, _to_numpy
from endomix.labels.sfm.config import MappingConfig

log = logging.getLogger(__name__)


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
    o.ba_local_max_refinements = cfg.ba_local_max_refinements
    o.ba_local_function_tolerance = cfg.ba_local_function_tolerance
    o.ba_global_function_tolerance = cfg.ba_global_function_tolerance
    m.ba_global_ignore_redundant_points3D = cfg.ba_global_ignore_redundant_points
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
                _colour_points(rec, model, {int(frame_ids[i]): frames[i] for i in range(len(image_ids))})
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
