"""Per-clip caches of seed features and matches in hloc's HDF5 layout (docs/sfm.md, "Caches").

``features.h5`` holds one group per image name (``000012.png``) with ``keypoints`` (N,2) float32
(pixel centres at integer coordinates, as hloc stores them), ``scores`` (N,) float32,
``descriptors`` (D,N) float32 (transposed, as hloc stores them; absent for matchers without
descriptors) and ``image_size`` (2,) int32 (width, height). ``matches.h5`` holds, per pair,
the group ``name0/name1`` with ``matches0`` (N0,) int32 (index into name1's keypoints, -1 = none)
and ``matching_scores0`` (N0,) float32. hloc itself writes int16 and float16; we keep int32 and
float32 (no int16 indices), which hloc's readers accept unchanged.

Both files carry the attribute ``endomix_cache_key``: the JSON of the matcher configuration and the
clip. A file whose key differs, or that cannot be read, is discarded and rebuilt. New entries are
appended by :meth:`FeatureCache.flush`; a file left half-written by a crash fails to open and is
rebuilt, so a stale or damaged cache never changes a result.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from endomix.features.types import Features, KeypointGraph

log = logging.getLogger(__name__)

FEATURES_H5 = "features.h5"
MATCHES_H5 = "matches.h5"
KEY_ATTR = "endomix_cache_key"


def image_name(frame: int) -> str:
    """The cache's (and COLMAP database's) name of clip frame ``frame``."""
    return f"{int(frame):06d}.png"


class FeatureCache:
    """Read-through, append-on-flush cache of one clip's features and matches."""

    def __init__(self, folder: str | Path, key: dict[str, Any]):
        import h5py

        self.folder = Path(folder)
        self.key = json.dumps(key, sort_keys=True, default=str)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._feat: dict[str, dict[str, np.ndarray]] = {}
        self._match: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self.hits = {"features": 0, "matches": 0}
        self._h5 = h5py
        for name in (FEATURES_H5, MATCHES_H5):
            p = self.folder / name
            if not p.exists():
                continue
            try:
                with h5py.File(p, "r") as f:
                    ok = f.attrs.get(KEY_ATTR) == self.key
            except OSError:
                ok = False
            if not ok:
                log.info("cache %s: other settings or unreadable; rebuilding it", p)
                p.unlink()

    # -------------------------------------------------------------- reading

    def _read(self, name: str, path: str) -> Any:
        entries = self._read_all(name, [path])
        return None if entries is None else entries[0]

    def _read_all(self, name: str, paths: list[str]) -> list[dict[str, np.ndarray]] | None:
        """The entries ``paths`` of one file, opened once (a whole clip's graph is ~1000 entries, and
        opening the file for each took 15 s of a 4-clip pipelined build); None if any is missing."""
        p = self.folder / name
        if not p.exists():
            return None
        try:
            with self._h5.File(p, "r") as f:
                out = []
                for path in paths:
                    if path not in f:
                        return None
                    g = f[path]
                    out.append({k: np.asarray(g[k]) for k in g if isinstance(g[k], self._h5.Dataset)})
                return out
        except OSError:
            return None

    def get_features(self, frame: int):
        """The cached :class:`~endomix.features.types.Features` of clip frame ``frame``, or None."""
        d = self._read(FEATURES_H5, image_name(frame))
        if d is None or "descriptors" not in d:
            return None
        self.hits["features"] += 1
        return Features(d["keypoints"].astype(np.float32), d["scores"].astype(np.float32),
                        np.ascontiguousarray(d["descriptors"].T, dtype=np.float32),
                        (int(d["image_size"][0]), int(d["image_size"][1])))

    def get_matches(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Cached matches of frames (a, b): (M,2) int64 index pairs and (M,) float32 scores, or None."""
        d = self._read(MATCHES_H5, f"{image_name(a)}/{image_name(b)}")
        if d is None:
            return None
        self.hits["matches"] += 1
        return from_matches0(d["matches0"], d["matching_scores0"])

    def get_graph(self, frame_ids: np.ndarray, pairs: np.ndarray):
        """The whole cached KeypointGraph (matchers without per-image features), or None if incomplete."""
        feats = self._read_all(FEATURES_H5, [image_name(fr) for fr in frame_ids])
        if feats is None:
            return None
        kps = [d["keypoints"].astype(np.float32).reshape(-1, 2) for d in feats]
        pairs_found = self._read_all(MATCHES_H5, [f"{image_name(frame_ids[a])}/{image_name(frame_ids[b])}"
                                                  for a, b in np.asarray(pairs).reshape(-1, 2)])
        if pairs_found is None:
            return None
        matches, scores = [], []
        for d in pairs_found:
            m, sc = from_matches0(d["matches0"], d["matching_scores0"])
            matches.append(m)
            scores.append(sc)
        self.hits["features"] += len(kps)
        self.hits["matches"] += len(matches)
        return KeypointGraph(kps, np.asarray(pairs, np.int32).reshape(-1, 2), matches, scores)

    def put_graph(self, graph, frame_ids: np.ndarray, size: tuple[int, int]) -> None:
        """Store a whole KeypointGraph: keypoints per image (no descriptors), matches per pair."""
        for fr, kp in zip(frame_ids, graph.keypoints, strict=True):
            self.put_features(int(fr), Features(kp, np.ones(len(kp), np.float32), None, size))
        for (a, b), m, sc in zip(graph.pairs, graph.matches, graph.scores, strict=True):
            self.put_matches(int(frame_ids[a]), int(frame_ids[b]), m, sc, len(graph.keypoints[a]))
        self.flush()

    # -------------------------------------------------------------- writing

    def put_features(self, frame: int, feats) -> None:
        """Queue one image's features (a Features) for the next flush."""
        entry = {"keypoints": np.asarray(feats.keypoints, np.float32),
                 "scores": np.asarray(feats.scores, np.float32),
                 "image_size": np.asarray(feats.size, np.int32)}
        if feats.descriptors is not None:
            entry["descriptors"] = np.ascontiguousarray(np.asarray(feats.descriptors, np.float32).T)
        self._feat[image_name(frame)] = entry

    def put_matches(self, a: int, b: int, matches: np.ndarray, scores: np.ndarray, n0: int | None = None) -> None:
        """Queue the matches of frames (a, b) for the next flush (``n0``: keypoints of frame a)."""
        if n0 is None:
            n0 = len(self._feat[image_name(a)]["keypoints"]) if image_name(a) in self._feat else None
        if n0 is None:
            d = self._read(FEATURES_H5, image_name(a))
            n0 = len(d["keypoints"]) if d is not None else int(matches[:, 0].max(initial=-1)) + 1
        self._match[(image_name(a), image_name(b))] = to_matches0(matches, scores, n0)

    def flush(self) -> None:
        """Append the queued entries to the files (creating them with the key)."""
        for name, items in ((FEATURES_H5, self._feat), (MATCHES_H5, self._match)):
            if not items:
                continue
            with self._h5.File(self.folder / name, "a") as f:
                f.attrs[KEY_ATTR] = self.key
                for k, v in items.items():
                    path = k if isinstance(k, str) else f"{k[0]}/{k[1]}"
                    if path in f:
                        del f[path]
                    g = f.create_group(path)
                    if isinstance(v, dict):
                        for dk, dv in v.items():
                            g.create_dataset(dk, data=dv)
                    else:
                        g.create_dataset("matches0", data=v[0])
                        g.create_dataset("matching_scores0", data=v[1])
            items.clear()


def to_matches0(matches: np.ndarray, scores: np.ndarray, n0: int) -> tuple[np.ndarray, np.ndarray]:
    """(M,2) index pairs -> hloc's ``matches0`` (n0,) int32 (-1 = unmatched) and ``matching_scores0``."""
    m0 = np.full(int(n0), -1, np.int32)
    s0 = np.zeros(int(n0), np.float32)
    m = np.asarray(matches, np.int64).reshape(-1, 2)
    m0[m[:, 0]] = m[:, 1]
    s0[m[:, 0]] = np.asarray(scores, np.float32)
    return m0, s0


def from_matches0(m0: np.ndarray, s0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """hloc's ``matches0`` / ``matching_scores0`` -> (M,2) int64 index pairs and (M,) float32 scores."""
    i = np.flatnonzero(np.asarray(m0) > -1)
    return (np.stack([i, np.asarray(m0, np.int64)[i]], axis=1).reshape(-1, 2),
            np.asarray(s0, np.float32)[i])


def remove(folder: str | Path) -> None:
    """Delete one clip's cache folder (and the cache root when it is left empty)."""
    folder = Path(folder)
    shutil.rmtree(folder, ignore_errors=True)
    try:
        folder.parent.rmdir()
    except OSError:
        pass
