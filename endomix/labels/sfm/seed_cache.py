"""The seed cache of build-sfm: one folder per clip (hloc's layout, ``endomix.features.cache``).

A clip's cache is valid for the settings that decide its seed matches (:func:`cache_key`: the
matcher's table, the pair graph where the matches depend on it, the device and the clip's bytes,
:func:`clip_sha256`); a cache written with another key is discarded and rebuilt. The key is computed
from the flat view of the config (``config.flat_dict``), the layout it had before it was nested, so
the caches of older builds stay valid. Caches are removed when their clip's shard is complete
(:func:`remove_caches`) unless the build keeps them.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from endomix.features.config import LIGHTGLUE_MATCHERS
from endomix.labels.sfm.config import SfmConfig, flat_dict


def clip_sha256(clip) -> str:
    """SHA-256 of a clip's ``clip.json``, FOV mask and first and last frames: a changed clip changes it."""
    h = hashlib.sha256((clip.path / "clip.json").read_bytes())
    for p in (clip.path / "fov_mask.png", clip.frame_path(0), clip.frame_path(clip.n_frames - 1)):
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def cache_key(cfg: SfmConfig, clip, device: str) -> dict[str, Any]:
    """What decides a clip's seed matches: the matcher's settings, the device and the clip's bytes."""
    m = cfg.matching
    prefixes = {"sift": ("sift_",), "loftr": ("loftr_",), "endomatcher": ("endomatcher",)}.get(
        m.matcher, ("sift_", "lightglue_", "hybrid_") if "+" in m.matcher else ("lightglue_",))
    fields = {k: v for k, v in flat_dict(cfg).items() if k.startswith(prefixes)}
    if m.matcher not in LIGHTGLUE_MATCHERS:
        # merged dense keypoints depend on the whole pair graph (LightGlue caches per pair instead)
        fields.update(window=cfg.pairs.window, long_gaps=list(cfg.pairs.long_gaps), max_gap=cfg.labels.max_gap,
                      cell_px=m.cell_px)
    return {"matcher": m.matcher, "weights": m.weights, "mask_erode_px": cfg.mask_erode_px,
            "device": device, "clip": clip.clip_id, "clip_sha256": clip_sha256(clip), **fields}


def open_cache(folder: str | Path, cfg: SfmConfig, clip, device: str):
    """The clip's :class:`~endomix.features.cache.FeatureCache` in ``folder`` under its :func:`cache_key`."""
    from endomix.features.cache import FeatureCache

    return FeatureCache(folder, cache_key(cfg, clip, device))


def remove_caches(root: Path, clip_ids: list[str]) -> None:
    """Remove the seed caches of these clips under ``root`` (their shards are complete)."""
    from endomix.features.cache import remove

    for cid in clip_ids:
        remove(root / cid)
