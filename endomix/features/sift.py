"""OpenCV SIFT seed matcher: FOV-masked detection, ratio test, optional mutual check.

SIFT has native keypoints, so :class:`SiftMatcher` builds the
:class:`~endomix.features.types.KeypointGraph` itself (``keypoint_graph``) and also offers the pairwise
``match`` of the :class:`~endomix.features.types.DenseMatcher` interface. :func:`detect_sift` is the
one SIFT detection of the toolkit (the evaluation baseline uses it too).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from endomix.features.types import KeypointGraph, MatchResult
from endomix.geometry import erode_mask


def detect_sift(img: np.ndarray, mask: np.ndarray, max_keypoints: int = 0, contrast: float = 0.04,
                erode_px: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """OpenCV SIFT on an RGB uint8 image inside ``mask`` eroded by ``erode_px``: (N,2) float32 keypoints
    and (N,128) descriptors (None when nothing is found), one per orientation as OpenCV returns them."""
    sift = cv2.SIFT_create(nfeatures=max_keypoints, contrastThreshold=contrast)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    kps, des = sift.detectAndCompute(gray, erode_mask(mask, erode_px).astype(np.uint8) * 255)
    if des is None or not kps:
        return np.zeros((0, 2), np.float32), None
    return np.array([k.pt for k in kps], np.float32), des


class SiftMatcher:
    """OpenCV SIFT with a low contrast threshold, FOV-masked, ratio test, optional mutual check."""

    name = "sift"

    def __init__(self, contrast: float = 0.01, max_keypoints: int = 4000, ratio: float = 0.8,
                 mutual: bool = True, erode_px: int = 4, matching: str = "batched", threads: int = 2):
        self.contrast = contrast
        self.max_keypoints = max_keypoints
        self.ratio = ratio
        self.mutual = mutual
        self.erode_px = erode_px
        # "batched": one BLAS product per pair gives both directions (match_descriptors_batched);
        # "opencv": cv2.BFMatcher twice per pair (the original path, kept for comparison)
        self.matching = matching
        self.threads = threads  # batched: frames and pairs in this many threads

    def detect(self, img: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints (N,2) float32 and descriptors (N,128) float32, duplicates removed."""
        xy, des = detect_sift(img, mask, self.max_keypoints, self.contrast, self.erode_px)
        if des is None:
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
        # OpenCV returns one keypoint per orientation at the same place: keep the first of each.
        _, first = np.unique(np.round(xy * 8).astype(np.int64), axis=0, return_index=True)
        first = np.sort(first)
        return xy[first], des[first].astype(np.float32)

    def match_descriptors(self, d0: np.ndarray, d1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M,2) int64 index matches and (M,) scores (1 - ratio) after the ratio and mutual tests."""
        if len(d0) < 2 or len(d1) < 2:
            return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
        bf = cv2.BFMatcher(cv2.NORM_L2)
        knn = bf.knnMatch(d0, d1, k=2)
        q = np.array([m[0].queryIdx for m in knn], np.int64)
        t = np.array([m[0].trainIdx for m in knn], np.int64)
        d_1 = np.array([m[0].distance for m in knn], np.float64)
        d_2 = np.array([m[1].distance for m in knn], np.float64)
        ratio = d_1 / np.maximum(d_2, 1e-12)
        keep = ratio < self.ratio
        if self.mutual:
            back = bf.match(d1, d0)
            best_back = np.full(len(d1), -1, np.int64)
            best_back[[m.queryIdx for m in back]] = [m.trainIdx for m in back]
            keep &= best_back[t] == q
        return np.stack([q[keep], t[keep]], axis=1), (1.0 - ratio[keep]).astype(np.float32)

    def match_descriptors_batched(self, d0: np.ndarray, d1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The same matches as :meth:`match_descriptors`, from BLAS products.

        OpenCV's SIFT descriptors hold integers 0..255 (128 of them, L2 norm about 512), so every
        dot product and squared distance is an integer below 2**24, exact in float32 whatever the
        summation order: the distances equal BFMatcher's, the result does not depend on the BLAS
        or its thread count. One BLAS product with the norms fused in gives
        ``S = a.b - |b|^2/2``, which ranks the targets of each row like ``-|a - b|^2``; ``S - |a|^2/2``
        ranks the sources of each column the same way (half-integers below 2**20: exact in
        float32). Row maxima give the ratio test, column maxima the mutual check (the first best
        source on ties, as BFMatcher), with no DMatch objects and no top-k.
        """
        import torch

        if len(d0) < 2 or len(d1) < 2:
            return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
        a = torch.from_numpy(np.ascontiguousarray(d0, np.float32))
        b = torch.from_numpy(np.ascontiguousarray(d1, np.float32))
        na, nb = (a * a).sum(1, keepdim=True), (b * b).sum(1, keepdim=True)
        # a.b - |b|^2/2 as one GEMM with the norms as its bias: 128 deep, not 129 with a column of
        # ones, 15% faster in MKL; every term exact either way, so the same S
        s = torch.addmm(-0.5 * nb.T, a, b.T).numpy()
        q = np.arange(len(d0), dtype=np.int64)
        t = s.argmax(axis=1)
        best = s[q, t]
        s[q, t] = -np.inf  # the second best of each row, then put the best back
        second = s.max(axis=1)
        s[q, t] = best
        na = na.numpy()
        d2 = na.astype(np.float64) - 2.0 * np.stack([best, second], axis=1).astype(np.float64)
        dist = np.sqrt(np.maximum(d2, 0.0))
        ratio = dist[:, 0] / np.maximum(dist[:, 1], 1e-12)
        keep = ratio < self.ratio
        if self.mutual:
            back = s
            back -= 0.5 * na  # in place (S is not needed again): ranks the sources of each target (column)
            col_max = back.max(axis=0)
            keep &= back[q, t] == col_max[t]
            # a column whose maximum occurs twice: mutual only for its first best source
            tied = np.flatnonzero((back == col_max).sum(axis=0) > 1)
            if len(tied):
                first = np.full(back.shape[1], -1, np.int64)
                first[tied] = back[:, tied].argmax(axis=0)
                keep &= (first[t] < 0) | (first[t] == q)
        return np.stack([q[keep], t[keep]], axis=1), (1.0 - ratio[keep]).astype(np.float32)

    def match(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray) -> MatchResult:
        """Match one pair (the DenseMatcher interface)."""
        k0, d0 = self.detect(img0, mask0)
        k1, d1 = self.detect(img1, mask1)
        m, s = self.match_descriptors(d0, d1)
        return MatchResult(k0[m[:, 0]], k1[m[:, 1]], s)

    def keypoint_graph(self, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray],
                       pairs: np.ndarray) -> KeypointGraph:
        """Detect once per frame, match every pair: native keypoints, no merging needed."""
        from endomix.progress import progress

        if self.matching == "opencv":
            feats = [self.detect(f, m) for f, m in zip(frames, masks, strict=True)]
            found = (self.match_descriptors(feats[a][1], feats[b][1])
                     for a, b in progress(pairs, desc="sift match", total=len(pairs)))
            return self._graph(feats, pairs, found)
        # Pairs are independent and exact (match_descriptors_batched), so threads change no byte;
        # one BLAS thread per worker: on a loaded 2-core machine, a parallel BLAS region per small
        # product costs more in synchronisation than it gains.
        from concurrent.futures import ThreadPoolExecutor

        import torch

        before = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with ThreadPoolExecutor(max(1, self.threads)) as ex:
                feats = list(ex.map(self.detect, frames, masks))
                found = ex.map(lambda p: self.match_descriptors_batched(feats[p[0]][1], feats[p[1]][1]), pairs)
                return self._graph(feats, pairs, progress(found, desc="sift match", total=len(pairs)))
        finally:
            torch.set_num_threads(before)

    @staticmethod
    def _graph(feats, pairs: np.ndarray, found) -> KeypointGraph:
        from endomix.features.keypoints import unique_one_to_one

        matches, scores = [], []
        for m, s in found:
            keep = unique_one_to_one(m[:, 0], m[:, 1], s)
            matches.append(m[keep])
            scores.append(s[keep])
        return KeypointGraph([f[0] for f in feats], np.asarray(pairs, np.int32), matches, scores)
