"""The runner behind `endomix eval`: export every method's matches, then score them.

:func:`evaluate` = :func:`~matcher.eval.export.export_matches` (each method matches each pair once,
into a file per method) then :func:`score` (metrics from those files only; scoring an export again
with other thresholds never matches again). The paper's matching metrics (Sec. IV-B, Tables II-III)
and those against ground truth:

Metrics, by what the data holds (definitions in docs/evaluation.md):

- unlabelled sequences: ``N_pt`` (matches a method returns), ``N_inlier`` (those that pass a
  fundamental-matrix RANSAC at ``ransac_threshold`` px, 5 by default), ``KR = N_inlier / N_pt`` in
  percent; each averaged over every pair up to ``max_gap`` frames apart (by position in the folder);
  KR is the mean of the per-pair ratios (0 for a pair without matches), as the paper's tables imply;
- labelled shards: PCK at 5, 10, 20 px (model-input pixels) for methods that can predict the match
  of any source point (EndoMatcher: the heatmap argmax); "n/a" for sparse methods;
- pairs with a ground-truth homography: HEA at 3 and 5 px, the share of the reference image's FOV
  pixels that the homography estimated from the matches sends within t px of where the true one does;
- motion-direction labels: MDPA, the share of pairs whose direction predicted from the matches
  (:func:`predict_direction`) equals the label;
- speed: FPS (pairs per second of matching) and FPS per 1K matches (FPS x N_pt / 1000);
- against ground truth (:mod:`matcher.eval.groundtruth`, :mod:`matcher.eval.metrics`), on every pair that has
  it (``--data`` shards with homographies or labels, ``--depth`` sequences with depth and poses):
  precision ``P@1/3/5`` (model-input px), ``correct@3``, ``coverage`` (cells of 16 px), ``unscored``
  (percent of matches without ground truth), relative pose ``AUC@5/10/20`` (LoFTR's definition), PCK
  for every method; per gap bucket as well. The ``identity`` row (x_t = x_s) is added by
  :func:`build_methods` unless ``EvalConfig.identity`` is false.

Python API (stable; ``endomix eval --json`` prints the same keys)::

    from matcher.eval import EvalConfig, build_methods, evaluate, score
    cfg = EvalConfig(input_size=384)                     # all fields: docs/evaluation.md
    methods = build_methods(cfg, checkpoints=["best.pt"], sift=True)   # + identity row
    rep = evaluate(methods, cfg, datasets=["data/bladder-sfm"], depth=["sim/bronchus9"],
                   sequences=[], motion=[], png=None)
    rep.rows      # one dict per method: "method", "pairs", "N_pt", "N_inlier", "KR", "P@1", "P@3", "P@5",
                  # "correct@3", "coverage", "unscored", "AUC@5", "AUC@10", "AUC@20", "PCK@5/10/20",
                  # "HEA@3/5", "MDPA", "FPS", "FPS/1K" (those the data allows, in rep.columns; None = n/a)
    rep.buckets   # one dict per method and gap bucket: "method", "gap" ("1-5", ..., "synthetic"),
                  # "gt_pairs", the ground-truth columns, "N_pt", "KR" (keys in rep.bucket_columns)
    rep.details[name]["pairs"]   # every ground-truth pair: source, pair, gap, bucket, kind, domain,
                                 # N_pt, N_inlier, scored, P@t, correct, coverage, pose_error (deg)
    rep.data["no_ground_truth"]  # the columns measured without ground truth
    rep = evaluate(methods, cfg, datasets=[...], export="matches/")   # keep the exported matches
    rep2 = score("matches/", replace(cfg, precision_thresholds=(2.0,)))  # re-score, no matching

A method is any object with ``name``, ``dense`` and ``match(img0, img1, mask0, mask1) -> MatchResult``
(original pixels); dense ones also ``predict(img0, img1, mask0, mask1, xy0) -> (N, 2)``.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from endomix.errors import InputError
from matcher.eval.config import EvalConfig
from matcher.eval.export import export_matches
from matcher.eval.report import EvalReport, build_report
from matcher.eval.score import score_export
from matcher.eval.sources import make_sources


def score(export: str | Path, cfg: EvalConfig, png: str | Path | None = None) -> EvalReport:
    """The report of an export (:func:`~matcher.eval.export.export_matches`) scored with ``cfg``: no matching."""
    return build_report(score_export(export, cfg, png), cfg)


def evaluate(methods: list[Any], cfg: EvalConfig, sequences: Sequence[str | Path] = (),
             datasets: Sequence[str | Path] = (), motion: Sequence[str | Path] = (),
             depth: Sequence[str | Path] = (), png: str | Path | None = None,
             export: str | Path | None = None) -> EvalReport:
    """Run every method on every data source and return the table (see the module docstring).

    The matches are exported to ``export`` (a temporary folder, removed afterwards, when None) and
    scored from there.
    """
    if not (sequences or datasets or motion or depth):
        raise InputError("nothing to evaluate on: pass --sequence DIR, --data DATASET, --depth DIR "
                         "and/or --motion LABELS")
    sources = make_sources(sequences, datasets, depth, motion)
    if export is not None:
        export_matches(methods, cfg, sources, export)
        return score(export, cfg, png)
    with tempfile.TemporaryDirectory(prefix="endomix-eval-") as tmp:
        export_matches(methods, cfg, sources, tmp)
        return score(tmp, cfg, png)
