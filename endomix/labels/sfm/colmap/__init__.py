"""Every pycolmap call of the toolkit: database, two-view geometry, incremental mapping, export, similarity.

COLMAP puts pixel centres at +0.5; our convention (docs/conventions.md) puts them at integer
coordinates. This package adds 0.5 to keypoints written to the database and subtracts it from
everything read back (observations, principal point), and nowhere else in the toolkit does that.
What comes out is a plain-numpy :class:`SparseModel`: poses as cam_from_world 4x4, K in our
convention plus the distortion parameters of the camera model. :func:`project`, :func:`unproject`
and :func:`distort_normalized` run any COLMAP camera model through ``pycolmap.Camera`` (the
labelling projects with them), so COLMAP's distortion maths exists only in COLMAP.

Modules, by job (each imports only those before it; pycolmap is imported inside the functions):
``camera`` (:class:`CameraSpec`, ``--camera``, COLMAP's parameter vector, projection),
``model`` (:class:`SparseModel`, to and from ``pycolmap.Reconstruction``, reading models),
``mapping`` (database, verification, the mappers: :func:`reconstruct`),
``adjust`` (:func:`bundle_adjust`), ``sim3`` (:func:`estimate_sim3`).
Callers import from this package; the names below are those they use.
"""

from endomix.labels.sfm.colmap.adjust import bundle_adjust
from endomix.labels.sfm.colmap.camera import (
    DIST_PARAMS,
    CameraSpec,
    colmap_params,
    distort_normalized,
    parse_camera,
    project,
    scale_camera_params,
    unproject,
)
from endomix.labels.sfm.colmap.mapping import (
    global_mapper_options,
    mapper_options,
    mapping_focal_factors,
    reconstruct,
)
from endomix.labels.sfm.colmap.model import (
    IMPORT_CAMERA_MODELS,
    ColmapImport,
    SparseModel,
    _from_numpy,
    load_model,
    read_colmap_model,
    reprojection_residuals,
)
from endomix.labels.sfm.colmap.sim3 import estimate_sim3

__all__ = [
    "DIST_PARAMS", "IMPORT_CAMERA_MODELS", "CameraSpec", "ColmapImport", "SparseModel", "_from_numpy",
    "bundle_adjust", "colmap_params", "distort_normalized", "estimate_sim3", "global_mapper_options",
    "load_model", "mapper_options", "mapping_focal_factors", "parse_camera", "project", "read_colmap_model",
    "reconstruct", "reprojection_residuals", "scale_camera_params", "unproject",
]
