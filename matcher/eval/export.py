"""Export: run every method on every pair once and write its matches to a file (glue-factory's
export-then-evaluate).

``out/index.json`` lists the sources, the pairing settings (:data:`~matcher.eval.sources.PAIRING_FIELDS`)
and per method its name, ``dense``, match timings and file; ``out/method<k>.npz`` holds, per pair key
(``s<source>p<pair>``), ``<key>_xy0``, ``<key>_xy1``, ``<key>_scores`` (original pixels), ``<key>_inliers``
where the method ran RANSAC, ``<key>_size0`` (width, height of image 0) and, for dense methods on pairs
with ground truth, ``<key>_pck_labels`` (M, 4) with ``<key>_pck_pred`` (M, 2): the method's
prediction of the labelled points. Scoring (:mod:`matcher.eval.score`) reads only these files, so
scoring again with other thresholds never matches again.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from endomix.config import to_dict
from endomix.progress import progress
from matcher.eval.config import EvalConfig
from matcher.eval.sources import (
    PAIRING_FIELDS,
    Source,
    load_sequence,
    motion_items,
    pair_key,
    pck_labels,
    truth_pairs,
)
from matcher.inference import MatchResult, fov_mask_for, read_image

INDEX = "index.json"


class Timer:
    """Times every match call of one method (the warm-up excluded)."""

    def __init__(self, method: Any, warmup: bool):
        self.method, self.warm = method, not warmup
        self.time_s = 0.0
        self.pairs = 0
        self.matches = 0

    def __call__(self, img0, img1, mask0, mask1) -> MatchResult:
        if not self.warm:
            self.method.match(img0, img1, mask0, mask1)
            self.warm = True
        t0 = time.perf_counter()
        r = self.method.match(img0, img1, mask0, mask1)
        self.time_s += time.perf_counter() - t0
        self.pairs += 1
        self.matches += len(r)
        return r


def _put(store: dict[str, np.ndarray], key: str, r: Any, img0: np.ndarray) -> None:
    store[f"{key}_xy0"] = np.asarray(r.xy0).reshape(-1, 2)
    store[f"{key}_xy1"] = np.asarray(r.xy1).reshape(-1, 2)
    store[f"{key}_scores"] = np.asarray(r.scores)
    store[f"{key}_size0"] = np.array([img0.shape[1], img0.shape[0]], np.int64)
    if getattr(r, "inliers", None) is not None:
        store[f"{key}_inliers"] = np.asarray(r.inliers, bool)


def pairing(cfg: EvalConfig) -> dict[str, Any]:
    """The settings an export was made with that decide its pairs (JSON-ready)."""
    d = to_dict(cfg)
    return json.loads(json.dumps({k: d[k] for k in PAIRING_FIELDS}, default=list))


def export_matches(methods: list[Any], cfg: EvalConfig, sources: list[Source], out: str | Path) -> Path:
    """Match every pair of ``sources`` with every method; write ``out/index.json`` and one .npz per method."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stores: list[dict[str, np.ndarray]] = [{} for _ in methods]
    timers = [Timer(m, cfg.warmup) for m in methods]
    for si, src in enumerate(sources):
        if src.kind == "sequence":
            imgs, masks, pairs = load_sequence(src.path, cfg)
            for m, timer, st in zip(methods, timers, stores, strict=True):
                for k, (a, b) in enumerate(progress(pairs, desc=f"{m.name} {src.path.name}", total=len(pairs))):
                    _put(st, pair_key(si, k), timer(imgs[a], imgs[b], masks[a], masks[b]), imgs[a])
        elif src.kind in ("dataset", "depth"):
            for tp in truth_pairs(src, cfg, {}):
                truth, key = tp.truth, pair_key(si, tp.index)
                labels = pck_labels(truth, cfg)
                for m, timer, st in zip(methods, timers, stores, strict=True):
                    _put(st, key, timer(tp.img_s, tp.img_t, truth.mask_s, truth.mask_t), tp.img_s)
                    if getattr(m, "dense", False) and len(labels):
                        st[f"{key}_pck_labels"] = labels
                        st[f"{key}_pck_pred"] = np.asarray(
                            m.predict(tp.img_s, tp.img_t, truth.mask_s, truth.mask_t, labels[:, :2]))
        elif src.kind == "motion":
            items = motion_items(src.path, cfg)
            for k, it in enumerate(progress(items, desc=f"mdpa {src.path.name}", total=len(items))):
                a, b = read_image(it.frame_a), read_image(it.frame_b)
                ma, mb = fov_mask_for(a, None, cfg.fov), fov_mask_for(b, None, cfg.fov)
                for timer, st in zip(timers, stores, strict=True):
                    _put(st, pair_key(si, k), timer(a, b, ma, mb), a)
        else:
            raise ValueError(f"unknown source kind {src.kind!r}")
    entries = []
    for k, (m, timer, st) in enumerate(zip(methods, timers, stores, strict=True)):
        name = f"method{k}.npz"
        tmp = out / f".{name}.{os.getpid()}.tmp.npz"
        np.savez(tmp, **st)
        tmp.replace(out / name)
        entries.append({"name": m.name, "dense": bool(getattr(m, "dense", False)), "file": name,
                        "time_s": timer.time_s, "timed_pairs": timer.pairs, "timed_matches": timer.matches})
    index = {"schema": "endomix.eval_export", "schema_version": 1, "pairing": pairing(cfg),
             "sources": [[s.kind, str(s.path)] for s in sources], "methods": entries}
    tmp = out / f".{INDEX}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(index, indent=1))
    tmp.replace(out / INDEX)
    return out
