"""The audit's settings (:class:`AuditConfig`) and the self-audit's calibrated limits."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endomix.errors import InputError

# (image diagonal px, residual p95 limit px), from benchmarks/self_audit_calibration.py (docs/audit.md,
# "Calibration"): 1.1 x the largest clip p95 of the default labelling at that size or a smaller one,
# calibrated on simulated clips built with track refinement and completion (the default, completion
# on every other frame since complete.frame_step = 2: fewer labels observed in both frames)
RESIDUAL_P95_LIMITS = tuple((float(np.hypot(n, n)), lim) for n, lim in ((192, 0.82), (256, 0.82), (384, 0.82)))
OBSERVED_BOTH_LIMITS = tuple((float(np.hypot(n, n)), lim) for n, lim in ((192, 0.21), (256, 0.21), (384, 0.21)))
# ... and on builds without track completion (complete_tracks = false, e.g. pipelines/sfm_fast.toml),
# whose tracks are shorter: fewer labels observed in both frames, observations fitting closer
RESIDUAL_P95_LIMITS_UNCOMPLETED = tuple((float(np.hypot(n, n)), lim) for n, lim in ((192, 0.61), (256, 0.68),
                                                                                  (384, 0.68)))
OBSERVED_BOTH_LIMITS_UNCOMPLETED = tuple((float(np.hypot(n, n)), lim) for n, lim in ((192, 0.138), (256, 0.128),
                                                                                   (384, 0.1)))


@dataclass(frozen=True)
class AuditConfig:
    """Settings of an audit.

    Attributes:
        gt_format: layout of the ground truth (``generic`` or ``simcol3d``; any build-depth format).
        max_pairs: score at most this many pairs per clip (sampled with ``seed``); None = all.
        radius: coverage radius in pixels (clip resolution).
        rel_threshold, neighbour_threshold: the ground truth's occlusion check (as in build-depth).
        seed: seed of the pair sampling.
    """

    gt_format: str = "generic"
    max_pairs: int | None = None
    radius: float = 8.0
    rel_threshold: float = 0.02
    neighbour_threshold: float = 0.1
    seed: int = 0
    # self-audit flags (docs/audit.md, "Self-audit"): calibrated on the simulator.
    # residual p95 limit by image size: (image diagonal px, limit px) points, linear in between and
    # constant beyond; each limit is 1.1 x the largest p95 of a default-labelled simulated clip at
    # that size or a smaller one (192, 256 and 384 px squares). residual_p95_limit, when set,
    # replaces the table. The observed-in-both share's limit likewise: 0.9 x the smallest share of a
    # default clip at that size or a larger one; min_observed_both, when set, replaces it.
    # The *_uncompleted tables apply to clips built without track completion (their provenance).
    residual_p95_limits: tuple[tuple[float, float], ...] = RESIDUAL_P95_LIMITS
    residual_p95_limits_uncompleted: tuple[tuple[float, float], ...] = RESIDUAL_P95_LIMITS_UNCOMPLETED
    residual_p95_limit: float | None = None
    observed_both_limits: tuple[tuple[float, float], ...] = OBSERVED_BOTH_LIMITS
    observed_both_limits_uncompleted: tuple[tuple[float, float], ...] = OBSERVED_BOTH_LIMITS_UNCOMPLETED
    min_observed_both: float | None = None
    min_registered_ratio: float = 0.9

    def residual_limit(self, width: int, height: int, completed: bool = True) -> float:
        """The residual p95 limit (px) for a clip of ``width`` x ``height`` (built with track
        completion or not)."""
        if self.residual_p95_limit is not None:
            return float(self.residual_p95_limit)
        table = self.residual_p95_limits if completed else self.residual_p95_limits_uncompleted
        d, lim = zip(*sorted(table), strict=True)
        return float(np.interp(np.hypot(width, height), d, lim))

    def observed_limit(self, width: int, height: int, completed: bool = True) -> float:
        """The least share of labels observed in both frames for a clip of ``width`` x ``height``
        (built with track completion or not)."""
        if self.min_observed_both is not None:
            return float(self.min_observed_both)
        table = self.observed_both_limits if completed else self.observed_both_limits_uncompleted
        d, lim = zip(*sorted(table), strict=True)
        return float(np.interp(np.hypot(width, height), d, lim))

    def validate(self) -> None:
        if self.max_pairs is not None and self.max_pairs < 1:
            raise InputError(f"--max-pairs must be >= 1, got {self.max_pairs}")
        if self.radius <= 0:
            raise InputError(f"coverage radius must be > 0, got {self.radius}")
        if not self.residual_p95_limits or any(len(x) != 2 or min(x) <= 0 for x in self.residual_p95_limits):
            raise InputError("residual_p95_limits must be (image diagonal px, limit px) pairs of positive numbers")
        if not self.observed_both_limits or any(len(x) != 2 or min(x) <= 0 for x in self.observed_both_limits):
            raise InputError("observed_both_limits must be (image diagonal px, share) pairs of positive numbers")
