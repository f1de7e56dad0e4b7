"""The seed matchers' settings: ``[build_sfm.matching]`` and its ``sift``, ``lightglue`` and ``loftr`` tables.

Frozen dataclasses read by attribute: :class:`MatchingConfig` names the matcher and holds one table
per matcher family, each handed only to its own module (``sift.py``, ``lightglue.py``, ``loftr.py``;
``matchers.make_matcher`` picks). Defaults and their measurements are in docs/sfm.md.
:func:`check_matching` is called by the SfM config's ``validate`` with the table's place in it, so
every message names the key as a recipe spells it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from endomix.errors import InputError

MATCHERS = ("auto", "sift", "disk-lightglue", "aliked-lightglue", "sift+disk-lightglue", "sift+aliked-lightglue",
            "loftr", "endomatcher")
LIGHTGLUE_MATCHERS = ("disk-lightglue", "aliked-lightglue")
HYBRID_MATCHERS = ("sift+disk-lightglue", "sift+aliked-lightglue")


@dataclass(frozen=True)
class SiftConfig:
    """OpenCV SIFT (sift.py)."""

    contrast: float = 0.01                # low: endoscopic texture is faint (field notes)
    max_keypoints: int = 4000
    ratio: float = 0.8
    mutual: bool = True
    # batched: one exact float32 BLAS product per pair (same matches, docs/sfm.md "Speed");
    # opencv: cv2.BFMatcher per pair in both directions (the original path)
    matching: Literal["batched", "opencv"] = "batched"
    threads: int = 2                      # batched: frames and pairs matched in this many threads


@dataclass(frozen=True)
class LightGlueConfig:
    """DISK / ALIKED + LightGlue (lightglue.py); weights from endomix.weights."""

    max_keypoints: int = 2048             # per frame, strongest inside the eroded FOV
    detection_threshold: float = 0.0      # detector score floor (the budget does the cutting)
    filter_threshold: float = 0.1         # LightGlue match score floor (its default)
    depth_confidence: float = 0.95        # adaptive depth (early exit), -1 = off
    width_confidence: float = 0.99        # adaptive width (point pruning), -1 = off
    max_side: int = 640                   # frames larger than this are resized for the networks
    batch: int = 8                        # frames / pairs per forward pass on a GPU (CPU: 1)


@dataclass(frozen=True)
class LoftrConfig:
    """Dense LoFTR (loftr.py)."""

    allow_random: bool = False            # tests and speed benchmarks only; logged loudly
    download: bool = True                 # try kornia's download when no local file is found
    batch: int = 4                        # pairs per forward pass
    both_directions: bool = True          # LoFTR refines only its 2nd image: run (a,b) and (b,a)
    min_conf: float = 0.2
    max_side: int = 640                   # matching resolution cap (coordinates mapped back)


@dataclass(frozen=True)
class MatchingConfig:
    """Which seed matcher runs and its settings (``make_matcher``, ``choose_matcher``)."""

    # auto: decided per device by ``matchers.choose_matcher`` (docs/sfm.md, "Choosing the seed")
    matcher: Literal["auto", "sift", "disk-lightglue", "aliked-lightglue", "sift+disk-lightglue",
                     "sift+aliked-lightglue", "loftr", "endomatcher"] = "auto"
    weights: str | None = None            # a weights file or folder (endomix.weights), or an EndoMatcher checkpoint
    cell_px: float = 2.0                  # dense matches snap to keypoints on this grid
    # sift+<learned>: SIFT on every pair, the learned matcher on pairs where SIFT keeps fewer matches
    # (or, with hybrid_all_pairs, on every pair: the union of both seeds)
    hybrid_min_sift_matches: int = 100
    hybrid_all_pairs: bool = False
    # auto on a CPU (docs/sfm.md, "Choosing the seed"): this matcher, with this keypoint budget
    auto_cpu_matcher: str = "sift+aliked-lightglue"
    auto_cpu_max_keypoints: int = 1024
    # The seed probe (features/probe.py; auto turns it on): a hybrid seed runs its learned matcher
    # alone, on every pair, in a clip where SIFT finds fewer than this many keypoints per 10,000 px
    # of the FOV in the median of 8 frames (smooth texture: SimCol3D 40; the real sinus 49 and
    # bladder 117, the simulator 190; docs/sfm.md, "The seed probe"). 0: never.
    probe: bool = False
    probe_min_sift_density: float = 45.0
    sift: SiftConfig = field(default_factory=SiftConfig)
    lightglue: LightGlueConfig = field(default_factory=LightGlueConfig)
    loftr: LoftrConfig = field(default_factory=LoftrConfig)


# (field, low, high, low inclusive) of the numeric fields, so a recipe cannot turn the seed into "no
# matches" with a value out of range (floats are finite already: endomix/config.py)
_RANGES = (
    ("sift.contrast", 0, None, True), ("sift.max_keypoints", 8, None, True), ("sift.ratio", 0, 1, False),
    ("lightglue.detection_threshold", 0, 1, True), ("lightglue.filter_threshold", 0, 1, True),
    ("lightglue.depth_confidence", -1, 1, True), ("lightglue.width_confidence", -1, 1, True),
    ("lightglue.max_side", 32, None, True), ("lightglue.batch", 1, None, True),
    ("hybrid_min_sift_matches", 0, None, True), ("loftr.batch", 1, None, True), ("loftr.min_conf", 0, 1, True),
    ("probe_min_sift_density", 0, None, True),
    ("loftr.max_side", 32, None, True),
)


def check_range(obj: object, name: str, lo: float, hi: float | None, lo_incl: bool, where: str = "") -> None:
    """Raise InputError naming ``where + name`` when the (dotted) field ``name`` of ``obj`` is out of range."""
    v = obj
    for part in name.split("."):
        v = getattr(v, part)
    if (v >= lo if lo_incl else v > lo) and (hi is None or v <= hi):
        return
    low = f"{'>=' if lo_incl else '>'} {lo}"
    raise InputError(f"{where}{name} must be {low}{f' and <= {hi}' if hi is not None else ''}, got {v}")


def check_matching(m: MatchingConfig, where: str = "matching.") -> None:
    """Reject values that cannot work, with what to do; ``where`` is the table's place in the recipe."""
    if m.matcher not in MATCHERS:
        raise InputError(f"unknown matcher {m.matcher!r}; use one of {', '.join(MATCHERS)}")
    if m.auto_cpu_matcher not in ("sift", *LIGHTGLUE_MATCHERS, *HYBRID_MATCHERS):
        allowed = ", ".join(LIGHTGLUE_MATCHERS + HYBRID_MATCHERS)
        raise InputError(f"{where}auto_cpu_matcher must be sift or one of {allowed}, got {m.auto_cpu_matcher!r}")
    if m.lightglue.max_keypoints < 8 or m.auto_cpu_max_keypoints < 8:
        raise InputError(f"{where}lightglue.max_keypoints and {where}auto_cpu_max_keypoints must be >= 8")
    if m.sift.matching not in ("batched", "opencv"):
        raise InputError(f"{where}sift.matching must be batched or opencv, got {m.sift.matching!r}")
    if m.sift.threads < 1:
        raise InputError(f"{where}sift.threads must be >= 1, got {m.sift.threads}")
    if m.cell_px <= 0:
        raise InputError(f"{where}cell_px must be > 0, got {m.cell_px}")
    for name, lo, hi, lo_incl in _RANGES:
        check_range(m, name, lo, hi, lo_incl, where)
