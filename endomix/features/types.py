"""The shared types of features and matching: what matchers return and what the SfM stage consumes.

:class:`MatchResult` (one pair's matches in pixels), :class:`DenseMatcher` (the pairwise interface),
:class:`Features` (one image's detections) and :class:`KeypointGraph` (per-image keypoints and
per-pair one-to-one matches: the input of the COLMAP adapter). Coordinates follow docs/conventions.md
(pixel centres at integer coordinates). NumPy only: importing this module pulls in no model code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class MatchResult:
    """Matches of one pair: ``xy0[k]`` in image 0 matches ``xy1[k]`` in image 1 (float32 pixels)."""

    xy0: np.ndarray
    xy1: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return len(self.xy0)


@runtime_checkable
class DenseMatcher(Protocol):
    """A pairwise matcher: RGB uint8 images and bool FOV masks in, matches in pixels out."""

    def match(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray) -> MatchResult:
        """Match one pair."""
        ...


@dataclass
class Features:
    """One image's detections: (N,2) float32 keypoints (integer pixel centres), (N,) float32 scores,
    (N,D) float32 L2-normalised descriptors, and the image size (width, height)."""

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    size: tuple[int, int]

    def __len__(self) -> int:
        return len(self.keypoints)


@dataclass
class KeypointGraph:
    """Keypoints per image and one-to-one matches per pair.

    ``keypoints[i]`` is (N_i, 2) float32 in integer-centre pixels; ``pairs`` (P,2) int32 image
    indices; ``matches[p]`` (M_p, 2) int64 keypoint indices into ``keypoints[pairs[p, 0]]`` and
    ``keypoints[pairs[p, 1]]``; ``scores[p]`` (M_p,) float32.
    """

    keypoints: list[np.ndarray]
    pairs: np.ndarray
    matches: list[np.ndarray]
    scores: list[np.ndarray]

    @property
    def num_matches(self) -> int:
        """Total number of matches over all pairs."""
        return int(sum(len(m) for m in self.matches))

    def subgraph(self, ids: np.ndarray) -> KeypointGraph:
        """The graph of images ``ids`` (renumbered 0.. in that order) with the pairs among them."""
        new = np.full(len(self.keypoints), -1)
        new[ids] = np.arange(len(ids))
        pairs = np.asarray(self.pairs).reshape(-1, 2)
        sel = np.flatnonzero((new[pairs[:, 0]] >= 0) & (new[pairs[:, 1]] >= 0))
        return KeypointGraph([self.keypoints[int(i)] for i in ids], new[pairs[sel]].astype(np.int32).reshape(-1, 2),
                             [self.matches[int(k)] for k in sel], [self.scores[int(k)] for k in sel])
