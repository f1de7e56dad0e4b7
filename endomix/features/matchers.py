"""Seed matchers: the registry, the SIFT + learned hybrid, and matching a whole clip.

Two kinds of matcher exist. A *dense* matcher (LoFTR, EndoMatcher) implements
:class:`~endomix.features.types.DenseMatcher`: ``match(img0, img1, mask0, mask1) -> MatchResult`` for
one pair (and optionally ``match_pairs`` to batch many); its per-pair coordinates are merged into
per-image keypoints by ``keypoints.merge_dense_matches``. SIFT (``sift.py``) and DISK/ALIKED +
LightGlue (``lightglue.py``) have native keypoints and build the
:class:`~endomix.features.types.KeypointGraph` themselves (``keypoint_graph``).

``make_matcher(cfg)`` is the registry: ``sift``, ``disk-lightglue`` and ``aliked-lightglue``
(kornia, in ``lightglue.py``), their ``sift+`` hybrids, ``loftr`` (kornia, in ``loftr.py``), and any
name registered with :func:`register_matcher` (``endomatcher``: the CLI layer, ``endomix.cli``,
registers it at start-up, so this package never imports the model code in ``matcher/``).
``choose_matcher`` resolves the default ``auto`` for the device at hand (docs/sfm.md, "Choosing the
seed"). ``cfg`` is the ``matching`` table, :class:`~endomix.features.config.MatchingConfig`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from endomix.errors import InputError
from endomix.features.config import HYBRID_MATCHERS, LIGHTGLUE_MATCHERS, MatchingConfig
from endomix.features.sift import SiftMatcher
from endomix.features.types import DenseMatcher, KeypointGraph, MatchResult
from endomix.geometry import erode_mask, inside_mask

if TYPE_CHECKING:
    from endomix.features.cache import FeatureCache

log = logging.getLogger(__name__)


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


def choose_matcher(cfg: MatchingConfig, device: str) -> tuple[MatchingConfig, str]:
    """Resolve ``matcher = "auto"`` for ``device`` (``cpu`` or ``cuda``): the config to run and why.

    On a GPU: ``sift+aliked-lightglue`` with ``hybrid_all_pairs`` (the union of SIFT's and ALIKED's
    matches on every pair) with the recipe's pair graph and keypoint budget. On a CPU:
    ``auto_cpu_matcher`` (``sift+aliked-lightglue``: SIFT everywhere, the learned matcher only on the
    pairs where SIFT is weak) with ``auto_cpu_max_keypoints``; the measurements behind both are in
    docs/sfm.md. Any other matcher is returned unchanged.
    """
    if cfg.matcher != "auto":
        # a probed config is auto's choice, resolved once per build and handed to each clip
        how = "auto, resolved for this machine" if cfg.probe else "set by the recipe or --matcher"
        return cfg, f"{cfg.matcher} ({how})"
    probe = (f"; per clip, the learned matcher alone where SIFT finds < {cfg.probe_min_sift_density:g} keypoints "
             "per 10,000 FOV px (the seed probe)" if cfg.probe_min_sift_density > 0 else "")
    if device == "cuda":
        return (replace(cfg, matcher=AUTO_GPU_MATCHER, hybrid_all_pairs=True, probe=True),
                f"auto on a GPU: {AUTO_GPU_MATCHER} on every pair (SIFT's and ALIKED's matches), "
                f"{cfg.lightglue.max_keypoints} learned keypoints{probe}")
    if cfg.auto_cpu_matcher == "sift":
        return replace(cfg, matcher="sift"), "auto on a CPU: sift (auto_cpu_matcher)"
    hybrid = "+" in cfg.auto_cpu_matcher
    out = replace(cfg, matcher=cfg.auto_cpu_matcher, probe=hybrid,
                  lightglue=replace(cfg.lightglue, max_keypoints=cfg.auto_cpu_max_keypoints))
    how = f" on pairs where SIFT keeps < {cfg.hybrid_min_sift_matches} matches{probe}" if hybrid else ""
    return out, f"auto on a CPU: {cfg.auto_cpu_matcher}, {cfg.auto_cpu_max_keypoints} learned keypoints{how} (no GPU)"


def make_matcher(cfg: MatchingConfig, device: str = "cpu", erode_px: int = 4, seed: int = 0) -> object:
    """The matcher named by ``cfg.matcher``: a SiftMatcher, a LightGlueMatcher or a DenseMatcher.

    ``erode_px``: the FOV border the native-keypoint detectors leave out; ``seed``: LoFTR's random
    weights (``loftr.allow_random``, tests and benchmarks only).
    """
    if cfg.matcher == "auto":
        raise InputError("matcher auto must be resolved first (matchers.choose_matcher)")
    if cfg.matcher in LIGHTGLUE_MATCHERS:
        from endomix.features.lightglue import LightGlueMatcher

        return LightGlueMatcher.from_config(cfg.matcher.split("-")[0], cfg.lightglue, cfg.weights, device, erode_px)
    if cfg.matcher in HYBRID_MATCHERS:
        from endomix.features.lightglue import LightGlueMatcher

        learned = LightGlueMatcher.from_config(cfg.matcher.split("+")[1].split("-")[0], cfg.lightglue, cfg.weights,
                                               device, erode_px)
        return HybridMatcher(make_matcher(replace(cfg, matcher="sift"), erode_px=erode_px), learned,
                             cfg.hybrid_min_sift_matches, cfg.hybrid_all_pairs)
    if cfg.matcher == "sift":
        s = cfg.sift
        return SiftMatcher(s.contrast, s.max_keypoints, s.ratio, s.mutual, erode_px, s.matching, s.threads)
    if cfg.matcher == "loftr":
        from endomix.features.loftr import LoftrMatcher

        return LoftrMatcher.from_config(cfg.loftr, cfg.weights, device, seed)
    if cfg.matcher in _FACTORIES:
        return _FACTORIES[cfg.matcher](cfg, device)
    if cfg.matcher in _CLI_REGISTERED:
        raise InputError(f"the {cfg.matcher} matcher is registered by the endomix command line (endomix.cli) "
                         "from matcher.inference, which this process has not loaded; run `endomix build-sfm`, "
                         "or use --matcher loftr or sift")
    raise InputError(f"unknown matcher {cfg.matcher!r}; use auto, sift, disk-lightglue, aliked-lightglue, loftr "
                     "or endomatcher")


# Seed matchers provided outside this package (the trained EndoMatcher lives in matcher/, downstream of
# the labels). Whoever provides one registers a factory ``(cfg, device) -> DenseMatcher`` here: the CLI
# layer does for ``endomatcher`` at start-up (endomix/cli/__init__.py), so importing this package never
# imports matcher/ (data flows features -> labels -> matcher, not back).
_FACTORIES: dict[str, Callable[[MatchingConfig, str], DenseMatcher]] = {}
_CLI_REGISTERED = ("endomatcher",)


def register_matcher(name: str, factory: Callable[[MatchingConfig, str], DenseMatcher]) -> None:
    """Make ``--matcher NAME`` build its seed matcher with ``factory(cfg, device)`` (``cfg``: the
    ``matching`` table, ``device``: resolved, ``cpu`` or ``cuda``)."""
    _FACTORIES[name] = factory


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
