"""EndoMatcher as build-sfm's seed matcher (``--matcher endomatcher``).

The CLI layer registers :func:`seed_matcher` under ``endomatcher`` at start-up
(``endomix.features.matchers.register_matcher``); importing this module registers it too, for library use.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from endomix.errors import InputError
from endomix.features.config import MatchingConfig
from endomix.features.matchers import register_matcher
from endomix.features.types import MatchResult as SfmMatchResult
from matcher.inference.config import MatchConfig
from matcher.inference.models import load_model, model_input_size
from matcher.inference.pair import match_pair

log = logging.getLogger(__name__)


class EndoMatcherSeedMatcher:
    """EndoMatcher as build-sfm's ``DenseMatcher``: ``match(img0, img1, mask0, mask1) -> MatchResult``.

    ``build-sfm --matcher endomatcher --weights CKPT`` constructs it with the checkpoint path. No
    RANSAC here (COLMAP verifies geometry itself) unless ``config`` asks for it.
    """

    name = "endomatcher"

    def __init__(self, checkpoint_path: str | Path, device: str = "auto", config: MatchConfig | None = None):
        self.model, self.info = load_model(checkpoint_path, device=device)
        self.cfg = config or MatchConfig()
        log.info("endomatcher seed matcher: %s on %s, input %d px, %s keypoints, %s", checkpoint_path,
                 self.info["device"], model_input_size(self.model, self.cfg), self.cfg.keypoints,
                 self.cfg.mode)

    def match(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray):
        """Match one pair; returns build-sfm's MatchResult (xy0, xy1, scores) in original pixels."""
        r = match_pair(self.model, img0, img1, self.cfg, mask0, mask1)
        keep = r.inlier_mask
        return SfmMatchResult(r.xy0[keep], r.xy1[keep], r.scores[keep])


def seed_matcher(cfg: MatchingConfig, device: str = "auto") -> EndoMatcherSeedMatcher:
    """build-sfm's factory for ``--matcher endomatcher``: the checkpoint is ``cfg.weights`` (the
    ``matching`` table), run on ``device`` (build-sfm's, resolved)."""
    if not cfg.weights:
        raise InputError("--matcher endomatcher needs --checkpoint PATH (a checkpoint from `endomix train`)")
    return EndoMatcherSeedMatcher(cfg.weights, device=device)


register_matcher("endomatcher", seed_matcher)
