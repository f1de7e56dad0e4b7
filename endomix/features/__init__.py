"""Features and matching: SIFT, DISK/ALIKED + LightGlue and LoFTR seed matchers, their registry,
dense-match merging into a keypoint graph, and the per-clip feature cache.

Modules: ``types`` (MatchResult, DenseMatcher, Features, KeypointGraph), ``device``
(``resolve_device``), ``sift`` (OpenCV SIFT), ``lightglue`` (every kornia DISK / ALIKED / LightGlue
call), ``loftr`` (every kornia LoFTR call), ``keypoints`` (dense matches -> keypoints), ``cache``
(hloc-layout HDF5 cache), ``matchers`` (registry: ``make_matcher``, ``register_matcher``,
``choose_matcher``, ``match_clip``). Below the SfM stage (``endomix.labels.sfm``) and ``matcher/``,
which both import from here; this package imports neither. See docs/sfm.md and docs/contributing.md.
"""

from endomix.features.types import DenseMatcher, Features, KeypointGraph, MatchResult

__all__ = ["DenseMatcher", "Features", "KeypointGraph", "MatchResult"]
