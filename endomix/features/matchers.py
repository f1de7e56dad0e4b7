"""Seed matchers for SfM: the interface, the SIFT implementation and the registry.

Two kinds of matcher exist. A *dense* matcher (LoFTR, EndoMatcher) implements :class:`DenseMatcher`:
``match(img0, img1, mask0, mask1) -> MatchResult`` for one pair (and optionally ``match_pairs`` to
batch many); its per-pair coordinates are merged into per-image keypoints by
``keypoints.merge_dense_matches``. SIFT has native keypoints, so :class:`SiftMatcher` builds the
:class:`~endomix.features.keypoints.KeypointGraph` itself (``keypoint_graph``), and also offers the
pairwise ``match`` for callers that want it.

``make_matcher(cfg)`` is the registry: ``sift``, ``disk-lightglue`` and ``aliked-lightglue``
(kornia, in ``lightglue.py``; native keypoints like SIFT), ``loftr`` (kornia, in ``loftr.py``) and
``endomatcher``, which ``matcher.inference`` registers through :func:`register_seed_matcher` (the
module is imported by name on first use) so this package does not depend on the model code.
``choose_matcher`` resolves the default ``auto`` for the device at hand (docs/sfm.md, "Choosing the
seed").
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.geometry import erode_mask, inside_mask

if TYPE_CHECKING:
    from endomix.features.cache import FeatureCache
    from endomix.features.keypoints import KeypointGraph
    from endomix.labels.sfm.config import SfmConfig

log = logging.getLogger(__name__)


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
        sift = cv2.SIFT_create(nfeatures=self.max_keypoints, contrastThreshold=self.contrast)
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        m = erode_mask(mask, self.erode_px).astype(np.uint8) * 255
        kps, des = sift.detectAndCompute(gray, m)
        if des is None or not kps:
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
        xy = np.array([k.pt for k in kps], np.float32)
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
        s = (torch.cat([a, torch.ones_like(na)], 1) @ torch.cat([b, -0.5 * nb], 1).T).numpy()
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
            back = s - 0.5 * na  # ranks the sources of each target (column)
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
        from endomix.features.keypoints import KeypointGraph, unique_one_to_one

        matches, scores = [], []
        for m, s in found:
            keep = unique_one_to_one(m[:, 0], m[:, 1], s)
            matches.append(m[keep])
            scores.append(s[keep])
        return KeypointGraph([f[0] for f in feats], np.asarray(pairs, np.int32), matches, scores)


class HybridMatcher:
    """SIFT on every pair, plus a learned native-keypoint matcher on the pairs where SIFT is weak.

    A pair is weak when SIFT keeps fewer than ``min_matches`` matches. The learned matcher detects
    only the frames of weak pairs; each frame's keypoints are its SIFT keypoints followed by its
    learned ones, so a weak pair's learned matches index the second block. Tracks do not cross
    between the two detectors' keypoints; COLMAP's incremental mapping links them through frames.
    """

    def __init__(self, sift: SiftMatcher, learned, min_matches: int = 100, all_pairs: bool = False):
        self.sift = sift
        self.learned = learned
        self.min_matches = int(min_matches)
        self.all_pairs = bool(all_pairs)
        self.name = f"sift+{learned.name}"
        self.config = {"hybrid_min_sift_matches": self.min_matches, "hybrid_all_pairs": self.all_pairs,
                       "learned": learned.config}
        self.weak_pairs = 0

    def keypoint_graph(self, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray],
                       pairs: np.ndarray) -> KeypointGraph:
        """SIFT graph, with the learned matches of its weak pairs added."""
        from endomix.features.keypoints import KeypointGraph

        g = self.sift.keypoint_graph(frames, masks, pairs)
        weak = np.array([p for p, m in enumerate(g.matches) if self.all_pairs or len(m) < self.min_matches],
                        np.int64)
        self.weak_pairs = int(len(weak))
        log.info("%d of %d pairs get %s matches too (%s)", len(weak), len(g.pairs), self.learned.name,
                 "every pair" if self.all_pairs else f"fewer than {self.min_matches} SIFT matches")
        if len(weak) == 0:
            return g
        lg = self.learned.keypoint_graph(frames, masks, g.pairs[weak])
        off = [len(k) for k in g.keypoints]
        keypoints = [np.concatenate([k, lk]).astype(np.float32) for k, lk in zip(g.keypoints, lg.keypoints,
                                                                                  strict=True)]
        matches, scores = list(g.matches), list(g.scores)
        for k, p in enumerate(weak):
            a, b = (int(v) for v in g.pairs[p])
            lm = lg.matches[k] + np.array([off[a], off[b]], np.int64)
            matches[p] = np.concatenate([g.matches[p], lm]).astype(np.int64).reshape(-1, 2)
            scores[p] = np.concatenate([g.scores[p], lg.scores[k]]).astype(np.float32)
        return KeypointGraph(keypoints, g.pairs, matches, scores)


AUTO_GPU_MATCHER = "sift+aliked-lightglue"


def choose_matcher(cfg: SfmConfig, device: str) -> tuple[SfmConfig, str]:
    """Resolve ``matcher = "auto"`` for ``device`` (``cpu`` or ``cuda``): the config to run and why.

    On a GPU: ``sift+aliked-lightglue`` with ``hybrid_all_pairs`` (the union of SIFT's and ALIKED's
    matches on every pair) with the recipe's pair graph and keypoint budget. On a CPU:
    ``auto_cpu_matcher`` (``sift+aliked-lightglue``: SIFT everywhere, the learned matcher only on the
    pairs where SIFT is weak) with ``auto_cpu_max_keypoints``; the measurements behind both are in
    docs/sfm.md. Any other matcher is returned unchanged.
    """
    from dataclasses import replace

    if cfg.matcher != "auto":
        return cfg, f"{cfg.matcher} (set by the recipe or --matcher)"
    if device == "cuda":
        return (replace(cfg, matcher=AUTO_GPU_MATCHER, hybrid_all_pairs=True),
                f"auto on a GPU: {AUTO_GPU_MATCHER} on every pair (SIFT's and ALIKED's matches), "
                f"{cfg.lightglue_max_keypoints} learned keypoints")
    if cfg.auto_cpu_matcher == "sift":
        return replace(cfg, matcher="sift"), "auto on a CPU: sift (auto_cpu_matcher)"
    out = replace(cfg, matcher=cfg.auto_cpu_matcher, lightglue_max_keypoints=cfg.auto_cpu_max_keypoints)
    how = (f" on pairs where SIFT keeps < {cfg.hybrid_min_sift_matches} matches" if "+" in cfg.auto_cpu_matcher
           else "")
    return out, f"auto on a CPU: {cfg.auto_cpu_matcher}, {cfg.auto_cpu_max_keypoints} learned keypoints{how} (no GPU)"


def make_matcher(cfg: SfmConfig, device: str = "cpu") -> object:
    """The matcher named by ``cfg.matcher``: a SiftMatcher, a LightGlueMatcher or a DenseMatcher."""
    if cfg.matcher == "auto":
        raise InputError("matcher auto must be resolved first (matchers.choose_matcher)")
    if cfg.matcher in ("disk-lightglue", "aliked-lightglue"):
        from endomix.features.lightglue import LightGlueMatcher

        return LightGlueMatcher.from_config(cfg, device)
    if cfg.matcher in ("sift+disk-lightglue", "sift+aliked-lightglue"):
        from dataclasses import replace

        from endomix.features.lightglue import LightGlueMatcher

        learned = LightGlueMatcher.from_config(replace(cfg, matcher=cfg.matcher.split("+")[1]), device)
        return HybridMatcher(make_matcher(replace(cfg, matcher="sift")), learned, cfg.hybrid_min_sift_matches,
                             cfg.hybrid_all_pairs)
    if cfg.matcher == "sift":
        return SiftMatcher(cfg.sift_contrast, cfg.sift_max_keypoints, cfg.sift_ratio, cfg.sift_mutual,
                           cfg.mask_erode_px, cfg.sift_matching, cfg.sift_threads)
    if cfg.matcher == "loftr":
        from endomix.features.loftr import LoftrMatcher

        return LoftrMatcher.from_config(cfg, device)
    if cfg.matcher in _SEED_PROVIDERS or cfg.matcher in _SEED_FACTORIES:
        return _registered(cfg.matcher, cfg)
    raise InputError(f"unknown matcher {cfg.matcher!r}; use auto, sift, disk-lightglue, aliked-lightglue, loftr "
                     "or endomatcher")


# Seed matchers provided outside this package (the trained EndoMatcher lives in matcher/, downstream of
# the labels). They register a factory ``cfg -> DenseMatcher`` here when their module is imported; the
# labels package names the module only as a string, imported on first use, so importing it never
# imports matcher/ (data flows labels -> matcher, not back).
_SEED_FACTORIES: dict[str, Callable[[SfmConfig], DenseMatcher]] = {}
_SEED_PROVIDERS: dict[str, str] = {"endomatcher": "matcher.inference"}


def register_seed_matcher(name: str, factory: Callable[[SfmConfig], DenseMatcher]) -> None:
    """Make ``--matcher NAME`` build its seed matcher with ``factory(cfg)`` (called by the provider module)."""
    _SEED_FACTORIES[name] = factory


def _registered(name: str, cfg: SfmConfig) -> DenseMatcher:
    if name not in _SEED_FACTORIES:
        provider = _SEED_PROVIDERS[name]
        try:
            importlib.import_module(provider)
        except ImportError:
            pass
        if name not in _SEED_FACTORIES:
            raise InputError(f"the {name} matcher needs a trained checkpoint and is provided by "
                             f"{provider}, which this install lacks; use --matcher loftr or sift")
    return _SEED_FACTORIES[name](cfg)


def match_clip(matcher: object, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray], pairs: np.ndarray,
               cell_px: float, erode_px: int = 4, cache: FeatureCache | None = None) -> KeypointGraph:
    """Run any matcher on a clip's SfM pairs and return the keypoint graph COLMAP consumes.

    With ``cache``, LightGlue matchers read and write per-image features and per-pair matches
    (an interrupted run resumes where it stopped); other matchers reuse a complete cached graph.
    """
    if cache is not None and hasattr(matcher, "detect_many"):
        return matcher.keypoint_graph(frames, masks, pairs, cache=cache)
    ids = np.arange(len(frames))
    if cache is not None:
        graph = cache.get_graph(ids, pairs)
        if graph is not None:
            log.info("seed matches read from the cache %s", cache.folder)
            return graph
    graph = _match_clip(matcher, frames, masks, pairs, cell_px, erode_px)
    if cache is not None:
        h, w = frames[0].shape[:2]
        cache.put_graph(graph, ids, (w, h))
    return graph


def _match_clip(matcher: object, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray], pairs: np.ndarray,
                cell_px: float, erode_px: int) -> KeypointGraph:
    from endomix.features.keypoints import merge_dense_matches
    from endomix.progress import progress

    if hasattr(matcher, "keypoint_graph"):
        return matcher.keypoint_graph(frames, masks, pairs)
    if hasattr(matcher, "match_pairs"):
        results = matcher.match_pairs(frames, masks, pairs)
    else:
        results = [matcher.match(frames[a], frames[b], masks[a], masks[b])
                   for a, b in progress(pairs, desc="match", total=len(pairs))]
    # Keep only matches inside both (eroded) FOVs, whatever the matcher did with the masks.
    er = [erode_mask(m, erode_px) for m in masks]
    clean = []
    for (a, b), r in zip(pairs, results, strict=True):
        ok = inside_mask(er[a], r.xy0) & inside_mask(er[b], r.xy1)
        clean.append(MatchResult(np.asarray(r.xy0, np.float32)[ok], np.asarray(r.xy1, np.float32)[ok],
                                 np.asarray(r.scores, np.float32)[ok]))
    h, w = frames[0].shape[:2]
    return merge_dense_matches(len(frames), h, w, pairs, clean, cell_px)
