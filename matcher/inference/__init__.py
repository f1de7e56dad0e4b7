"""Dense matching with EndoMatcher: argmax of response heatmaps, cycle consistency, optional RANSAC.

The paper's inference (Sec. III-A4, field notes): keypoints in the source image (SIFT at the model
input size, or a regular grid); for each, the full-resolution heatmap ``<F_s1(p), F_t1(q)>`` over
every target pixel ``q`` inside the target's field of view, whose argmax is the match; the match is
kept only if matching back from it lands within ``cross_check`` pixels of the keypoint (cycle
consistency); optionally RANSAC on the fundamental matrix (or a homography) rejects the rest.

Memory stays bounded: heatmaps are computed ``chunk`` keypoints at a time, so the largest
intermediate is one ``(chunk, H*W)`` float32 block (``chunk * H * W * 4`` bytes: 302 MB for 512
keypoints at 384x384), never ``(K, H, W)`` (5.9 GB for 10,000 keypoints). ``mode="coarse-to-fine"``
searches the 1/8 map first and then only a ``(2*window+1)^2`` window at full resolution.

Coordinates: matching runs on images resized to ``input_size`` (integer pixel centres there);
matches are mapped back to each original image with :func:`endomix.geometry.scale_points`. See
docs/matching.md.

Modules, in the order a pair flows through them: ``config`` (:class:`MatchConfig`); ``models``
(device, :func:`load_model`); ``images`` (images, masks, sequences, keypoints); ``dense`` (the
chunked heatmap search: dense or coarse-to-fine argmax, cycle check); ``pair`` (:func:`match_pair`,
RANSAC by :func:`endomix.geometry.ransac_inliers`); ``results`` (:class:`MatchResult`, saving,
loading, drawing); ``seed`` (the build-sfm seed matcher, registered as ``endomatcher`` on import);
``driver`` (:func:`match_files`, the ``endomix match`` driver). This package re-exports their public
names, and ``ransac_inliers`` and ``read_mask`` (:func:`endomix.ingest.fov.read_mask`).
"""

from endomix.geometry import ransac_inliers
from endomix.ingest.fov import read_mask
from matcher.inference.config import MatchConfig
from matcher.inference.dense import dense_argmax, match_descriptors, predict_points, search, window_argmax
from matcher.inference.driver import match_files
from matcher.inference.images import (
    IMAGE_EXTS,
    detect_keypoints,
    fov_mask_for,
    read_image,
    resize_pair_input,
    sequence_images,
    sequence_pairs,
)
from matcher.inference.models import load_model, model_input_size, resolve_device
from matcher.inference.pair import descriptors, match_pair, prepare_pair, to_input
from matcher.inference.results import MatchResult, draw_matches, load_matches, save_matches, save_png
from matcher.inference.seed import EndoMatcherSeedMatcher

__all__ = [
    "EndoMatcherSeedMatcher",
    "IMAGE_EXTS",
    "MatchConfig",
    "MatchResult",
    "dense_argmax",
    "descriptors",
    "detect_keypoints",
    "draw_matches",
    "fov_mask_for",
    "load_matches",
    "load_model",
    "match_descriptors",
    "match_files",
    "match_pair",
    "model_input_size",
    "predict_points",
    "prepare_pair",
    "ransac_inliers",
    "read_image",
    "read_mask",
    "resize_pair_input",
    "resolve_device",
    "save_matches",
    "save_png",
    "search",
    "sequence_images",
    "sequence_pairs",
    "to_input",
    "window_argmax",
]
