"""Scoring: the metrics of exported matches (:mod:`matcher.eval.export`), per method, without matching.

:func:`score_export` walks the export's sources again for their ground truth (built with the scoring
config: thresholds, occlusion and label-field settings may differ from the export's) and fills one
:class:`Acc` per method. The pairing settings must equal the export's. PCK of dense methods is scored
on the labelled points and predictions stored at export.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from endomix.errors import InputError
from endomix.progress import progress
from matcher.eval.config import EvalConfig
from matcher.eval.export import INDEX, pairing
from matcher.eval.metrics import (
    coverage,
    estimate_homography,
    gap_bucket,
    homography_accuracy,
    keep_ratio,
    match_errors,
    pose_error,
    precision,
    shared_cells,
)
from matcher.eval.motion import predict_direction
from matcher.eval.sources import Source, TruthPair, motion_items, pair_key, sequence_pair_list, truth_pairs
from matcher.inference import MatchResult, ransac_inliers

log = logging.getLogger(__name__)


@dataclass
class Acc:
    """Per-method sums over one evaluation."""

    npt: list[int] = field(default_factory=list)
    ninl: list[int] = field(default_factory=list)
    kr: list[float] = field(default_factory=list)
    hea: list[dict[str, float]] = field(default_factory=list)
    mdpa: list[bool] = field(default_factory=list)
    pck: dict[str, np.ndarray] = field(default_factory=dict)  # domain -> [points, hits at each threshold]
    gt: list[dict[str, Any]] = field(default_factory=list)  # one record per ground-truth pair
    time_s: float = 0.0
    timed_pairs: int = 0
    timed_matches: int = 0
    details: dict[str, Any] = field(default_factory=dict)

    def add_pck(self, domain: str, err: np.ndarray, thresholds: Sequence[float]) -> None:
        e = err[np.isfinite(err)]
        row = np.array([len(e)] + [float((e <= t).sum()) for t in thresholds], np.float64)
        self.pck[domain] = self.pck.get(domain, np.zeros_like(row)) + row

    def pck_summary(self, thresholds: Sequence[float]) -> dict[str, dict[str, float]] | None:
        """Per domain and 'mean' (macro average over domains): PCK in percent and the point count."""
        out: dict[str, dict[str, float]] = {}
        for d, row in sorted(self.pck.items()):
            if row[0] > 0:
                out[d] = {**{f"pck@{t:g}": 100.0 * row[1 + j] / row[0] for j, t in enumerate(thresholds)},
                          "points": float(row[0])}
        if not out:
            return None
        keys = [f"pck@{t:g}" for t in thresholds]
        out["mean"] = {**{k: float(np.mean([r[k] for r in out.values()])) for k in keys},
                       "points": float(sum(r["points"] for r in out.values()))}
        return out


@dataclass
class Scored:
    """What scoring gives the report: per method its name, ``dense`` and :class:`Acc`; the data counts."""

    names: list[str]
    dense: list[bool]
    accs: list[Acc]
    data: dict[str, Any]
    sources: list[Source]
    has_hea: bool


class _Stored:
    """One method's exported matches."""

    def __init__(self, path: Path, name: str):
        self.name = name
        self.npz = np.load(path)

    def result(self, key: str) -> MatchResult:
        if f"{key}_xy0" not in self.npz:
            raise InputError(f"the export has no matches of pair {key} for {self.name}: it was made from other "
                             "sources or settings; export again")
        g = self.npz.get
        return MatchResult(self.npz[f"{key}_xy0"], self.npz[f"{key}_xy1"], self.npz[f"{key}_scores"],
                           g(f"{key}_inliers"), method=self.name)

    def get(self, key: str, what: str) -> np.ndarray | None:
        return self.npz.get(f"{key}_{what}")


def paper_counts(r: MatchResult, cfg: EvalConfig) -> tuple[int, int]:
    """N_pt and N_inlier of one pair's matches (fundamental-matrix RANSAC at ``ransac_threshold``)."""
    inl = ransac_inliers(r.xy0, r.xy1, "fundamental", cfg.ransac_threshold, cfg.ransac_confidence,
                         cfg.ransac_max_iters)
    return len(r), int(inl.sum())


def _score_truth(stored: _Stored, dense: bool, acc: Acc, tp: TruthPair, key: str, cfg: EvalConfig,
                 meta: dict[str, Any], shared: np.ndarray, png: Path | None) -> None:
    """Score one method's matches of one ground-truth pair: its record (and PCK, HEA) into ``acc``."""
    truth = tp.truth
    size = cfg.input_size
    r = stored.result(key)
    err = match_errors(truth, r.xy0, r.xy1, size)
    scored = np.isfinite(err)
    npt, ninl = paper_counts(r, cfg)
    acc.npt.append(npt)
    acc.ninl.append(ninl)
    acc.kr.append(keep_ratio(ninl, npt))
    rec = {**meta, "N_pt": npt, "N_inlier": ninl, "scored": int(scored.sum()),
           **precision(err, cfg.precision_thresholds),
           "correct": int((err[scored] <= cfg.correct_threshold).sum()),
           "coverage": coverage(truth, r.xy0, err, size, cfg.coverage_cell, cfg.correct_threshold, shared),
           "pose_error": (pose_error(truth, r.xy0, r.xy1, cfg.pose_ransac_threshold, cfg.pose_ransac_confidence)
                          if truth.has_pose else None)}
    acc.gt.append(rec)
    if truth.kind == "homography":  # HEA from the same matches
        H = estimate_homography(r.xy0, r.xy1, cfg.hea_ransac_threshold, cfg.ransac_max_iters, cfg.ransac_confidence)
        acc.hea.append(homography_accuracy(H, np.asarray(truth.H), truth.mask_s, cfg.hea_thresholds))
    # PCK: dense methods predict the labelled points; keypoint methods are scored at their own points.
    if dense:
        labels, pred = stored.get(key, "pck_labels"), stored.get(key, "pck_pred")
        if labels is not None and len(labels):
            h, w = truth.mask_t.shape
            d = (pred.astype(np.float64) - labels[:, 2:]) * np.array([size / w, size / h])
            acc.add_pck(meta["domain"], np.linalg.norm(d, axis=1), cfg.pck_thresholds)
    else:
        acc.add_pck(meta["domain"], err, cfg.pck_thresholds)
    if png is not None:
        from matcher.inference import draw_matches, save_png

        title = f"{stored.name}: {meta['pair']} (gap {meta['gap'] if meta['gap'] is not None else '-'})"
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in f"{stored.name}__{meta['pair']}")
        save_png(png / f"{safe}.png", draw_matches(tp.img_s, tp.img_t, r, cfg.png_max_lines, title, err,
                                                    cfg.correct_threshold))


