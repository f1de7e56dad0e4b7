"""Per-image keypoints and per-pair keypoint matches: the input of the COLMAP adapter.

Dense matchers (LoFTR, EndoMatcher) return sub-pixel coordinates per pair, so the same surface
point gets slightly different coordinates in each of an image's pairs and no tracks would form.
:func:`merge_dense_matches` snaps every image's match coordinates (from all its pairs) to a grid of
``cell_px`` cells, makes one keypoint per occupied cell (the score-weighted mean of the coordinates
that fell in it), maps each match to keypoint ids and keeps one-to-one matches per pair. Cell ids
are integers (``cy * n_cols + cx``, int64), never float dictionary keys. SIFT keypoints are native
and go straight into the same :class:`~endomix.features.types.KeypointGraph`.
"""

from __future__ import annotations

import numpy as np

from endomix.features.types import KeypointGraph, MatchResult

__all__ = ["KeypointGraph", "cell_ids", "merge_dense_matches", "unique_one_to_one"]


def unique_one_to_one(k0: np.ndarray, k1: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Indices of matches kept so that each keypoint on either side is used at most once.

    Many-to-one is resolved by the best score on each side: matches are ranked by score (ties by
    keypoint ids, so the result is deterministic), the best match per ``k0`` is kept, then the best
    remaining one per ``k1``. Exact duplicates collapse to one.
    """
    k0 = np.asarray(k0, np.int64)
    k1 = np.asarray(k1, np.int64)
    s = np.asarray(scores, np.float64)
    if len(k0) == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort((k1, k0, -s))  # best score first
    _, first0 = np.unique(k0[order], return_index=True)
    keep = order[np.sort(first0)]
    _, first1 = np.unique(k1[keep], return_index=True)
    keep = keep[np.sort(first1)]
    return np.sort(keep)


def cell_ids(xy: np.ndarray, height: int, width: int, cell_px: float) -> np.ndarray:
    """Integer grid cell of each (N,2) pixel coordinate: ``cy * n_cols + cx`` (int64)."""
    n_cols = int(np.ceil(width / cell_px))
    n_rows = int(np.ceil(height / cell_px))
    # +0.5: the image spans [-0.5, W-0.5], so cells start at the image's left/top edge
    cx = np.clip(np.floor((xy[:, 0].astype(np.float64) + 0.5) / cell_px), 0, n_cols - 1).astype(np.int64)
    cy = np.clip(np.floor((xy[:, 1].astype(np.float64) + 0.5) / cell_px), 0, n_rows - 1).astype(np.int64)
    return cy * n_cols + cx


def merge_dense_matches(n_images: int, height: int, width: int, pairs: np.ndarray,
                        results: list[MatchResult], cell_px: float = 2.0) -> KeypointGraph:
    """Turn per-pair dense matches into per-image keypoints shared by all pairs of an image."""
    pairs = np.asarray(pairs, np.int32).reshape(-1, 2)
    if len(results) != len(pairs):
        raise ValueError(f"{len(results)} match results for {len(pairs)} pairs")
    # Gather every coordinate each image received, remembering (pair, side) to map back.
    per_img_xy: list[list[np.ndarray]] = [[] for _ in range(n_images)]
    per_img_w: list[list[np.ndarray]] = [[] for _ in range(n_images)]
    slot: list[tuple[int, int, int]] = []  # (image, start, stop) per (pair, side), in gather order
    counts = [0] * n_images
    for (a, b), r in zip(pairs, results, strict=True):
        for img, xy in ((int(a), r.xy0), (int(b), r.xy1)):
            per_img_xy[img].append(np.asarray(xy, np.float64).reshape(-1, 2))
            per_img_w[img].append(np.maximum(np.asarray(r.scores, np.float64), 1e-6))
            slot.append((img, counts[img], counts[img] + len(xy)))
            counts[img] += len(xy)
    keypoints: list[np.ndarray] = []
    kp_of: list[np.ndarray] = []
    for i in range(n_images):
        if not per_img_xy[i]:
            keypoints.append(np.zeros((0, 2), np.float32))
            kp_of.append(np.zeros(0, np.int64))
            continue
        xy = np.concatenate(per_img_xy[i])
        w = np.concatenate(per_img_w[i])
        cells = cell_ids(xy, height, width, cell_px)
        _, inv = np.unique(cells, return_inverse=True)
        inv = inv.reshape(-1)
        wsum = np.bincount(inv, weights=w)
        kx = np.bincount(inv, weights=w * xy[:, 0]) / wsum
        ky = np.bincount(inv, weights=w * xy[:, 1]) / wsum
        keypoints.append(np.stack([kx, ky], axis=1).astype(np.float32))
        kp_of.append(inv.astype(np.int64))
    matches, scores = [], []
    for p, r in enumerate(results):
        i0, s0, e0 = slot[2 * p]
        i1, s1, e1 = slot[2 * p + 1]
        k0 = kp_of[i0][s0:e0]
        k1 = kp_of[i1][s1:e1]
        sc = np.asarray(r.scores, np.float32)
        keep = unique_one_to_one(k0, k1, sc)
        matches.append(np.stack([k0[keep], k1[keep]], axis=1).astype(np.int64).reshape(-1, 2))
        scores.append(sc[keep])
    return KeypointGraph(keypoints=keypoints, pairs=pairs, matches=matches, scores=scores)
