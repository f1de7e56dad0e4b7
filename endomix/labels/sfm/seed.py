"""The seed of an SfM clip: which matcher runs on which device, and the seed stage that runs it.

:func:`resolve_seed` turns ``matching.matcher = "auto"`` into a matcher for this machine
(``endomix.features.matchers.choose_matcher``) and picks its device; :func:`check_seed` fails a build
at once, with the fix, when that matcher's weights are missing. :func:`seed_stage` is the first half
of the per-clip pipeline (``pipeline.reconstruct_clip``): it loads the clip, its FOV mask and focal
prior, builds the pair graph and seed-matches it, through the seed cache (``seed_cache``) when one
is given.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from endomix.errors import InputError
from endomix.features.config import LIGHTGLUE_MATCHERS, MatchingConfig
from endomix.features.matchers import choose_matcher, make_matcher, match_clip
from endomix.features.probe import probe_seed
from endomix.labels.sfm.colmap import parse_camera
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.intrinsics import FocalPrior, focal_prior
from endomix.labels.sfm.pairs import sfm_pairs

log = logging.getLogger(__name__)


def seed_device(m: MatchingConfig, device: str) -> str:
    """Where the seed matcher runs: SIFT on the CPU, the learned ones on ``device`` (``auto`` resolved)."""
    if m.matcher == "sift":
        return "cpu"
    from endomix.features.device import resolve_device

    return resolve_device(device)


def resolve_seed(cfg: SfmConfig) -> tuple[SfmConfig, str, str]:
    """The config with ``auto`` resolved for this machine, the reason, and the device it runs on."""
    from endomix.features.device import resolve_device

    chosen, reason = choose_matcher(cfg.matching, resolve_device(cfg.device))
    return replace(cfg, matching=chosen), reason, seed_device(chosen, cfg.device)


def check_seed(cfg: SfmConfig) -> None:
    """Fail before any work when the (resolved) seed matcher cannot run at all (one line, with the fix)."""
    m = cfg.matching
    if m.matcher == "loftr":
        from endomix.features.loftr import load_loftr

        load_loftr(m.weights, m.loftr.allow_random, m.loftr.download, m.loftr.min_conf, cfg.seed)
    elif m.matcher in LIGHTGLUE_MATCHERS or "+" in m.matcher:
        from endomix.weights import resolve

        resolve(m.matcher.split("+")[-1], m.weights)


def seed_pairs(cfg: SfmConfig, n_frames: int) -> np.ndarray:
    """The SfM pairs of an ``n_frames`` clip: ``cfg.pairs`` up to ``labels.max_gap`` (``pairs.sfm_pairs``)."""
    p = cfg.pairs
    return sfm_pairs(n_frames, p.window, p.long_gaps, cfg.labels.max_gap, p.long_gap_step)


@dataclass
class SeedStage:
    """A clip's seed stage, loaded and seed-matched: frames, mask, prior, pair graph and seed matches."""

    clip: Any
    cfg: SfmConfig
    requested: str
    reason: str
    device: str
    frames: list[np.ndarray]
    mask: np.ndarray
    prior: FocalPrior
    pairs: list
    matcher: Any
    graph: Any
    cache: Any
    seconds: dict[str, float]

    @property
    def need(self) -> int:
        """Registered frames a model needs to be kept."""
        return self.cfg.mapping.need(len(self.frames))


def seed_stage(clip_path: str | Path, cfg: SfmConfig, cache_dir: str | Path | None = None) -> SeedStage:
    """Load a clip, its FOV mask and focal prior, and seed-match its SfM pairs (cached in ``cache_dir``).

    The first half of :func:`~endomix.labels.sfm.pipeline.reconstruct_clip`;
    :func:`~endomix.labels.sfm.build.prefetch_seed` runs it alone to fill the cache of the next clip
    while this one is mapped (``build_sfm`` with ``pipeline``).
    """
    from endomix.ingest.clips import load_clip

    clip = load_clip(clip_path)
    requested = cfg.matching.matcher
    cfg, reason, device = resolve_seed(cfg)
    log.info("%s: seed matcher %s", clip.clip_id, reason)
    t0 = time.perf_counter()
    frames = [clip.read_frame(i) for i in range(clip.n_frames)]
    if len(frames) < cfg.mapping.min_registered:
        raise InputError(f"clip {clip.clip_id} has {len(frames)} frames; SfM needs at least "
                         f"{cfg.mapping.min_registered}")
    h, w = frames[0].shape[:2]
    if cfg.mask is not None:
        from endomix.ingest.fov import read_mask

        mask = read_mask(cfg.mask, w, h)
    else:
        mask = clip.fov_mask()
    if mask.shape != (h, w):
        raise InputError(f"clip {clip.clip_id}: fov_mask.png is {mask.shape[::-1]}, frames are {w}x{h}")
    parse_camera(cfg.intrinsics.camera, w, h)  # a bad --camera fails before the matching, not after it
    # before the cache is opened: its key is the seed that actually runs
    matching, probed = probe_seed(cfg.matching, frames, mask, cfg.mask_erode_px)
    if probed is not None:
        log.info("%s: %s", clip.clip_id, probed)
        cfg, reason = replace(cfg, matching=matching), f"{reason}; {probed}"
    prior = focal_prior(mask, cfg.intrinsics.fov_deg)
    pairs = seed_pairs(cfg, len(frames))
    matcher = make_matcher(cfg.matching, device, cfg.mask_erode_px, cfg.seed)
    cache = None
    if cache_dir is not None:
        from endomix.labels.sfm.seed_cache import open_cache

        cache = open_cache(cache_dir, cfg, clip, device)
    t1 = time.perf_counter()
    graph = match_clip(matcher, frames, [mask] * len(frames), pairs, cfg.matching.cell_px, cfg.mask_erode_px, cache)
    t2 = time.perf_counter()
    log.info("%s: %d pairs, %d matches", clip.clip_id, len(pairs), graph.num_matches)
    return SeedStage(clip, cfg, requested, reason, device, frames, mask, prior, pairs, matcher, graph, cache,
                     {"load": t1 - t0, "matching": t2 - t1})