def _score_sequence(si: int, folder: Path, stores: list[_Stored], accs: list[Acc], cfg: EvalConfig) -> None:
    pairs = sequence_pair_list(folder, cfg)
    for st, acc in zip(stores, accs, strict=True):
        npt, ninl = [], []
        for k in range(len(pairs)):
            n, i = paper_counts(st.result(pair_key(si, k)), cfg)
            npt.append(n)
            ninl.append(i)
        acc.npt += npt
        acc.ninl += ninl
        acc.kr += [keep_ratio(i, n) for i, n in zip(ninl, npt, strict=True)]
        acc.details.setdefault("sequences", {})[str(folder)] = {
            "pairs": len(pairs), "N_pt": float(np.mean(npt)), "N_inlier": float(np.mean(ninl)),
            "KR": float(np.mean([keep_ratio(i, n) for i, n in zip(ninl, npt, strict=True)])),
        }
        log.debug("%s on %s: %d pairs, N_pt %.1f", st.name, folder, len(pairs), np.mean(npt))


def _score_motion(si: int, label_file: Path, stores: list[_Stored], accs: list[Acc], cfg: EvalConfig) -> int:
    items = motion_items(label_file, cfg)
    for k, it in enumerate(progress(items, desc=f"mdpa {label_file.name}", total=len(items))):
        key = pair_key(si, k)
        for st, acc in zip(stores, accs, strict=True):
            r = st.result(key)
            w, h = (int(v) for v in st.get(key, "size0"))
            pred = predict_direction(r.xy0, r.xy1, (w, h), cfg.mdpa_min_matches, cfg.mdpa_ransac_threshold,
                                     cfg.mdpa_expansion_ratio)
            acc.mdpa.append(pred == it.direction)
            acc.details.setdefault("motion", []).append(
                {"a": str(it.frame_a), "b": str(it.frame_b), "label": it.direction, "predicted": pred})
            log.debug("%s: %s -> %s: %s (label %s)", st.name, it.frame_a.name, it.frame_b.name, pred,
                      it.direction)
    return len(items)


def read_index(export: str | Path) -> dict[str, Any]:
    """An export's ``index.json``."""
    p = Path(export) / INDEX
    if not p.is_file():
        raise InputError(f"{export} is not a match export (no {INDEX}); run the export first")
    return json.loads(p.read_text())


def score_export(export: str | Path, cfg: EvalConfig, png: str | Path | None = None) -> Scored:
    """Score every method of an export with ``cfg``; ``png``: draw the first ground-truth pairs there."""
    export = Path(export)
    index = read_index(export)
    if index["pairing"] != pairing(cfg):
        diff = sorted(k for k, v in pairing(cfg).items() if index["pairing"].get(k) != v)
        raise InputError(f"{export} was exported with other pairing settings ({', '.join(diff)}); score with "
                         "the export's settings or export again")
    sources = [Source(kind, Path(p)) for kind, p in index["sources"]]
    entries = index["methods"]
    stores = [_Stored(export / e["file"], e["name"]) for e in entries]
    dense = [bool(e["dense"]) for e in entries]
    accs = [Acc(time_s=e["time_s"], timed_pairs=e["timed_pairs"], timed_matches=e["timed_matches"]) for e in entries]
    png_dir = Path(png) if png is not None else None
    data: dict[str, Any] = {"sequences": [], "datasets": {}, "motion": {}, "depth": {}}
    has_hea = False
    for si, src in enumerate(sources):
        if src.kind == "sequence":
            _score_sequence(si, src.path, stores, accs, cfg)
            data["sequences"].append(str(src.path))
        elif src.kind in ("dataset", "depth"):
            counts: dict[str, int] = {}
            n = 0
            for tp in truth_pairs(src, cfg, counts):
                n += 1
                shared = shared_cells(tp.truth, cfg.input_size, cfg.coverage_cell)
                meta = {**tp.meta, "bucket": gap_bucket(tp.meta["gap"], cfg.gap_buckets),
                        "shared_cells": int(len(shared))}
                for st, d, acc in zip(stores, dense, accs, strict=True):
                    _score_truth(st, d, acc, tp, pair_key(si, tp.index), cfg, meta, shared,
                                 png_dir if (png_dir is not None and tp.draw) else None)
            if src.kind == "dataset":
                data["datasets"][str(src.path)] = counts
                has_hea |= counts["homography"] > 0
            else:
                data["depth"][str(src.path)] = n
        else:
            data["motion"][str(src.path)] = _score_motion(si, src.path, stores, accs, cfg)
    return Scored([e["name"] for e in entries], dense, accs, data, sources, has_hea)
