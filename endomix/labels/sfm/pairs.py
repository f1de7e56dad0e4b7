"""Which frame pairs are matched for SfM and which are labelled.

Gaps are in clip frame indices. SfM matches a sequential window (every pair with gap <= ``window``)
plus pairs at a few longer gaps, which tie the track graph together without the quadratic cost of
matching everything. Labels are produced afterwards for every registered pair up to ``max_gap``.
"""

from __future__ import annotations

import numpy as np


def sfm_pairs(n_frames: int, window: int = 3, long_gaps: tuple[int, ...] = (5, 10, 15, 20),
              max_gap: int = 20, long_step: int = 1) -> np.ndarray:
    """(P,2) int32 pairs (i, j), i < j, sorted: gaps 1..window plus ``long_gaps`` up to ``max_gap``.

    With ``long_step`` k > 1 the long-gap pairs start only at keyframes (frames i with i % k == 0):
    they tie the tracks together for mapping, and the labels of every long-gap pair come from the
    3D points by back-projection anyway, so matching them from every frame mostly repeats work.
    """
    short = set(range(1, window + 1))
    gaps = sorted(short | {g for g in long_gaps if g > 0})
    gaps = [g for g in gaps if g <= max_gap]
    step = max(1, int(long_step))
    out = [(i, i + g) for i in range(n_frames) for g in gaps
           if i + g < n_frames and (g in short or i % step == 0)]
    if not out:
        return np.zeros((0, 2), np.int32)
    return np.array(sorted(out), dtype=np.int32)


def label_pairs(frame_ids: np.ndarray, max_gap: int) -> np.ndarray:
    """(P,2) int32 index pairs (a, b), a < b, into ``frame_ids`` whose frames are <= ``max_gap`` apart.

    Each unordered pair appears once, with the earlier frame as the source.
    """
    ids = np.asarray(frame_ids, dtype=np.int64)
    a, b = np.triu_indices(len(ids), k=1)
    keep = np.abs(ids[b] - ids[a]) <= max_gap
    return np.stack([a[keep], b[keep]], axis=1).astype(np.int32)
