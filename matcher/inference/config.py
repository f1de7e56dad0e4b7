"""The matching recipe: :class:`MatchConfig` (keypoints, search mode, cycle check, RANSAC)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from endomix.errors import InputError


@dataclass(frozen=True)
class MatchConfig:
    """How EndoMatcher matches one pair (docs/matching.md lists every field)."""

    input_size: int | None = None  # square model input; None: the model's own img_size
    keypoints: Literal["sift", "grid"] = "sift"
    max_keypoints: int = 10000
    grid_stride: int = 4  # px at the model input, for keypoints="grid"
    sift_octave_layers: int = 8  # the paper's SIFT settings, at the model input size
    sift_contrast: float = 5e-5
    sift_edge: float = 100.0
    sift_sigma: float = 1.1
    mode: Literal["dense", "coarse-to-fine"] = "dense"
    coarse_scale: Literal[2, 4, 8] = 8
    window: int = 8  # coarse-to-fine refinement radius: a (2*window+1)^2 px window at full resolution
    cross_check: float | None = 5.0  # px at the model input; None switches the cycle check off
    ransac: bool = False
    ransac_method: Literal["fundamental", "homography"] = "fundamental"
    ransac_threshold: float = 5.0  # px in the original images
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 10000
    chunk: int = 512  # keypoints per heatmap block
    fov: Literal["auto", "none"] = "auto"  # FOV mask when none is given: estimated, or the whole image
    mask_erode_px: int = 2  # keypoints stay this far inside the source FOV (model input px)
    device: str = "auto"  # auto = cuda when available

    def validate(self) -> None:
        """Reject settings that cannot work."""
        if self.input_size is not None and (self.input_size < 32 or self.input_size % 32):
            raise InputError(f"input_size must be a multiple of 32 (e.g. 384), got {self.input_size}")
        if self.max_keypoints < 1 or self.grid_stride < 1 or self.chunk < 1:
            raise InputError("max_keypoints, grid_stride and chunk must be >= 1")
        if self.window < 1:
            raise InputError(f"window must be >= 1 px, got {self.window}")
        if self.cross_check is not None and self.cross_check < 0:
            raise InputError(f"cross_check must be >= 0 px (or unset to disable), got {self.cross_check}")
        if self.ransac_threshold <= 0 or not 0 < self.ransac_confidence < 1:
            raise InputError("ransac_threshold must be > 0 and ransac_confidence in (0, 1)")

    def __post_init__(self) -> None:
        self.validate()
