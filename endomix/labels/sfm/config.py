"""The frozen configuration of `endomix build-sfm` (recipe table ``[build_sfm]`` and its sub-tables).

:class:`SfmConfig` holds what runs (domain, seed, device, the FOV mask and the stage switches) and one
typed sub-config per stage, each handed only to its own module:

- ``matching`` (:class:`~endomix.features.config.MatchingConfig`, with ``sift``, ``lightglue`` and
  ``loftr``): the seed matcher, ``endomix.features``;
- ``pairs`` (:class:`PairsConfig`): the SfM pair graph, ``pairs.py``;
- ``mapping`` (:class:`MappingConfig`): verification and COLMAP's mapper, ``colmap/mapping.py``;
- ``refine`` / ``complete`` (:class:`RefineConfig`, :class:`CompleteConfig`): ``refine.py``, ``complete.py``;
- ``labels`` (:class:`LabelConfig`, with ``occlusion``): ``labels.py``;
- ``intrinsics`` (:class:`IntrinsicsConfig`, with ``shared_camera`` and ``focal_check``):
  ``intrinsics.py``, ``shared_camera.py``.

In a recipe each is a table: ``[build_sfm.refine]``, ``[build_sfm.matching.sift]`` (or dotted keys,
``sift.contrast = 0.005`` under ``[build_sfm.matching]``). The flat keys of the config before it was
nested (``refine_max_shift_px``) are refused with their new place (:data:`FLAT_KEYS`); the same table
gives :func:`flat_dict`, the old flat view that the seed-cache and calibration keys are computed from
(so caches of older builds stay valid), and :func:`nest_flat`, which reads an old flat record. Defaults
are documented in docs/sfm.md; the CLI flags override the recipe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from endomix.errors import InputError
from endomix.features.config import (  # noqa: F401 - re-exported: the matcher names are part of this config
    HYBRID_MATCHERS,
    LIGHTGLUE_MATCHERS,
    MATCHERS,
    LightGlueConfig,
    LoftrConfig,
    MatchingConfig,
    SiftConfig,
    check_matching,
    check_range,
)

CAMERA_MODELS = ("SIMPLE_RADIAL", "PINHOLE", "OPENCV")


@dataclass(frozen=True)
class PairsConfig:
    """The SfM pair graph (gaps in clip frame indices; ``pairs.sfm_pairs``)."""

    window: int = 3                       # SfM pairs: every pair with gap <= window ...
    long_gaps: tuple[int, ...] = (5, 10, 15, 20)  # ... plus these gaps (those <= labels.max_gap)
    long_gap_step: int = 1                # ... from every k-th frame (keyframes); 3 loses long-gap labels (docs/sfm.md)


@dataclass(frozen=True)
class MappingConfig:
    """Two-view verification and COLMAP's mapper (``colmap.reconstruct``); COLMAP's option names."""

    # incremental (COLMAP's mapper) or global (GLOMAP: rotation averaging, global positioning, one
    # bundle adjustment); docs/sfm.md "Speed" compares them
    mapper: Literal["incremental", "global"] = "incremental"
    init_focal_factor: float = 1.2        # initial f = factor * max(W, H) (COLMAP's default)
    verify_max_error_px: float = 3.0      # two-view geometric verification RANSAC threshold
    verify_min_inliers: int = 15
    verify_threads: int = 2               # pairs verified in this many threads (same result as 1)
    # fundamental: a self-calibrated camera's pairs are verified by F (and H), as COLMAP 3 did;
    # shared_focal: pycolmap 4's relative pose with one shared unknown focal (6-point solver),
    # about 5x the CPU for the same registered frames and label accuracy (docs/sfm.md "Speed")
    verify_model: Literal["fundamental", "shared_focal"] = "fundamental"
    min_num_matches: int = 15
    init_min_tri_angle: float = 4.0       # COLMAP default 16: forward motion has small baselines
    init_max_forward_motion: float = 0.999  # default 0.95 rejects the forward-moving initial pairs
    init_min_num_inliers: int = 50        # default 100
    abs_pose_min_num_inliers: int = 15    # default 30
    tri_min_angle: float = 0.5            # default 1.5
    filter_min_tri_angle: float = 0.5     # default 1.5
    filter_max_reproj_error: float = 4.0
    # incremental mapper: global BA when the model has grown by these ratios (COLMAP: 1.1, 1.1, 5);
    # each new frame's local BA keeps the model accurate in between (docs/sfm.md "Speed")
    ba_global_frames_ratio: float = 3.0
    ba_global_points_ratio: float = 3.0
    # refinement and completion bundle-adjust the whole model again, so the mapper's local BAs stop
    # after one round (COLMAP: 2), its global BAs prune redundant points (COLMAP's option), stop
    # once the cost changes by less than 1e-5 (COLMAP: 0, every iteration) and run at most two
    # refinement rounds (COLMAP: 5): the mapper about 2x faster, the labels as accurate (docs/sfm.md
    # "The mapper's global tolerance and the labelling's neighbours"). With one global round and a
    # local tolerance of 1e-4 as well, a self-calibration started 6x too long stayed there
    # (tests/test_focal_check.py, 160 px): those stay COLMAP's (docs/sfm.md, "Fewer alignments and
    # lighter mapping")
    ba_global_max_refinements: int = 2
    ba_local_max_refinements: int = 1
    ba_local_function_tolerance: float = 0.0
    ba_global_function_tolerance: float = 1e-5
    ba_global_ignore_redundant_points: bool = True
    # Retry: when the largest model registers fewer than ceil(ratio * frames), map again from each
    # of these initial focal factors (same database and seed) and keep the model with the most
    # frames. A focal guess far above an endoscope's wide-angle focal can make the mapper diverge
    # (docs/sfm.md, "Retries"); () turns retries off.
    retry_min_registered_ratio: float = 0.9
    retry_focal_factors: tuple[float, ...] = (0.6, 0.35)
    # a model is kept when it registers at least max(min_registered, ceil(min_registered_ratio * frames))
    min_registered: int = 3
    min_registered_ratio: float = 0.5

    def need(self, n_frames: int) -> int:
        """Registered frames a model of an ``n_frames`` clip needs to be kept."""
        return max(self.min_registered, int(math.ceil(self.min_registered_ratio * n_frames)))


@dataclass(frozen=True)
class RefineConfig:
    """Track refinement after mapping (refine.py; docs/sfm.md "Long gaps"): every observation of a
    track aligned (affine ECC) to the track's middle observation, then bundle adjustment again.
    Track completion uses the same patch and bundle adjustment."""

    patch_px: int = 17                    # odd side of the reference patch at 384 px (scaled to the clip, >= 11)
    max_shift_px: float = 3.0             # an alignment moving an observation further is not trusted
    min_ncc: float = 0.8                  # ... nor one ending below this correlation
    ba_max_error_px: float = 1.0          # observations reprojecting beyond this after the BA are removed
    # the refinement and completion BAs stop once the cost changes by less than this (relative; COLMAP's
    # 0 runs all 50 iterations): 1e-5 halves them for 0.01% of focal (docs/sfm.md, "Batched alignment")
    ba_function_tolerance: float = 1e-5
    # the alignments (refinement's and completion's) stop once their correlation changes by less than
    # this between iterations (OpenCV's criterion; its usual 1e-4 lets oscillating ones run to 50
    # iterations): 1e-3 cut refinement by a fifth and completion by a third, with labels as accurate and
    # 2% more at gaps 11-20 (docs/sfm.md, "The aligner's arithmetic and its stopping rule")
    ecc_eps: float = 1e-3


@dataclass(frozen=True)
class CompleteConfig:
    """Track completion after refinement (complete.py; docs/sfm.md "Track completion"): each point's
    reference patch aligned into the frames within ``window`` of its track where it projects, usable,
    but was not detected; found ones become observations, then bundle adjustment again."""

    window: int = 20                      # = labels.max_gap: a label pairs frames up to max_gap apart
    # search only clip frames whose index is a multiple of this: a label needs its point observed
    # within labels.visibility_window (10) of both frames, and the z-buffer takes points observed
    # within +-3, so every other frame keeps both dense at half the alignments and a smaller BA
    # (simulated colon: 1,596 -> 1,544 labels/pair at gaps 11-20, as accurate; docs/sfm.md,
    # "Fewer alignments and lighter mapping")
    frame_step: int = 2
    max_shift_px: float = 3.0             # from the projection: farther is not the same point
    min_ncc: float = 0.85                 # stricter than refinement's 0.8: nothing was detected there


@dataclass(frozen=True)
class OcclusionConfig:
    """The sparse z-buffer of a frame (``labels.occluded``)."""

    window: int = 3                       # z-buffer of frame t: points observed within t +- this
    radius_px: float = 4.0                # at 384 px, scaled with the clip's larger side (labels.occlusion_radius)
    margin: float = 0.05                  # occluded if >= min_count points are 5% nearer, within radius
    # 1 since track completion: the z-buffer is dense and its points photometrically found (2 before)
    min_count: int = 1


@dataclass(frozen=True)
class LabelConfig:
    """Which pairs get labels and the checks every label passes (labels.py)."""

    max_gap: int = 20                     # labels cover every registered pair up to this gap
    # a point is visible in frame s if observed within s +- this; 10 (not 3) roughly doubles the labels
    # at gaps 10-20 at the same per-gap accuracy once affine_check_px is 1.5 (docs/sfm.md, "Density")
    visibility_window: int = 10
    require_target_visibility: bool = True  # ... and observed within t +- visibility_window
    ransac_px: float = 1.0
    ransac_confidence: float = 0.9999
    # local-motion check: a label whose x_t is more than affine_check_px from the affine map fitted
    # to its affine_check_k nearest labels (by x_s, itself left out) is dropped (0 = off). It catches
    # points with a wrong depth, which move along the epipolar line and so pass the F-matrix RANSAC.
    affine_check_k: int = 10
    affine_check_px: float = 0.75         # 1.5 before track completion (docs/sfm.md "Track completion")
    min_corr_per_pair: int = 50
    max_corr_per_pair: int = 0            # 0 = keep all
    threads: int = 2                      # pairs labelled, tracks refined in this many threads (same bytes as 1)
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)


@dataclass(frozen=True)
class SharedCameraConfig:
    """One camera per source video (docs/sfm.md, "Shared camera"): self-calibrate up to ``candidates``
    clips of each video (0 = all), take the median intrinsics of the best ``clips`` and map every clip
    of the video with them held fixed."""

    enabled: bool = True
    clips: int = 3
    candidates: int = 8


@dataclass(frozen=True)
class FocalCheckConfig:
    """Focal check (docs/sfm.md, "Focal check"): a clip mapped with its own camera (not a video's shared
    one) is mapped again with SIMPLE_PINHOLE self-calibration from each of these initial focal factors
    (x max(W, H)); when their focals spread by more than ``max_spread`` the clip does not determine its
    focal, and `endomix audit` flags it (as it flags a focal more than ``max_spread`` from theirs when
    they agree). A clip longer than ``max_frames`` is checked on every k-th frame (the smallest k whose
    steps are all SfM pairs, so the subset stays connected): a simulated 150-frame clip on its 15
    frames at gap 10 cost 0.6 s, where every frame cost 62 s, for the same focal within 0.9%. 0: every
    frame. () turns the check off."""

    factors: tuple[float, ...] = (1.2, 0.6, 0.35)
    max_spread: float = 0.1
    max_frames: int = 20


@dataclass(frozen=True)
class IntrinsicsConfig:
    """The camera and whether to trust it (intrinsics.py, shared_camera.py)."""

    camera: str = "SIMPLE_RADIAL"         # a COLMAP model name, a K.txt, or a camera.json (K + distortion)
    # intrinsics you can trust (docs/sfm.md, "Intrinsics"): a self-calibrated camera whose focal
    # leaves this field of view (degrees, across the FOV mask's width), or whose aspect, principal
    # point or distortion leave these limits, is re-mapped ("remap") or kept and flagged ("flag")
    fov_deg: tuple[float, float] = (60.0, 170.0)
    policy: Literal["remap", "flag"] = "remap"
    max_aspect_dev: float = 0.1           # |fy / fx - 1|
    max_principal_offset: float = 0.1     # share of the image size from its centre
    max_distortion: float = 0.5           # the FOV rim moved by this share of its radius ...
    max_pincushion: float = 0.1           # ... or outwards by this share (endoscopes are barrel)
    # a last bundle adjustment of a self-calibrated camera with its principal point free (after track
    # completion; kept only if it passes max_principal_offset). Off by default: measured on two clips
    # only (docs/sfm.md, "Focal check": the sinus sample's reference principal point is 87/68 px
    # off-centre, and holding it at the centre costs its focal 9.5%)
    refine_principal_point: bool = False
    shared_camera: SharedCameraConfig = field(default_factory=SharedCameraConfig)
    focal_check: FocalCheckConfig = field(default_factory=FocalCheckConfig)


@dataclass(frozen=True)
class SfmConfig:
    """Everything that decides the labels of one clip (and so the dataset's bytes)."""

    # "sfm config: 'refine_max_shift_px' moved to [build_sfm.refine] max_shift_px" (endomix.config.from_dict)
    config_name: ClassVar[str] = "sfm"
    domain: str = "endoscopy"
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"  # learned seed matching and the track alignment
    mask: str | None = None               # a known FOV mask (image) used for every clip
    mask_erode_px: int = 4                # FOV border eroded before detecting and labelling
    export_colmap: bool = True            # also write DATASET/colmap/<clip_id>/*.bin
    refine_tracks: bool = True            # the [refine] stage (--refine-tracks)
    complete_tracks: bool = True          # the [complete] stage (--complete-tracks)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    pairs: PairsConfig = field(default_factory=PairsConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    complete: CompleteConfig = field(default_factory=CompleteConfig)
    labels: LabelConfig = field(default_factory=LabelConfig)
    intrinsics: IntrinsicsConfig = field(default_factory=IntrinsicsConfig)

    @classmethod
    def moved_key(cls, key: str) -> str | None:
        """The dotted place of a flat key of the config before it was nested (``None``: not one)."""
        return FLAT_KEYS.get(key)

    def validate(self) -> None:
        """Reject values that cannot work, with what to do (keys named as a recipe spells them)."""
        check_matching(self.matching, "matching.")
        p, m, r, c, lab, i = self.pairs, self.mapping, self.refine, self.complete, self.labels, self.intrinsics
        if m.verify_threads < 1 or lab.threads < 1:
            raise InputError(f"mapping.verify_threads and labels.threads must be >= 1, got {m.verify_threads}, "
                             f"{lab.threads}")
        if m.verify_model not in ("fundamental", "shared_focal"):
            raise InputError(f"mapping.verify_model must be fundamental or shared_focal, got {m.verify_model!r}")
        if lab.max_gap < 1:
            raise InputError(f"labels.max_gap must be >= 1, got {lab.max_gap}")
        if m.mapper not in ("incremental", "global"):
            raise InputError(f"mapping.mapper must be incremental or global, got {m.mapper!r}")
        if m.ba_global_frames_ratio <= 1 or m.ba_global_points_ratio <= 1 or m.ba_global_max_refinements < 1 \
                or m.ba_local_max_refinements < 1:
            raise InputError("mapping.ba_global_frames_ratio and mapping.ba_global_points_ratio must be > 1, "
                             "mapping.ba_global_max_refinements and mapping.ba_local_max_refinements >= 1")
        if not (0 <= m.ba_local_function_tolerance < 1 and 0 <= m.ba_global_function_tolerance < 1):
            raise InputError("mapping.ba_local_function_tolerance and mapping.ba_global_function_tolerance must be "
                             "in [0, 1) (0: run every iteration)")
        if p.long_gap_step < 1:
            raise InputError(f"pairs.long_gap_step must be >= 1 (1 = long gaps from every frame), got "
                             f"{p.long_gap_step}")
        if p.window < 1:
            raise InputError(f"pairs.window must be >= 1, got {p.window}")
        if not 0 < lab.ransac_px <= 1.0:
            raise InputError(f"labels.ransac_px must be in (0, 1] (a strict check), got {lab.ransac_px}")
        if lab.affine_check_k != 0 and lab.affine_check_k < 3:
            raise InputError(f"labels.affine_check_k must be 0 (off) or >= 3 (an affine map needs 3 points), "
                             f"got {lab.affine_check_k}")
        if lab.affine_check_px <= 0:
            raise InputError(f"labels.affine_check_px must be > 0, got {lab.affine_check_px}")
        if not 0 <= m.min_registered_ratio <= 1:
            raise InputError(f"mapping.min_registered_ratio must be in [0, 1], got {m.min_registered_ratio}")
        if not 0 <= m.retry_min_registered_ratio <= 1:
            raise InputError(f"mapping.retry_min_registered_ratio must be in [0, 1], got "
                             f"{m.retry_min_registered_ratio}")
        if len(m.retry_focal_factors) > 4 or any(f <= 0 for f in m.retry_focal_factors):
            raise InputError(f"mapping.retry_focal_factors must be at most 4 values > 0, got "
                             f"{m.retry_focal_factors}")
        fc = i.focal_check
        if len(fc.factors) > 4 or any(f <= 0 for f in fc.factors):
            raise InputError(f"intrinsics.focal_check.factors must be at most 4 values > 0, got {fc.factors}")
        if not 0 < fc.max_spread < 1:
            raise InputError(f"intrinsics.focal_check.max_spread must be in (0, 1), got {fc.max_spread}")
        if fc.max_frames < 0 or 0 < fc.max_frames < 10:
            raise InputError(f"intrinsics.focal_check.max_frames must be 0 (every frame) or >= 10, got "
                             f"{fc.max_frames}")
        if m.init_focal_factor <= 0:
            raise InputError(f"mapping.init_focal_factor must be > 0, got {m.init_focal_factor}")
        if r.patch_px < 5 or r.patch_px % 2 == 0:
            raise InputError(f"refine.patch_px must be odd and >= 5 (the patch side at 384 px), got {r.patch_px}")
        if not 0 <= r.ba_function_tolerance < 1:
            raise InputError(f"refine.ba_function_tolerance must be in [0, 1), got {r.ba_function_tolerance}")
        if not 0 < r.ecc_eps < 1:
            raise InputError(f"refine.ecc_eps must be in (0, 1) (OpenCV's usual 1e-4, the default 1e-3), "
                             f"got {r.ecc_eps}")
        if r.max_shift_px <= 0 or r.ba_max_error_px <= 0 or not -1 <= r.min_ncc <= 1:
            raise InputError("refine.max_shift_px and refine.ba_max_error_px must be > 0, refine.min_ncc in [-1, 1]")
        if c.window < 1 or c.max_shift_px <= 0 or not -1 <= c.min_ncc <= 1:
            raise InputError("complete.window must be >= 1, complete.max_shift_px > 0, complete.min_ncc in [-1, 1]")
        if not 1 <= c.frame_step <= max(1, lab.visibility_window):
            raise InputError(f"complete.frame_step must be in [1, labels.visibility_window = {lab.visibility_window}] "
                             f"(farther apart, completed points are not visible in the frames between), got "
                             f"{c.frame_step}")
        if m.min_registered < 2:
            raise InputError(f"mapping.min_registered must be >= 2, got {m.min_registered}")
        from endomix.labels.sfm.fov_range import parse_fov_range

        parse_fov_range(i.fov_deg)
        if i.policy not in ("remap", "flag"):
            raise InputError(f"intrinsics.policy must be remap or flag, got {i.policy!r}")
        if min(i.max_aspect_dev, i.max_principal_offset, i.max_distortion, i.max_pincushion) <= 0:
            raise InputError("intrinsics.max_aspect_dev, max_principal_offset, max_distortion and max_pincushion "
                             "must be > 0")
        sc = i.shared_camera
        if sc.clips < 1 or sc.candidates < 0:
            raise InputError(f"intrinsics.shared_camera.clips must be >= 1 and candidates >= 0 (0 = all), got "
                             f"{sc.clips}, {sc.candidates}")
        for name, lo, hi, lo_incl in _RANGES:
            check_range(self, name, lo, hi, lo_incl)
        if i.camera not in CAMERA_MODELS and not i.camera.endswith((".txt", ".npy", ".json")):
            raise InputError(f"--camera must be one of {', '.join(CAMERA_MODELS)}, a K.txt file of fixed "
                             f"intrinsics or a camera.json (K and distortion), got {i.camera!r}")


# (dotted field, low, high, low inclusive): the remaining numeric fields, so a recipe cannot turn a
# check off or a build into "no pairs" with a value out of range (floats are finite already: config.py).
_RANGES = (
    ("mask_erode_px", 0, None, True), ("mapping.verify_max_error_px", 0, None, False),
    ("mapping.verify_min_inliers", 1, None, True), ("mapping.min_num_matches", 1, None, True),
    ("mapping.init_min_tri_angle", 0, 180, True), ("mapping.init_max_forward_motion", 0, 1, False),
    ("mapping.init_min_num_inliers", 1, None, True), ("mapping.abs_pose_min_num_inliers", 1, None, True),
    ("mapping.tri_min_angle", 0, 180, True), ("mapping.filter_min_tri_angle", 0, 180, True),
    ("mapping.filter_max_reproj_error", 0, None, False), ("labels.visibility_window", 0, None, True),
    ("labels.occlusion.window", 0, None, True), ("labels.occlusion.radius_px", 0, None, True),
    ("labels.occlusion.margin", 0, None, True), ("labels.occlusion.min_count", 1, None, True),
    ("labels.ransac_confidence", 0, 1, False), ("labels.min_corr_per_pair", 1, None, True),
    ("labels.max_corr_per_pair", 0, None, True),
)

# Old flat key -> its dotted place in the nested config. The flat config had 93 fields: these, and the
# ones that kept their place at the top (TOP_KEYS: domain, seed, device, mask, mask_erode_px, export_colmap,
# refine_tracks, complete_tracks).
_TABLES: dict[str, tuple[str, ...] | dict[str, str]] = {
    "matching": {"matcher": "matcher", "weights": "weights", "cell_px": "cell_px",
                 "hybrid_min_sift_matches": "hybrid_min_sift_matches", "hybrid_all_pairs": "hybrid_all_pairs",
                 "auto_cpu_matcher": "auto_cpu_matcher", "auto_cpu_max_keypoints": "auto_cpu_max_keypoints"},
    "matching.sift": ("contrast", "max_keypoints", "ratio", "mutual", "matching", "threads"),
    "matching.lightglue": ("max_keypoints", "detection_threshold", "filter_threshold", "depth_confidence",
                           "width_confidence", "max_side", "batch"),
    "matching.loftr": ("allow_random", "download", "batch", "both_directions", "min_conf", "max_side"),
    "pairs": {"window": "window", "long_gaps": "long_gaps", "long_gap_step": "long_gap_step"},
    "mapping": {k: k for k in ("mapper", "init_focal_factor", "verify_max_error_px", "verify_min_inliers",
                               "verify_threads", "verify_model", "min_num_matches", "init_min_tri_angle",
                               "init_max_forward_motion", "init_min_num_inliers", "abs_pose_min_num_inliers",
                               "tri_min_angle", "filter_min_tri_angle", "filter_max_reproj_error",
                               "ba_global_frames_ratio", "ba_global_points_ratio", "ba_global_max_refinements",
                               "retry_min_registered_ratio", "retry_focal_factors", "min_registered",
                               "min_registered_ratio")},
    "refine": ("patch_px", "max_shift_px", "min_ncc", "ba_max_error_px", "ba_function_tolerance"),
    "complete": ("window", "max_shift_px", "min_ncc"),
    "labels": {"max_gap": "max_gap", "visibility_window": "visibility_window",
               "require_target_visibility": "require_target_visibility", "ransac_px": "ransac_px",
               "ransac_confidence": "ransac_confidence", "affine_check_k": "affine_check_k",
               "affine_check_px": "affine_check_px", "min_corr_per_pair": "min_corr_per_pair",
               "max_corr_per_pair": "max_corr_per_pair", "label_threads": "threads"},
    "labels.occlusion": ("window", "radius_px", "margin", "min_count"),
    "intrinsics": {"camera": "camera", "fov_deg": "fov_deg", "intrinsics_policy": "policy",
                   "max_aspect_dev": "max_aspect_dev", "max_principal_offset": "max_principal_offset",
                   "max_distortion": "max_distortion", "max_pincushion": "max_pincushion",
                   "refine_principal_point": "refine_principal_point"},
    "intrinsics.shared_camera": {"shared_camera": "enabled", "shared_camera_clips": "clips",
                                 "shared_camera_candidates": "candidates"},
    "intrinsics.focal_check": ("factors", "max_spread"),
}


def _flat_keys() -> dict[str, str]:
    out: dict[str, str] = {}
    for table, names in _TABLES.items():
        # a tuple: the old key was the table's last name as a prefix (``occlusion_window``)
        pairs = names.items() if isinstance(names, dict) else ((f"{table.rsplit('.', 1)[-1]}_{n}", n)
                                                               for n in names)
        for old, new in pairs:
            out[old] = f"{table}.{new}"
    return out


FLAT_KEYS: dict[str, str] = _flat_keys()
TOP_KEYS = ("domain", "seed", "device", "mask", "mask_erode_px", "export_colmap", "refine_tracks",
            "complete_tracks")
# Fields added after the nesting (issue 17), each with the value that reproduces the behaviour before
# it existed: the flat view holds one under its dotted name only where it differs, so the keys of
# configs that behave as before stay the same.
NEW_FIELDS: dict[str, Any] = {
    "complete.frame_step": 1, "mapping.ba_local_max_refinements": 2, "mapping.ba_local_function_tolerance": 0.0,
    "mapping.ba_global_function_tolerance": 0.0, "mapping.ba_global_ignore_redundant_points": False,
    "matching.probe": False, "matching.probe_min_sift_density": 45.0, "intrinsics.focal_check.max_frames": 0,
    "refine.ecc_eps": 1e-4,
}


def _get(d: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        d = d[part]
    return d


def flat_dict(cfg: SfmConfig) -> dict[str, Any]:
    """The config as the flat dict of before the nesting (``endomix.config.to_dict`` of the old
    SfmConfig): the seed-cache and calibration keys hash it, so the same settings keep their keys."""
    from endomix.config import to_dict

    nested = to_dict(cfg)
    added = {k: _get(nested, k) for k, before in NEW_FIELDS.items() if _get(nested, k) != before}
    return {**{k: nested[k] for k in TOP_KEYS}, **{old: _get(nested, new) for old, new in FLAT_KEYS.items()},
            **added}


def is_flat(d: Any) -> bool:
    """A config dict in the flat layout of before the nesting (an older build's record)."""
    return isinstance(d, dict) and any(k in FLAT_KEYS for k in d)


def nest_flat(d: dict[str, Any]) -> dict[str, Any]:
    """An old flat config dict in the nested layout (keys it does not know are kept at the top)."""
    out: dict[str, Any] = {}
    # a field added since is absent from an older record (and from the flat view where it behaves as
    # before): it had the value that reproduces that behaviour
    for k, v in {**NEW_FIELDS, **d}.items():
        target, parts = out, FLAT_KEYS.get(k, k).split(".")
        for part in parts[:-1]:
            target = target.setdefault(part, {})
        target[parts[-1]] = v
    return out
