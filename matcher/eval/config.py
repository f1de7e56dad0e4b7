"""Settings of `endomix eval` (TOML table ``[eval]``): what to match, how to score it."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from endomix.errors import InputError
from matcher.inference import MatchConfig


@dataclass(frozen=True)
class EvalConfig:
    """Settings of `endomix eval` (TOML table ``[eval]``); ``match`` is EndoMatcher's own."""

    input_size: int = 384  # every method matches both images resized to this square
    max_gap: int = 20  # sequence pairs: every (i, j) with 0 < j - i <= max_gap, by position
    max_pairs: int = 0  # per sequence / dataset / label file, an evenly spaced subset; 0 = all
    ransac_threshold: float = 5.0  # px in the original images, for N_inlier
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 10000
    pck_thresholds: tuple[float, ...] = (5.0, 10.0, 20.0)
    pck_max_points: int = 500  # labelled points per pair used for PCK (evenly spaced); 0 = all
    hea_thresholds: tuple[float, ...] = (3.0, 5.0)
    hea_ransac_threshold: float = 3.0  # cv2.findHomography's RANSAC threshold (px) for the estimate
    mdpa_min_matches: int = 8
    mdpa_ransac_threshold: float = 5.0
    mdpa_expansion_ratio: float = 1.0  # expansion wins when its rim displacement > ratio x translation
    sift_ratio: float = 0.8
    loftr_min_conf: float = 0.2
    loftr_download: bool = False  # try kornia's download when no local LoFTR file is found
    fov: Literal["auto", "none"] = "auto"  # sequences and motion clips: estimated FOV mask, or none
    warmup: bool = True  # one untimed match per method before timing
    device: str = "auto"
    seed: int = 0
    # Metrics against ground truth (matcher.eval.metrics; docs/evaluation.md).
    precision_thresholds: tuple[float, ...] = (1.0, 3.0, 5.0)  # model-input px
    correct_threshold: float = 3.0  # correct@3 and coverage
    coverage_cell: float = 16.0  # model-input px (a 24 x 24 grid at 384)
    pose_thresholds: tuple[float, ...] = (5.0, 10.0, 20.0)  # degrees
    pose_ransac_threshold: float = 1.0  # px in the original images, for cv2.findEssentialMat
    pose_ransac_confidence: float = 0.99999  # LoFTR's
    gap_buckets: tuple[tuple[int, int], ...] = ((1, 5), (6, 10), (11, 20), (21, 40))
    depth_format: str = "generic"  # reader of --depth folders (simulate writes generic)
    depth_pairs_per_bucket: int = 8  # --depth: evenly spaced pairs per gap bucket per sequence; 0 = all
    depth_rel_threshold: float = 0.02  # --depth: occlusion check (relative depth disagreement), as build-depth
    label_max_edge: float = 32.0  # model-input px: longest Delaunay edge the label field is trusted over
    identity: bool = True  # the identity row (x_t = x_s) in every table
    identity_stride: int = 8
    png_pairs: int = 2  # --png: this many pairs per source and method
    png_max_lines: int = 300
    match: MatchConfig = field(default_factory=MatchConfig)

    def validate(self) -> None:
        """Reject settings that cannot work."""
        if self.input_size < 32 or self.input_size % 32:
            raise InputError(f"input_size must be a multiple of 32 (e.g. 384), got {self.input_size}")
        if self.max_gap < 1 or self.max_pairs < 0 or self.pck_max_points < 0:
            raise InputError("max_gap must be >= 1; max_pairs and pck_max_points >= 0")
        if self.ransac_threshold <= 0 or self.hea_ransac_threshold <= 0 or self.pose_ransac_threshold <= 0:
            raise InputError("RANSAC thresholds must be > 0 px")
        for lo, hi in self.gap_buckets:
            if not 1 <= lo <= hi:
                raise InputError(f"gap bucket [{lo}, {hi}]: need 1 <= low <= high (frames)")
        if self.coverage_cell <= 0 or self.label_max_edge <= 0 or self.identity_stride < 1:
            raise InputError("coverage_cell and label_max_edge must be > 0 px, identity_stride >= 1")

    def __post_init__(self) -> None:
        self.validate()

    def match_config(self) -> MatchConfig:
        """EndoMatcher's config at the evaluation size, without its own RANSAC (eval runs it)."""
        return replace(self.match, input_size=self.input_size, ransac=False, device=self.device)
