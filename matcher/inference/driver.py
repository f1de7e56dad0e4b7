"""The ``endomix match`` driver: match image pairs or sequences with EndoMatcher or a baseline."""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.geometry import ransac_inliers
from endomix.ingest.fov import read_mask
from endomix.paths import atomic_write
from matcher.inference.config import MatchConfig
from matcher.inference.images import fov_mask_for, read_image, sequence_images, sequence_pairs
from matcher.inference.pair import match_pair
from matcher.inference.results import MatchResult, draw_matches, save_matches, save_png

log = logging.getLogger(__name__)


def _match_baseline(method: Any, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray,
                    cfg: MatchConfig) -> MatchResult:
    """A baseline's matches (``method.match``, e.g. matcher.eval.baselines.LightGlueBaseline), RANSAC as configured."""
    r = method.match(img0, img1, mask0, mask1)
    if cfg.ransac:
        r.inliers = ransac_inliers(r.xy0, r.xy1, cfg.ransac_method, cfg.ransac_threshold, cfg.ransac_confidence,
                                   cfg.ransac_max_iters)
    return r


def match_files(model: Any, cfg: MatchConfig, images: list[Path] | None = None,
                sequence: Path | None = None, max_gap: int = 20, out: Path | None = None,
                out_format: str = "npz",
                png: Path | None = None, mask0: Path | None = None, mask1: Path | None = None,
                weights: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Match two image files, or every pair of a sequence folder; write matches and PNGs.

    ``model`` is an EndoMatcher, or a baseline method object with ``match(img0, img1, mask0, mask1)``.

    A pair writes ``out`` (.npz/.h5) and ``png`` as given. A sequence writes, per pair,
    ``out/<stem_a>__<stem_b>.<format>`` and ``png/<stem_a>__<stem_b>.png``, then ``out/summary.json``
    last. Returns one row per pair (source, target, N_keypoints, N_pt, N_inlier, seconds).
    """
    from endomix.progress import progress

    if sequence is not None:
        paths = sequence_images(sequence)
        pairs = sequence_pairs(len(paths), max_gap)
        if (mask0 or mask1):
            raise InputError("--mask0/--mask1 are for a pair; a sequence uses estimated FOV masks (--fov)")
        if out is not None and out.suffix:
            raise InputError(f"--out {out}: with --sequence, pass a folder (one file per pair is written)")
    else:
        paths = list(images or [])
        pairs = [(0, 1)]
    imgs = [read_image(p) for p in paths]
    given = ([read_mask(m, what=f"--mask{i}") if m else None for i, m in enumerate((mask0, mask1))]
             if sequence is None else [])
    masks = [fov_mask_for(im, given[i] if i < len(given) else None, cfg.fov) for i, im in enumerate(imgs)]
    rows = []
    for a, b in progress(pairs, desc="match", total=len(pairs)):
        t0 = time.perf_counter()
        r = (match_pair(model, imgs[a], imgs[b], cfg, masks[a], masks[b]) if isinstance(model, torch.nn.Module)
             else _match_baseline(model, imgs[a], imgs[b], masks[a], masks[b], cfg))
        dt = time.perf_counter() - t0
        extra = {"image0": str(paths[a]), "image1": str(paths[b]), "weights": weights or {}}
        stem = f"{paths[a].stem}__{paths[b].stem}"
        if out is not None:
            save_matches(out / f"{stem}.{out_format}" if sequence is not None else out, r, extra)
        if png is not None:
            w = weights or {}
            if isinstance(model, torch.nn.Module):
                src = Path(w["path"]).name if "path" in w else f"{w.get('preset', '?')}, random"
                name = f"EndoMatcher ({src})"
            else:
                name = getattr(model, "name", r.method)
            title = f"{name}: {paths[a].name} -> {paths[b].name}"
            save_png(png / f"{stem}.png" if sequence is not None else png,
                     draw_matches(imgs[a], imgs[b], r, title=title))
        rows.append({"source": paths[a].name, "target": paths[b].name,
                     "N_keypoints": r.stats.get("n_keypoints", 0),
                     "N_pt": len(r), "N_inlier": r.n_inlier if r.inliers is not None else "-", "seconds": dt})
        log.info("%s -> %s: %d keypoints, %d cycle-consistent matches%s", paths[a].name, paths[b].name,
                 r.stats.get("n_keypoints", 0), len(r),
                 f", {r.n_inlier} RANSAC inliers" if cfg.ransac else "")
    if sequence is not None and out is not None:
        out.mkdir(parents=True, exist_ok=True)
        summary = {"schema": "endomix.match_summary", "sequence": str(sequence), "max_gap": max_gap,
                   "config": to_dict(cfg), "weights": weights or {}, "pairs": rows}
        atomic_write(out / "summary.json", json.dumps(summary, indent=2, sort_keys=True, default=str),
                     out / f".summary.json.{os.getpid()}.tmp")
    return rows
