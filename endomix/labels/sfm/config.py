"""The frozen configuration of `endomix build-sfm` (recipe table ``[build_sfm]``).

Defaults are documented in docs/sfm.md; every field can be set in a TOML recipe and the CLI flags
override the recipe.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from endomix.errors import InputError

CAMERA_MODELS = ("SIMPLE_RADIAL", "PINHOLE", "OPENCV")
MATCHERS = ("auto", "sift", "disk-lightglue", "aliked-lightglue", "sift+disk-lightglue", "sift+aliked-lightglue",
            "loftr", "endomatcher")
LIGHTGLUE_MATCHERS = ("disk-lightglue", "aliked-lightglue")
HYBRID_MATCHERS = ("sift+disk-lightglue", "sift+aliked-lightglue")


@dataclass(frozen=True)
class SfmConfig:
    """Everything that decides the labels of one clip (and so the dataset's bytes)."""

    # what to run
    # auto: decided per device by ``matchers.choose_matcher`` (docs/sfm.md, "Choosing the seed")
    matcher: Literal["auto", "sift", "disk-lightglue", "aliked-lightglue", "sift+disk-lightglue",
                     "sift+aliked-lightglue", "loftr", "endomatcher"] = "auto"
    weights: str | None = None            # a weights file or folder (endomix.weights), or an EndoMatcher checkpoint
    camera: str = "SIMPLE_RADIAL"         # a COLMAP model name, a K.txt, or a camera.json (K + distortion)
    domain: str = "endoscopy"
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    # pair graph (gaps in clip frame indices)
    max_gap: int = 20                     # labels cover every registered pair up to this gap
    window: int = 3                       # SfM pairs: every pair with gap <= window ...
    long_gaps: tuple[int, ...] = (5, 10, 15, 20)  # ... plus these gaps (those <= max_gap)
    long_gap_step: int = 1                # ... from every k-th frame (keyframes); 3 loses long-gap labels (docs/sfm.md)
    # SIFT
    sift_contrast: float = 0.01           # low: endoscopic texture is faint (field notes)
    sift_max_keypoints: int = 4000
    sift_ratio: float = 0.8
    sift_mutual: bool = True
    # batched: one exact float32 BLAS product per pair (same matches, docs/sfm.md "Speed");
    # opencv: cv2.BFMatcher per pair in both directions (the original path)
    sift_matching: Literal["batched", "opencv"] = "batched"
    sift_threads: int = 2                 # batched: frames and pairs matched in this many threads
    mask_erode_px: int = 4                # FOV border eroded before detecting and labelling
    # DISK / ALIKED + LightGlue (lightglue.py); weights from endomix.weights
    lightglue_max_keypoints: int = 2048   # per frame, strongest inside the eroded FOV
    lightglue_detection_threshold: float = 0.0  # detector score floor (the budget does the cutting)
    lightglue_filter_threshold: float = 0.1     # LightGlue match score floor (its default)
    lightglue_depth_confidence: float = 0.95    # adaptive depth (early exit), -1 = off
    lightglue_width_confidence: float = 0.99    # adaptive width (point pruning), -1 = off
    lightglue_max_side: int = 640         # frames larger than this are resized for the networks
    lightglue_batch: int = 8              # frames / pairs per forward pass on a GPU (CPU: 1)
    # sift+<learned>: SIFT on every pair, the learned matcher on pairs where SIFT keeps fewer matches
    # (or, with hybrid_all_pairs, on every pair: the union of both seeds)
    hybrid_min_sift_matches: int = 100
    hybrid_all_pairs: bool = False
    # auto on a CPU (docs/sfm.md, "Choosing the seed"): this matcher, with this keypoint budget
    auto_cpu_matcher: str = "sift+aliked-lightglue"
    auto_cpu_max_keypoints: int = 1024
    # LoFTR
    loftr_allow_random: bool = False      # tests and speed benchmarks only; logged loudly
    loftr_download: bool = True           # try kornia's download when no local file is found
    loftr_batch: int = 4                  # pairs per forward pass
    loftr_both_directions: bool = True    # LoFTR refines only its 2nd image: run (a,b) and (b,a)
    loftr_min_conf: float = 0.2
    loftr_max_side: int = 640             # matching resolution cap (coordinates mapped back)
    cell_px: float = 2.0                  # dense matches snap to keypoints on this grid
    # COLMAP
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
    # incremental (COLMAP's mapper) or global (GLOMAP: rotation averaging, global positioning, one
    # bundle adjustment); docs/sfm.md "Speed" compares them
    mapper: Literal["incremental", "global"] = "incremental"
    # incremental mapper: global BA when the model has grown by these ratios (COLMAP: 1.1, 1.1, 5);
    # each new frame's local BA keeps the model accurate in between (docs/sfm.md "Speed")
    ba_global_frames_ratio: float = 3.0
    ba_global_points_ratio: float = 3.0
    ba_global_max_refinements: int = 5
    # Retry: when the largest model registers fewer than ceil(ratio * frames), map again from each
    # of these initial focal factors (same database and seed) and keep the model with the most
    # frames. A focal guess far above an endoscope's wide-angle focal can make the mapper diverge
    # (docs/sfm.md, "Retries"); () turns retries off.
    retry_min_registered_ratio: float = 0.9
    retry_focal_factors: tuple[float, ...] = (0.6, 0.35)
    min_registered: int = 3
    min_registered_ratio: float = 0.5
    export_colmap: bool = True            # also write DATASET/colmap/<clip_id>/*.bin
    # track refinement after mapping (refine.py; docs/sfm.md "Long gaps"): every observation of a
    # track aligned (affine ECC) to the track's middle observation, then bundle adjustment again
    refine_tracks: bool = True
    refine_patch_px: int = 17             # odd side of the reference patch at 384 px (scaled to the clip, >= 11)
    refine_max_shift_px: float = 3.0      # an alignment moving an observation further is not trusted
    refine_min_ncc: float = 0.8           # ... nor one ending below this correlation
    refine_ba_max_error_px: float = 1.0   # observations reprojecting beyond this after the BA are removed
    # the refinement and completion BAs stop once the cost changes by less than this (relative; COLMAP's
    # 0 runs all 50 iterations): 1e-5 halves them for 0.01% of focal (docs/sfm.md, "Batched alignment")
    refine_ba_function_tolerance: float = 1e-5
    # track completion after refinement (complete.py; docs/sfm.md "Track completion"): each point's
    # reference patch aligned into the frames within complete_window of its track where it projects,
    # usable, but was not detected; found ones become observations, then bundle adjustment again
    complete_tracks: bool = True
    complete_window: int = 20             # = max_gap: a label pairs frames up to max_gap apart
    complete_max_shift_px: float = 3.0    # from the projection: farther is not the same point
    complete_min_ncc: float = 0.85        # stricter than refinement's 0.8: nothing was detected there
    # labels
    # a point is visible in frame s if observed within s +- this; 10 (not 3) roughly doubles the labels
    # at gaps 10-20 at the same per-gap accuracy once affine_check_px is 1.5 (docs/sfm.md, "Density")
    visibility_window: int = 10
    require_target_visibility: bool = True  # ... and observed within t +- visibility_window
    occlusion_window: int = 3             # z-buffer of frame t: points observed within t +- this
    occlusion_radius_px: float = 4.0      # at 384 px, scaled with the clip's larger side (labels.occlusion_radius)
    occlusion_margin: float = 0.05        # occluded if >= min_count points are 5% nearer, within radius
    # 1 since track completion: the z-buffer is dense and its points photometrically found (2 before)
    occlusion_min_count: int = 1
    ransac_px: float = 1.0
    ransac_confidence: float = 0.9999
    # local-motion check: a label whose x_t is more than affine_check_px from the affine map fitted
    # to its affine_check_k nearest labels (by x_s, itself left out) is dropped (0 = off). It catches
    # points with a wrong depth, which move along the epipolar line and so pass the F-matrix RANSAC.
    affine_check_k: int = 10
    affine_check_px: float = 0.75         # 1.5 before track completion (docs/sfm.md "Track completion")
    min_corr_per_pair: int = 50
    label_threads: int = 2                # pairs labelled, tracks refined in this many threads (same bytes as 1)
    max_corr_per_pair: int = 0            # 0 = keep all
    # intrinsics you can trust (docs/sfm.md, "Intrinsics"): a self-calibrated camera whose focal
    # leaves this field of view (degrees, across the FOV mask's width), or whose aspect, principal
    # point or distortion leave these limits, is re-mapped ("remap") or kept and flagged ("flag")
    fov_deg: tuple[float, float] = (60.0, 170.0)
    intrinsics_policy: Literal["remap", "flag"] = "remap"
    max_aspect_dev: float = 0.1           # |fy / fx - 1|
    max_principal_offset: float = 0.1     # share of the image size from its centre
    max_distortion: float = 0.5           # the FOV rim moved by this share of its radius ...
    max_pincushion: float = 0.1           # ... or outwards by this share (endoscopes are barrel)
    mask: str | None = None               # a known FOV mask (image) used for every clip
    # one camera per source video (docs/sfm.md, "Shared camera"): self-calibrate up to
    # shared_camera_candidates clips of each video (0 = all), take the median intrinsics of the best
    # shared_camera_clips and map every clip of the video with them held fixed
    shared_camera: bool = True
    shared_camera_clips: int = 3
    shared_camera_candidates: int = 8
    # focal check (docs/sfm.md, "Focal check"): a clip mapped with its own camera (not a video's
    # shared one) is mapped again with SIMPLE_PINHOLE self-calibration from each of these initial
    # focal factors (x max(W, H)); when their focals spread by more than focal_check_max_spread the
    # clip does not determine its focal, and `endomix audit` flags it (as it flags a focal more than
    # focal_check_max_spread from theirs when they agree). () turns it off: it is off by default
    # because it maps a clip three more times (+50-80% mapping time; issue 17 puts speed first);
    # pipelines/sfm_focal_check.toml turns it on.
    focal_check_factors: tuple[float, ...] = ()
    focal_check_max_spread: float = 0.1
    # a last bundle adjustment of a self-calibrated camera with its principal point free (after track
    # completion; kept only if it passes max_principal_offset). Off by default: measured on two clips
    # only (docs/sfm.md, "Focal check": the sinus sample's reference principal point is 87/68 px
    # off-centre, and holding it at the centre costs its focal 9.5%)
    refine_principal_point: bool = False

    def validate(self) -> None:
        """Reject values that cannot work, with what to do."""
        if self.matcher not in MATCHERS:
            raise InputError(f"unknown matcher {self.matcher!r}; use one of {', '.join(MATCHERS)}")
        if self.auto_cpu_matcher not in ("sift", *LIGHTGLUE_MATCHERS, *HYBRID_MATCHERS):
            allowed = ", ".join(LIGHTGLUE_MATCHERS + HYBRID_MATCHERS)
            raise InputError(f"auto_cpu_matcher must be sift or one of {allowed}, got {self.auto_cpu_matcher!r}")
        if self.lightglue_max_keypoints < 8 or self.auto_cpu_max_keypoints < 8:
            raise InputError("lightglue_max_keypoints and auto_cpu_max_keypoints must be >= 8")
        if self.sift_matching not in ("batched", "opencv"):
            raise InputError(f"sift_matching must be batched or opencv, got {self.sift_matching!r}")
        if self.sift_threads < 1 or self.verify_threads < 1 or self.label_threads < 1:
            raise InputError(f"sift_threads, verify_threads and label_threads must be >= 1, got "
                             f"{self.sift_threads}, {self.verify_threads}, {self.label_threads}")
        if self.verify_model not in ("fundamental", "shared_focal"):
            raise InputError(f"verify_model must be fundamental or shared_focal, got {self.verify_model!r}")
        if self.max_gap < 1:
            raise InputError(f"max_gap must be >= 1, got {self.max_gap}")
        if self.mapper not in ("incremental", "global"):
            raise InputError(f"mapper must be incremental or global, got {self.mapper!r}")
        if self.ba_global_frames_ratio <= 1 or self.ba_global_points_ratio <= 1 or self.ba_global_max_refinements < 1:
            raise InputError("ba_global_frames_ratio and ba_global_points_ratio must be > 1, "
                             "ba_global_max_refinements >= 1")
        if self.long_gap_step < 1:
            raise InputError(f"long_gap_step must be >= 1 (1 = long gaps from every frame), got {self.long_gap_step}")
        if self.window < 1:
            raise InputError(f"window must be >= 1, got {self.window}")
        if self.cell_px <= 0:
            raise InputError(f"cell_px must be > 0, got {self.cell_px}")
        if not 0 < self.ransac_px <= 1.0:
            raise InputError(f"ransac_px must be in (0, 1] (a strict check), got {self.ransac_px}")
        if self.affine_check_k != 0 and self.affine_check_k < 3:
            raise InputError(f"affine_check_k must be 0 (off) or >= 3 (an affine map needs 3 points), "
                             f"got {self.affine_check_k}")
        if self.affine_check_px <= 0:
            raise InputError(f"affine_check_px must be > 0, got {self.affine_check_px}")
        if not 0 <= self.min_registered_ratio <= 1:
            raise InputError(f"min_registered_ratio must be in [0, 1], got {self.min_registered_ratio}")
        if not 0 <= self.retry_min_registered_ratio <= 1:
            raise InputError(f"retry_min_registered_ratio must be in [0, 1], got "
                             f"{self.retry_min_registered_ratio}")
        if len(self.retry_focal_factors) > 4 or any(f <= 0 for f in self.retry_focal_factors):
            raise InputError(f"retry_focal_factors must be at most 4 values > 0, got {self.retry_focal_factors}")
        if len(self.focal_check_factors) > 4 or any(f <= 0 for f in self.focal_check_factors):
            raise InputError(f"focal_check_factors must be at most 4 values > 0, got {self.focal_check_factors}")
        if not 0 < self.focal_check_max_spread < 1:
            raise InputError(f"focal_check_max_spread must be in (0, 1), got {self.focal_check_max_spread}")
        if self.init_focal_factor <= 0:
            raise InputError(f"init_focal_factor must be > 0, got {self.init_focal_factor}")
        if self.refine_patch_px < 5 or self.refine_patch_px % 2 == 0:
            raise InputError(f"refine_patch_px must be odd and >= 5 (the patch side at 384 px), got "
                             f"{self.refine_patch_px}")
        if not 0 <= self.refine_ba_function_tolerance < 1:
            raise InputError(f"refine_ba_function_tolerance must be in [0, 1), got {self.refine_ba_function_tolerance}")
        if self.refine_max_shift_px <= 0 or self.refine_ba_max_error_px <= 0 or not -1 <= self.refine_min_ncc <= 1:
            raise InputError("refine_max_shift_px and refine_ba_max_error_px must be > 0, refine_min_ncc in [-1, 1]")
        if self.complete_window < 1 or self.complete_max_shift_px <= 0 or not -1 <= self.complete_min_ncc <= 1:
            raise InputError("complete_window must be >= 1, complete_max_shift_px > 0, complete_min_ncc in [-1, 1]")
        if self.min_registered < 2:
            raise InputError(f"min_registered must be >= 2, got {self.min_registered}")
        from endomix.labels.sfm.fov_range import parse_fov_range

        parse_fov_range(self.fov_deg)
        if self.intrinsics_policy not in ("remap", "flag"):
            raise InputError(f"intrinsics_policy must be remap or flag, got {self.intrinsics_policy!r}")
        if min(self.max_aspect_dev, self.max_principal_offset, self.max_distortion, self.max_pincushion) <= 0:
            raise InputError("max_aspect_dev, max_principal_offset, max_distortion, max_pincushion must be > 0")
        if self.shared_camera_clips < 1 or self.shared_camera_candidates < 0:
            raise InputError(f"shared_camera_clips must be >= 1 and shared_camera_candidates >= 0 (0 = all), got "
                             f"{self.shared_camera_clips}, {self.shared_camera_candidates}")
        _check_ranges(self)
        if self.camera not in CAMERA_MODELS and not self.camera.endswith((".txt", ".npy", ".json")):
            raise InputError(f"--camera must be one of {', '.join(CAMERA_MODELS)}, a K.txt file of fixed "
                             f"intrinsics or a camera.json (K and distortion), got {self.camera!r}")


# (field, low, high, low inclusive): the remaining numeric fields, so a recipe cannot turn a check
# off or a build into "no pairs" with a value out of range (floats are finite already: config.py).
_RANGES = (
    ("sift_contrast", 0, None, True), ("sift_max_keypoints", 8, None, True), ("sift_ratio", 0, 1, False),
    ("mask_erode_px", 0, None, True), ("lightglue_detection_threshold", 0, 1, True),
    ("lightglue_filter_threshold", 0, 1, True), ("lightglue_depth_confidence", -1, 1, True),
    ("lightglue_width_confidence", -1, 1, True), ("lightglue_max_side", 32, None, True),
    ("lightglue_batch", 1, None, True), ("hybrid_min_sift_matches", 0, None, True), ("loftr_batch", 1, None, True),
    ("loftr_min_conf", 0, 1, True), ("loftr_max_side", 32, None, True), ("verify_max_error_px", 0, None, False),
    ("verify_min_inliers", 1, None, True), ("min_num_matches", 1, None, True), ("init_min_tri_angle", 0, 180, True),
    ("init_max_forward_motion", 0, 1, False), ("init_min_num_inliers", 1, None, True),
    ("abs_pose_min_num_inliers", 1, None, True), ("tri_min_angle", 0, 180, True),
    ("filter_min_tri_angle", 0, 180, True), ("filter_max_reproj_error", 0, None, False),
    ("visibility_window", 0, None, True), ("occlusion_window", 0, None, True),
    ("occlusion_radius_px", 0, None, True), ("occlusion_margin", 0, None, True), ("occlusion_min_count", 1, None, True),
    ("ransac_confidence", 0, 1, False), ("min_corr_per_pair", 1, None, True), ("max_corr_per_pair", 0, None, True),
)


def _check_ranges(cfg: SfmConfig) -> None:
    for name, lo, hi, lo_incl in _RANGES:
        v = getattr(cfg, name)
        ok = (v >= lo if lo_incl else v > lo) and (hi is None or v <= hi)
        if not ok:
            low = f"{'>=' if lo_incl else '>'} {lo}"
            raise InputError(f"{name} must be {low}{f' and <= {hi}' if hi is not None else ''}, got {v}")
