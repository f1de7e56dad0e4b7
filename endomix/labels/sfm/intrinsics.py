"""Intrinsics you can trust: a focal prior from a plausible field of view, and the range checks.

Self-calibration from a forward-moving endoscope can go far wrong without any other sign: on real
sinus endoscopy a different FOV mask made COLMAP's focal length come out 8x too large at a normal
0.84 px reprojection error (issue 9). So the refined intrinsics of every clip are checked against a
prior (docs/sfm.md, "Intrinsics"):

- **focal**: the field of view across the FOV mask's width must lie in ``fov_deg`` (default
  60-170 degrees, what endoscopes have: rigid scopes about 70-90, flexible ones 110-170), i.e.
  ``f`` in ``[e / 2 / tan(max / 2), e / 2 / tan(min / 2)]`` for a mask ``e`` pixels wide;
- **aspect**: ``fy / fx`` within ``1 +- max_aspect_dev``;
- **principal point**: within ``max_principal_offset`` of the image size from the image centre;
- **distortion**: the model's distortion moves the FOV rim (radius ``e / 2`` from the principal
  point) by at most ``max_distortion`` of its radius, and outwards (pincushion, which endoscope
  optics do not have: they are barrel / fisheye) by at most ``max_pincushion``. On the simulator's
  pinhole camera SIMPLE_RADIAL trades focal against distortion: f 32% too long with k = 0.42, a rim
  pushed 52% outwards, at a normal reprojection error (docs/sfm.md, "Intrinsics").

The checks return the reasons a camera fails them; what to do about it is the builder's choice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endomix.labels.sfm.colmap import distort_normalized
from endomix.labels.sfm.fov_range import DEFAULT_FOV_DEG, parse_fov_range

__all__ = ["DEFAULT_FOV_DEG", "FocalPrior", "IntrinsicsLimits", "check_intrinsics", "focal_prior", "parse_fov_range"]

@dataclass(frozen=True)
class FocalPrior:
    """The focal lengths a field-of-view range allows for a FOV mask ``extent_px`` pixels wide."""

    extent_px: float
    fov_deg: tuple[float, float]

    @property
    def f_min(self) -> float:
        """Focal (px) of the widest allowed field of view."""
        return self.extent_px / 2.0 / np.tan(np.radians(self.fov_deg[1]) / 2.0)

    @property
    def f_max(self) -> float:
        """Focal (px) of the narrowest allowed field of view."""
        return self.extent_px / 2.0 / np.tan(np.radians(self.fov_deg[0]) / 2.0)

    @property
    def f_centre(self) -> float:
        """Focal (px) of the middle field of view, a starting guess when nothing else is known."""
        return self.extent_px / 2.0 / np.tan(np.radians(sum(self.fov_deg) / 2.0) / 2.0)

    def fov_of(self, f: float) -> float:
        """Field of view (degrees) across the mask for focal ``f``."""
        return float(np.degrees(2.0 * np.arctan(self.extent_px / 2.0 / f)))

    def to_dict(self) -> dict[str, float | list[float]]:
        return {"fov_deg": list(self.fov_deg), "extent_px": float(self.extent_px),
                "f_min": float(self.f_min), "f_max": float(self.f_max), "f_centre": float(self.f_centre)}


def focal_prior(mask: np.ndarray, fov_deg: tuple[float, float]) -> FocalPrior:
    """The prior for a clip: the FOV is measured across the mask's horizontal extent (full width if empty)."""
    cols = np.flatnonzero(np.asarray(mask, bool).any(axis=0))
    extent = float(cols[-1] - cols[0] + 1) if len(cols) else float(mask.shape[1])
    return FocalPrior(extent, tuple(fov_deg))  # type: ignore[arg-type]


@dataclass(frozen=True)
class IntrinsicsLimits:
    """How far refined intrinsics may go before a clip's camera is not trusted."""

    max_aspect_dev: float = 0.1
    max_principal_offset: float = 0.1
    max_distortion: float = 0.5
    max_pincushion: float = 0.1


def check_intrinsics(K: np.ndarray, model: str, dist: np.ndarray, width: int, height: int,
                     prior: FocalPrior, limits: IntrinsicsLimits) -> list[str]:
    """Why the camera ``(K, model, dist)`` is implausible for this clip; empty when it is not."""
    reasons = []
    fx, fy = float(K[0, 0]), float(K[1, 1])
    if not prior.f_min <= fx <= prior.f_max:
        reasons.append(f"focal {fx:.1f} px (field of view {prior.fov_of(fx):.0f} deg across "
                       f"{prior.extent_px:.0f} px) is outside {prior.f_min:.1f}-{prior.f_max:.1f} px "
                       f"({prior.fov_deg[0]:g}-{prior.fov_deg[1]:g} deg)")
    if fx > 0 and abs(fy / fx - 1.0) > limits.max_aspect_dev:
        reasons.append(f"aspect fy/fx {fy / fx:.3f} is outside 1 +- {limits.max_aspect_dev:g}")
    off = max(abs(K[0, 2] - (width - 1) / 2.0) / width, abs(K[1, 2] - (height - 1) / 2.0) / height)
    if off > limits.max_principal_offset:
        reasons.append(f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) is {off:.0%} of the image from "
                       f"its centre (limit {limits.max_principal_offset:.0%})")
    dist = np.asarray(dist, np.float64)
    if len(dist) and fx > 0:
        r = prior.extent_px / 2.0 / fx  # normalised radius of the FOV rim
        c = np.array([r, 0.0, r / np.sqrt(2)])
        ud, vd = distort_normalized(c, c[[1, 0, 2]], model, dist)
        moved = (np.hypot(ud, vd) - r) / r  # > 0: the rim pushed outwards (pincushion)
        if not np.all(np.isfinite(moved)):
            reasons.append(f"distortion {model} {np.round(dist, 4).tolist()} is not finite at the FOV rim")
        elif np.max(np.abs(moved)) > limits.max_distortion or np.max(moved) > limits.max_pincushion:
            kind = "outwards (pincushion)" if np.max(moved) > 0 else "inwards (barrel)"
            reasons.append(f"distortion {model} {np.round(dist, 4).tolist()} moves the FOV rim {kind} by "
                           f"{np.max(np.abs(moved)):.0%} of its radius (limits: {limits.max_distortion:.0%}, "
                           f"outwards {limits.max_pincushion:.0%})")
    return reasons
