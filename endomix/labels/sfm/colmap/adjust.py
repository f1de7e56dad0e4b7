"""Bundle adjustment of a :class:`SparseModel` with new observations (track refinement and
completion), COLMAP's filter of unexplained observations and points in between (:func:`bundle_adjust`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from endomix.labels.sfm.colmap.model import (
    SparseModel,
    _colour_points,
    _from_numpy,
    _read_adjusted,
    _set_colmap_logging,
    reprojection_residuals,
)

log = logging.getLogger(__name__)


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
    _adjust(rec, opts)
    # drop the observations the adjusted model does not explain (COLMAP's filter), adjust again
    mid = _read_adjusted(rec, model, track_xy, keep)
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
    out = _read_adjusted(rec, mid, mid.track_xy, keep)
    if export_dir is not None:
        if frames is not None:
            _colour_points(rec, out, {int(f): frames[int(f)] for f in model.frame_ids})
        rec.write(str(export_dir))
    out.init_focal_factor = model.init_focal_factor
    out.mapping_attempts = model.mapping_attempts
    return out
