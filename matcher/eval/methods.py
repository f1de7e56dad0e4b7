"""The methods of one evaluation: EndoMatcher checkpoints and the baselines, in row order.

A method is any object with ``name``, ``dense`` and ``match(img0, img1, mask0, mask1) -> MatchResult``
(original pixels); dense ones also ``predict(img0, img1, mask0, mask1, xy0) -> (N, 2)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from endomix.errors import InputError
from endomix.geometry import scale_points
from matcher.eval.config import EvalConfig
from matcher.inference import (
    MatchConfig,
    MatchResult,
    descriptors,
    load_model,
    match_pair,
    model_input_size,
    predict_points,
    prepare_pair,
)


class EndoMatcherMethod:
    """EndoMatcher as an evaluation method: cycle-consistent matches, and point prediction for PCK."""

    dense = True

    def __init__(self, model: torch.nn.Module, cfg: MatchConfig, name: str):
        self.model = model
        self.cfg = cfg
        self.name = name
        self.input_size = model_input_size(model, cfg)

    def match(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray) -> MatchResult:
        """Matches in original pixels (no RANSAC)."""
        return match_pair(self.model, img0, img1, self.cfg, mask0, mask1)

    def predict(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray,
                xy0: np.ndarray) -> np.ndarray:
        """Predicted target (N, 2) in original pixels of image 1 for source points in image 0."""
        p = prepare_pair(self.model, img0, img1, self.cfg, mask0, mask1)
        d0, d1 = descriptors(self.model, p["im0"], p["im1"], self.cfg)
        src = scale_points(xy0, 1.0 / p["scale0"][0], 1.0 / p["scale0"][1]).astype(np.float32)
        with torch.inference_mode():
            pred = predict_points(d0, d1, src, p["mask1"], self.cfg)
        return scale_points(pred, *p["scale1"]).astype(np.float32)


def endomatcher_name(path: Path, taken: set[str]) -> str:
    """A short row name for a checkpoint: EndoMatcher (<file stem>), with the folder if needed."""
    name = f"EndoMatcher ({path.stem})"
    if name in taken:
        name = f"EndoMatcher ({path.parent.name}/{path.stem})"
    k = 2
    base = name
    while name in taken:
        name = f"{base} #{k}"
        k += 1
    return name


def build_methods(cfg: EvalConfig, checkpoints: Sequence[str | Path] = (), random_presets: Sequence[str] = (),
                  sift: bool = False, loftr: bool = False, loftr_weights: str | None = None,
                  loftr_random: bool = False, learned: Sequence[str] = ()) -> list[Any]:
    """The methods of one evaluation, in row order: checkpoints, random EndoMatchers, SIFT, LoFTR, then
    ``learned`` (``disk`` / ``aliked``: DISK or ALIKED + LightGlue)."""
    from matcher.eval.baselines import LightGlueBaseline, LoftrBaseline, SiftFlannMatcher

    methods: list[Any] = []
    taken: set[str] = set()
    mcfg = cfg.match_config()
    for ck in checkpoints:
        model, _ = load_model(ck, device=cfg.device)
        name = endomatcher_name(Path(ck), taken)
        taken.add(name)
        methods.append(EndoMatcherMethod(model, mcfg, name))
    for preset in random_presets:
        model, _ = load_model(preset=preset, random_weights=True, device=cfg.device, seed=cfg.seed)
        methods.append(EndoMatcherMethod(model, mcfg, f"EndoMatcher ({preset}, random)"))
    if sift:
        methods.append(SiftFlannMatcher(cfg.input_size, cfg.sift_ratio))
    if loftr:
        methods.append(LoftrBaseline(loftr_weights, loftr_random, cfg.input_size, cfg.device,
                                     cfg.loftr_min_conf, cfg.loftr_download, cfg.seed))
    for features in learned:
        methods.append(LightGlueBaseline(features, None, cfg.input_size, cfg.device))
    if not methods:
        raise InputError("no method to evaluate: pass --checkpoint CKPT (repeatable), --sift, --loftr, "
                         "--disk-lightglue and/or --aliked-lightglue")
    if cfg.identity:
        from matcher.eval.baselines import IdentityMatcher

        methods.append(IdentityMatcher(cfg.input_size, cfg.identity_stride))
    return methods
