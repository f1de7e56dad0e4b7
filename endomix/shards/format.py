"""The shard schema: names, dtypes and the in-memory records written and read.

Coordinates are float32 pixels with integer pixel centres (docs/conventions.md); indices are int32
or int64, never narrower. Each pair's correspondences are rows of ``corr[off[p]:off[p+1]]`` as
(x_s, y_s, x_t, y_t): a point in the pair's source frame and where it lands in the target frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from endomix.errors import InputError

SCHEMA = "endomix.shard"
SCHEMA_VERSION = 2  # 2: per-clip camera_model attribute and distortion dataset next to K
READABLE_VERSIONS = (1, 2)  # version 1 shards read the same, without camera_model/distortion
MANIFEST_SCHEMA = "endomix.dataset"
MANIFEST_NAME = "manifest.json"
LABEL_TYPES = ("sfm", "synthetic", "depth")
# Per-correspondence quality (SfM labels; docs/format.md): one value per row of ``corr``, stored in
# the clip's ``corr_quality`` group. ``observed``: bit 0 = the 3D point is observed (a keypoint of
# its track) in the source frame, bit 1 = in the target frame; 0 = only projected into both.
# ``residual_s_px`` / ``residual_t_px``: distance from the label's point to the point's own keypoint
# in that frame (NaN where it is not observed there): what a user can check without ground truth.
QUALITY_FIELDS: dict[str, type] = {"track_length": np.int32, "tri_angle_deg": np.float32,
                                   "point_error_px": np.float32, "observed": np.uint8,
                                   "residual_s_px": np.float32, "residual_t_px": np.float32}
OBSERVED_SOURCE, OBSERVED_TARGET = 1, 2
FRAME_ENCODINGS = ("png", "jpeg", "raw")
CLIPS_GROUP = "clips"  # the root group holding one group per clip (docs/format.md)


@dataclass
class ClipRecord:
    """One clip (or one synthetic source image with its warps) ready to be written.

    ``frames`` are RGB uint8 (H,W,3), all of one size. ``pairs`` index into ``frames``;
    ``correspondences[p]`` is an (M_p, 4) array for pair p. ``K`` may be (3,3) for all frames or
    (N,3,3); ``cam_from_world`` is (N,4,4); ``homographies`` (P,3,3) map source to target pixels.
    ``camera_model`` is the COLMAP camera model name of K (``PINHOLE``, ``SIMPLE_RADIAL``, ``OPENCV``
    ...) and ``distortion`` its extra parameters in COLMAP's order (``(k,)`` for all frames or
    ``(N,k)``; empty for ``PINHOLE``), where known.
    """

    clip_id: str
    domain: str
    label_type: str
    frames: list[np.ndarray]
    fov_masks: list[np.ndarray] | np.ndarray
    pairs: np.ndarray
    correspondences: list[np.ndarray]
    K: np.ndarray | None = None
    cam_from_world: np.ndarray | None = None
    homographies: np.ndarray | None = None
    frame_ids: np.ndarray | None = None
    source: str = ""
    provenance: dict[str, Any] = field(default_factory=dict)
    quality: dict[str, Any] = field(default_factory=dict)
    camera_model: str = ""
    distortion: np.ndarray | None = None
    corr_quality: list[dict[str, np.ndarray]] | None = None  # per pair, QUALITY_FIELDS arrays

    def validate(self) -> None:
        """Check shapes and types before anything is written."""
        if self.label_type not in LABEL_TYPES:
            raise InputError(f"label type must be one of {LABEL_TYPES}, got {self.label_type!r}")
        try:
            self.clip_id.encode("utf-8")
        except UnicodeEncodeError:
            shown = self.clip_id.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
            raise InputError(f"clip id {shown} is not valid UTF-8 (an HDF5 group name must be); "
                             "rename the source file or folder it comes from") from None
        if not self.frames:
            raise InputError(f"clip {self.clip_id} has no frames")
        h, w = self.frames[0].shape[:2]
        for f in self.frames:
            if f.dtype != np.uint8 or f.ndim != 3 or f.shape != (h, w, 3):
                raise InputError(f"clip {self.clip_id}: frames must be uint8 RGB of one size")
        n = len(self.frames)
        if len(self.fov_masks) != n:
            raise InputError(f"clip {self.clip_id}: {len(self.fov_masks)} masks for {n} frames")
        pairs = np.asarray(self.pairs)
        if pairs.ndim != 2 or pairs.shape[1] != 2 or (len(pairs) and (pairs.min() < 0 or pairs.max() >= n)):
            raise InputError(f"clip {self.clip_id}: pairs must be (P,2) frame indices in [0, {n})")
        if len(self.correspondences) != len(pairs):
            raise InputError(f"clip {self.clip_id}: {len(self.correspondences)} correspondence sets for "
                             f"{len(pairs)} pairs")
        for c in self.correspondences:
            if c.ndim != 2 or c.shape[1] != 4 or not np.all(np.isfinite(c)):
                raise InputError(f"clip {self.clip_id}: correspondences must be finite (M,4) arrays")
        if self.distortion is not None:
            d = np.asarray(self.distortion)
            if not (d.ndim == 1 or (d.ndim == 2 and len(d) == n)) or not np.all(np.isfinite(d)):
                raise InputError(f"clip {self.clip_id}: distortion must be finite (k,) or (N,k)")
            if not self.camera_model:
                raise InputError(f"clip {self.clip_id}: distortion needs its camera_model")
        if self.corr_quality is not None:
            if len(self.corr_quality) != len(pairs):
                raise InputError(f"clip {self.clip_id}: {len(self.corr_quality)} quality sets for {len(pairs)} pairs")
            for c, q in zip(self.correspondences, self.corr_quality, strict=True):
                if set(q) != set(QUALITY_FIELDS) or any(len(v) != len(c) for v in q.values()):
                    raise InputError(f"clip {self.clip_id}: corr_quality needs {sorted(QUALITY_FIELDS)}, "
                                     "one value per correspondence")


@dataclass
class PairSample:
    """One pair read back from a shard, as numpy arrays."""

    image_s: np.ndarray
    image_t: np.ndarray
    mask_s: np.ndarray
    mask_t: np.ndarray
    corr: np.ndarray
    domain: str
    label_type: str
    clip_id: str
    frames: tuple[int, int]
    K_s: np.ndarray | None = None
    K_t: np.ndarray | None = None
    pose_s: np.ndarray | None = None
    pose_t: np.ndarray | None = None
    homography: np.ndarray | None = None
    camera_model: str = ""  # COLMAP model name of K_s/K_t, "" when not stored (version 1 shards)
    dist_s: np.ndarray | None = None  # that model's distortion parameters (COLMAP order)
    dist_t: np.ndarray | None = None
    quality: dict[str, np.ndarray] | None = None  # QUALITY_FIELDS rows aligned with corr (SfM labels)
    frame_ids: tuple[int, int] | None = None  # source frame indices of (s, t), where stored
