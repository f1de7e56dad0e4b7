"""The paper's matching metrics (Sec. IV-B, Tables II-III) and the runner behind `endomix eval`.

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

    from matcher.eval import EvalConfig, build_methods, evaluate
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

A method is any object with ``name``, ``dense`` and ``match(img0, img1, mask0, mask1) -> MatchResult``
(original pixels); dense ones also ``predict(img0, img1, mask0, mask1, xy0) -> (N, 2)``.
"""

from __future__ import annotations

import csv
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.geometry import scale_points
from endomix.progress import progress
from matcher.inference import (
    MatchConfig,
    MatchResult,
    descriptors,
    fov_mask_for,
    load_model,
    match_pair,
    model_input_size,
    predict_points,
    prepare_pair,
    ransac_inliers,
    read_image,
    sequence_images,
    sequence_pairs,
)

log = logging.getLogger(__name__)

DIRECTIONS = ("forward", "backward", "left", "right", "up", "down")
MOTION_SCHEMA = "endomix.motion"


@dataclass(frozen=True)
class EvalConfig:
    """Settings of `endomix eval` (TOML table ``[eval]``); ``match`` is EndoMatcher's own."""

    input_size: int = 384  # every method matches both images resized to this square
    max_gap: int = 20  # sequence pairs: every (i, j) with 0 < j - i <= max_gap, by position
    max_pairs: int = 0  # per sequence / dataset / label file, an evenly spaced subset; 0 = all
    ransac_threshold: float = 5.0  # px in the original images, for N_inlier
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 10000
    pck_thresholds: tuple[float, ...] = (5.0, 10.0, 20.0)
    pck_max_points: int = 500  # labelled points per pair used for PCK (evenly spaced); 0 = all
    hea_thresholds: tuple[float, ...] = (3.0, 5.0)
    hea_ransac_threshold: float = 3.0  # cv2.findHomography's RANSAC threshold (px) for the estimate
    mdpa_min_matches: int = 8
    mdpa_ransac_threshold: float = 5.0
    mdpa_expansion_ratio: float = 1.0  # expansion wins when its rim displacement > ratio x translation
    sift_ratio: float = 0.8
    loftr_min_conf: float = 0.2
    loftr_download: bool = False  # try kornia's download when no local LoFTR file is found
    fov: Literal["auto", "none"] = "auto"  # sequences and motion clips: estimated FOV mask, or none
    warmup: bool = True  # one untimed match per method before timing
    device: str = "auto"
    seed: int = 0
    # Metrics against ground truth (matcher.eval.metrics; docs/evaluation.md).
    precision_thresholds: tuple[float, ...] = (1.0, 3.0, 5.0)  # model-input px
    correct_threshold: float = 3.0  # correct@3 and coverage
    coverage_cell: float = 16.0  # model-input px (a 24 x 24 grid at 384)
    pose_thresholds: tuple[float, ...] = (5.0, 10.0, 20.0)  # degrees
    pose_ransac_threshold: float = 1.0  # px in the original images, for cv2.findEssentialMat
    pose_ransac_confidence: float = 0.99999  # LoFTR's
    gap_buckets: tuple[tuple[int, int], ...] = ((1, 5), (6, 10), (11, 20), (21, 40))
    depth_format: str = "generic"  # reader of --depth folders (simulate writes generic)
    depth_pairs_per_bucket: int = 8  # --depth: evenly spaced pairs per gap bucket per sequence; 0 = all
    depth_rel_threshold: float = 0.02  # --depth: occlusion check (relative depth disagreement), as build-depth
    label_max_edge: float = 32.0  # model-input px: longest Delaunay edge the label field is trusted over
    identity: bool = True  # the identity row (x_t = x_s) in every table
    identity_stride: int = 8
    png_pairs: int = 2  # --png: this many pairs per source and method
    png_max_lines: int = 300
    match: MatchConfig = field(default_factory=MatchConfig)

    def validate(self) -> None:
        """Reject settings that cannot work."""
        if self.input_size < 32 or self.input_size % 32:
            raise InputError(f"input_size must be a multiple of 32 (e.g. 384), got {self.input_size}")
        if self.max_gap < 1 or self.max_pairs < 0 or self.pck_max_points < 0:
            raise InputError("max_gap must be >= 1; max_pairs and pck_max_points >= 0")
        if self.ransac_threshold <= 0 or self.hea_ransac_threshold <= 0 or self.pose_ransac_threshold <= 0:
            raise InputError("RANSAC thresholds must be > 0 px")
        for lo, hi in self.gap_buckets:
            if not 1 <= lo <= hi:
                raise InputError(f"gap bucket [{lo}, {hi}]: need 1 <= low <= high (frames)")
        if self.coverage_cell <= 0 or self.label_max_edge <= 0 or self.identity_stride < 1:
            raise InputError("coverage_cell and label_max_edge must be > 0 px, identity_stride >= 1")

    def __post_init__(self) -> None:
        self.validate()

    def match_config(self) -> MatchConfig:
        """EndoMatcher's config at the evaluation size, without its own RANSAC (eval runs it)."""
        return replace(self.match, input_size=self.input_size, ransac=False, device=self.device)


# ----------------------------------------------------------------------------------------------
# Metrics on constructed inputs (pure functions)
# ----------------------------------------------------------------------------------------------


def keep_ratio(n_inlier: int, n_pt: int) -> float:
    """KR in percent: 100 * N_inlier / N_pt (0 when there is no match)."""
    return 100.0 * n_inlier / n_pt if n_pt > 0 else 0.0


def project_h(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to (N, 2) points; points sent to infinity come back as inf."""
    p = np.asarray(xy, np.float64) @ H[:, :2].T + H[:, 2]
    w = p[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = p[:, :2] / w
    out[~np.isfinite(out).all(axis=1) | (np.abs(w[:, 0]) < 1e-12)] = np.inf
    return out


def homography_accuracy(H_est: np.ndarray | None, H_true: np.ndarray, mask: np.ndarray,
                        thresholds: Sequence[float] = (3.0, 5.0)) -> dict[str, float]:
    """HEA@t in percent: share of the reference image's FOV pixels (``mask`` true) whose projection by
    ``H_est`` lies within t px of their projection by ``H_true``. A missing estimate scores 0."""
    if H_est is None:
        return {f"HEA@{t:g}": 0.0 for t in thresholds}
    ys, xs = np.nonzero(np.asarray(mask, bool))
    if len(xs) == 0:
        raise InputError("HEA needs a non-empty FOV mask of the reference image")
    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    err = np.linalg.norm(project_h(H_est, pts) - project_h(H_true, pts), axis=1)
    err[~np.isfinite(err)] = np.inf
    return {f"HEA@{t:g}": 100.0 * float(np.mean(err <= t)) for t in thresholds}


def estimate_homography(xy0: np.ndarray, xy1: np.ndarray, threshold: float = 3.0, max_iters: int = 10000,
                        confidence: float = 0.999) -> np.ndarray | None:
    """cv2.findHomography with RANSAC on the matches; None with fewer than 4 or on failure."""
    if len(xy0) < 4:
        return None
    H, _ = cv2.findHomography(np.asarray(xy0, np.float64), np.asarray(xy1, np.float64), cv2.RANSAC, threshold,
                              maxIters=max_iters, confidence=confidence)
    if H is None or not np.all(np.isfinite(H)):
        return None
    return H


def motion_figures(xy0: np.ndarray, xy1: np.ndarray, size: tuple[int, int], ransac_threshold: float = 5.0
                   ) -> dict[str, float] | None:
    """Scale and centre translation of a robust similarity fit (frame a -> frame b).

    ``cv2.estimateAffinePartial2D`` (rotation, uniform scale, translation; RANSAC) on the matches;
    ``scale`` is its scale factor, ``tx, ty`` the displacement of the image centre (px), ``expansion``
    the displacement the scale alone gives at the FOV rim: ``(scale - 1) * min(W, H) / 2``.
    None when the fit fails.
    """
    if len(xy0) < 3:
        return None
    A, _ = cv2.estimateAffinePartial2D(np.asarray(xy0, np.float64), np.asarray(xy1, np.float64),
                                       method=cv2.RANSAC, ransacReprojThreshold=ransac_threshold,
                                       maxIters=2000, confidence=0.99)
    if A is None or not np.all(np.isfinite(A)):
        return None
    w, h = size
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    s = float(np.sqrt(abs(np.linalg.det(A[:, :2]))))
    d = A[:, :2] @ c + A[:, 2] - c
    return {"scale": s, "tx": float(d[0]), "ty": float(d[1]), "expansion": (s - 1.0) * min(w, h) / 2.0}


def direction_from_figures(fig: dict[str, float], expansion_ratio: float = 1.0) -> str:
    """The camera's motion direction from :func:`motion_figures`.

    Expansion (scale > 1) means the camera moved forward, contraction backward, when the rim
    displacement from the scale exceeds ``expansion_ratio`` times the centre translation. Otherwise
    the dominant translation decides, opposite to the image content: content moving right (tx > 0)
    means the camera moved left; content moving down (ty > 0, y points down) means it moved up.
    """
    e, tx, ty = fig["expansion"], fig["tx"], fig["ty"]
    if abs(e) > expansion_ratio * float(np.hypot(tx, ty)):
        return "forward" if e > 0 else "backward"
    if abs(tx) >= abs(ty):
        return "left" if tx > 0 else "right"
    return "up" if ty > 0 else "down"


def predict_direction(xy0: np.ndarray, xy1: np.ndarray, size: tuple[int, int], min_matches: int = 8,
                      ransac_threshold: float = 5.0, expansion_ratio: float = 1.0) -> str | None:
    """The camera motion direction (one of :data:`DIRECTIONS`) from matches, or None (too few)."""
    if len(xy0) < min_matches:
        return None
    fig = motion_figures(xy0, xy1, size, ransac_threshold)
    return None if fig is None else direction_from_figures(fig, expansion_ratio)


# ----------------------------------------------------------------------------------------------
# Motion-direction labels
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MotionItem:
    """One labelled pair: two frames of a clip and the camera's motion direction from a to b."""

    clip: Path
    frame_a: Path
    frame_b: Path
    direction: str


def _frame_path(clip: Path, ref: Any, frames: list[Path] | None) -> tuple[Path, list[Path] | None]:
    if isinstance(ref, int) or (isinstance(ref, str) and ref.strip().lstrip("-").isdigit()):
        frames = frames if frames is not None else sequence_images(clip)
        i = int(ref)
        if not 0 <= i < len(frames):
            raise InputError(f"frame index {i} out of range for {clip} ({len(frames)} frames)")
        return frames[i], frames
    for base in (clip, clip / "frames"):
        p = base / str(ref)
        if p.is_file():
            return p, frames
    raise InputError(f"frame {ref!r} not found in {clip}")


def load_motion_labels(path: str | Path) -> list[MotionItem]:
    """Read a motion-direction label file (JSON or CSV; format in docs/evaluation.md).

    Clip folders are relative to the label file's folder; frames are indices into the clip's images
    in natural order, or file names.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"motion label file {p} not found")
    if p.suffix.lower() == ".json":
        try:
            obj = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{p} is not valid JSON ({exc})") from None
        if not isinstance(obj, dict) or obj.get("schema") != MOTION_SCHEMA or "items" not in obj:
            raise InputError(f"{p}: expected {{\"schema\": \"{MOTION_SCHEMA}\", \"items\": [...]}}")
        rows = obj["items"]
    elif p.suffix.lower() == ".csv":
        with open(p, newline="") as fh:
            rows = list(csv.DictReader(fh))
    else:
        raise InputError(f"{p}: motion labels must be a .json or .csv file")
    items, cache = [], {}
    for k, row in enumerate(rows):
        try:
            clip, fa, fb = row["clip"], row["frame_a"], row["frame_b"]
            d = str(row["direction"]).strip().lower()
        except (KeyError, TypeError):
            raise InputError(f"{p}: item {k} needs clip, frame_a, frame_b and direction") from None
        if d not in DIRECTIONS:
            raise InputError(f"{p}: item {k} has direction {d!r}; use one of {', '.join(DIRECTIONS)}")
        cdir = (p.parent / str(clip)).resolve() if not Path(str(clip)).is_absolute() else Path(str(clip))
        if not cdir.is_dir():
            raise InputError(f"{p}: item {k}: clip folder {cdir} not found")
        a, frames = _frame_path(cdir, fa, cache.get(cdir))
        b, frames = _frame_path(cdir, fb, frames)
        if frames is not None:
            cache[cdir] = frames
        items.append(MotionItem(cdir, a, b, d))
    if not items:
        raise InputError(f"{p} lists no labelled pairs")
    return items


# ----------------------------------------------------------------------------------------------
# Methods
# ----------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------
# The runner
# ----------------------------------------------------------------------------------------------


@dataclass
class _Acc:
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


def _subset(n: int, max_n: int) -> np.ndarray:
    """Indices of an evenly spaced subset of size max_n (all when max_n is 0 or >= n)."""
    if max_n <= 0 or max_n >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_n).round().astype(np.int64))


class _Timer:
    """Times every match call of one method (the warm-up excluded)."""

    def __init__(self, method: Any, acc: _Acc, warmup: bool):
        self.method, self.acc, self.warm = method, acc, not warmup

    def __call__(self, img0, img1, mask0, mask1) -> MatchResult:
        if not self.warm:
            self.method.match(img0, img1, mask0, mask1)
            self.warm = True
        t0 = time.perf_counter()
        r = self.method.match(img0, img1, mask0, mask1)
        self.acc.time_s += time.perf_counter() - t0
        self.acc.timed_pairs += 1
        self.acc.timed_matches += len(r)
        return r


def gap_bucket(gap: int | None, buckets: Sequence[tuple[int, int]]) -> str:
    """The bucket label of a frame gap: "1-5", ...; "synthetic" without a gap; "other" outside all."""
    if gap is None:
        return "synthetic"
    for lo, hi in buckets:
        if lo <= abs(gap) <= hi:
            return f"{lo}-{hi}"
    return "other"


def _paper_counts(r: MatchResult, cfg: EvalConfig) -> tuple[int, int]:
    inl = ransac_inliers(r.xy0, r.xy1, "fundamental", cfg.ransac_threshold, cfg.ransac_confidence,
                         cfg.ransac_max_iters)
    return len(r), int(inl.sum())


def _score_truth(m: Any, timer: _Timer, acc: _Acc, truth: Any, img0: np.ndarray, img1: np.ndarray,
                 cfg: EvalConfig, meta: dict[str, Any], shared: np.ndarray, labels: np.ndarray,
                 png: Path | None) -> None:
    """Match one ground-truth pair with one method and add its record (and PCK) to ``acc``."""
    from matcher.eval.metrics import coverage, match_errors, pose_error, precision

    size = cfg.input_size
    r = timer(img0, img1, truth.mask_s, truth.mask_t)
    err = match_errors(truth, r.xy0, r.xy1, size)
    scored = np.isfinite(err)
    npt, ninl = _paper_counts(r, cfg)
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
    if getattr(m, "dense", False):
        if len(labels):
            pred = m.predict(img0, img1, truth.mask_s, truth.mask_t, labels[:, :2])
            h, w = truth.mask_t.shape
            d = (pred.astype(np.float64) - labels[:, 2:]) * np.array([size / w, size / h])
            acc.add_pck(meta["domain"], np.linalg.norm(d, axis=1), cfg.pck_thresholds)
    else:
        acc.add_pck(meta["domain"], err, cfg.pck_thresholds)
    if png is not None:
        from matcher.inference import draw_matches, save_png

        title = f"{m.name}: {meta['pair']} (gap {meta['gap'] if meta['gap'] is not None else '-'})"
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in f"{m.name}__{meta['pair']}")
        save_png(png / f"{safe}.png", draw_matches(img0, img1, r, cfg.png_max_lines, title, err,
                                                    cfg.correct_threshold))


def _eval_truth_pair(truth: Any, img0: np.ndarray, img1: np.ndarray, meta: dict[str, Any], methods: list[Any],
                     timers: list[_Timer], accs: list[_Acc], cfg: EvalConfig, png: Path | None) -> None:
    from matcher.eval.metrics import shared_cells

    h, w = truth.mask_s.shape
    shared = shared_cells(truth, cfg.input_size, cfg.coverage_cell)
    labels = truth.label_points(cfg.pck_max_points, 4.0 * min(w, h) / cfg.input_size)
    meta = {**meta, "bucket": gap_bucket(meta["gap"], cfg.gap_buckets), "shared_cells": int(len(shared))}
    for m, timer, acc in zip(methods, timers, accs, strict=True):
        _score_truth(m, timer, acc, truth, img0, img1, cfg, meta, shared, labels, png)


def _eval_sequence(folder: Path, methods: list[Any], timers: list[_Timer], accs: list[_Acc], cfg: EvalConfig
                   ) -> None:
    paths = sequence_images(folder)
    imgs = [read_image(p) for p in paths]
    masks = [fov_mask_for(im, None, cfg.fov) for im in imgs]
    pairs = sequence_pairs(len(paths), cfg.max_gap)
    pairs = [pairs[i] for i in _subset(len(pairs), cfg.max_pairs)]
    for mi, (m, timer, acc) in enumerate(zip(methods, timers, accs, strict=True)):
        npt, ninl = [], []
        for a, b in progress(pairs, desc=f"{m.name} {folder.name}", total=len(pairs)):
            n, k = _paper_counts(timer(imgs[a], imgs[b], masks[a], masks[b]), cfg)
            npt.append(n)
            ninl.append(k)
        acc.npt += npt
        acc.ninl += ninl
        acc.kr += [keep_ratio(i, n) for i, n in zip(ninl, npt, strict=True)]
        acc.details.setdefault("sequences", {})[str(folder)] = {
            "pairs": len(pairs), "N_pt": float(np.mean(npt)), "N_inlier": float(np.mean(ninl)),
            "KR": float(np.mean([keep_ratio(i, n) for i, n in zip(ninl, npt, strict=True)])),
        }
        log.debug("%s on %s: %d pairs, N_pt %.1f", methods[mi].name, folder, len(pairs), np.mean(npt))


def _shard_truth(s: Any, cfg: EvalConfig) -> Any:
    """The ground truth of one shard pair: its homography, else its label field (None: no labels)."""
    from endomix.geometry import relative_pose
    from matcher.eval.groundtruth import PairTruth

    h, w = s.mask_s.shape
    pose = {}
    if s.K_s is not None and s.K_t is not None and s.pose_s is not None and s.pose_t is not None:
        pose = {"K_s": np.asarray(s.K_s), "K_t": np.asarray(s.K_t),
                "T_ts": relative_pose(np.asarray(s.pose_s), np.asarray(s.pose_t))}
    gap = None
    if s.label_type != "synthetic":
        gap = (s.frame_ids[1] - s.frame_ids[0]) if s.frame_ids is not None else s.frames[1] - s.frames[0]
    common = {"mask_s": s.mask_s, "mask_t": s.mask_t, "corr": s.corr if len(s.corr) else None, "frame_gap": gap,
              "max_edge": cfg.label_max_edge * min(w, h) / cfg.input_size, **pose}
    if s.homography is not None:
        return PairTruth("homography", H=np.asarray(s.homography), **common)
    if len(s.corr) >= 3:
        return PairTruth("labels", **common)
    return None


def _eval_dataset(dataset: Path, methods: list[Any], timers: list[_Timer], accs: list[_Acc], cfg: EvalConfig,
                  png: Path | None) -> dict[str, int]:
    from endomix.shards import ShardDataset

    ds = ShardDataset(dataset)
    try:
        idx = _subset(len(ds), cfg.max_pairs)
        counts = {"pairs": len(idx), "labelled": 0, "homography": 0, "pose": 0}
        for k, i in enumerate(progress(idx, desc=f"eval {dataset.name}", total=len(idx))):
            s = ds[int(i)]
            counts["labelled"] += int(len(s.corr) > 0)
            counts["homography"] += int(s.homography is not None)
            truth = _shard_truth(s, cfg)
            if truth is None:
                continue
            counts["pose"] += int(truth.has_pose)
            meta = {"source": str(dataset), "pair": f"{s.clip_id}:{s.frames[0]}-{s.frames[1]}",
                    "gap": truth.frame_gap, "kind": truth.kind, "domain": s.domain}
            _eval_truth_pair(truth, s.image_s, s.image_t, meta, methods, timers, accs, cfg,
                             png if (png is not None and k < cfg.png_pairs) else None)
    finally:
        ds.close()
    return counts


def depth_pairs(n_frames: int, cfg: EvalConfig) -> list[tuple[int, int]]:
    """Pairs (s, t) of a depth sequence: per gap bucket, ``depth_pairs_per_bucket`` evenly spaced ones."""
    out: list[tuple[int, int]] = []
    for lo, hi in cfg.gap_buckets:
        cand = [(a, b) for a in range(n_frames) for b in range(a + lo, min(n_frames, a + hi + 1))]
        out += [cand[i] for i in _subset(len(cand), cfg.depth_pairs_per_bucket)]
    return out


def _eval_depth(folder: Path, methods: list[Any], timers: list[_Timer], accs: list[_Acc], cfg: EvalConfig,
                png: Path | None) -> int:
    from endomix.geometry import relative_pose
    from endomix.labels.readers import get_reader
    from matcher.eval.groundtruth import PairTruth

    seq = get_reader(cfg.depth_format)(Path(folder))
    pairs = depth_pairs(seq.n_frames, cfg)
    if not pairs:
        raise InputError(f"{folder}: {seq.n_frames} frames give no pair in the gap buckets {cfg.gap_buckets}")
    frames: dict[int, np.ndarray] = {}
    depths: dict[int, np.ndarray] = {}

    def get(i: int) -> tuple[np.ndarray, np.ndarray]:
        if i not in frames:
            frames[i] = seq.read_frame(i)
            depths[i] = np.asarray(seq.read_depth(i), np.float64)
        return frames[i], depths[i]

    shown: dict[str, int] = {}
    for s, t in progress(pairs, desc=f"eval {Path(folder).name}", total=len(pairs)):
        (im_s, d_s), (im_t, d_t) = get(s), get(t)
        truth = PairTruth("depth", mask_s=seq.fov_mask, mask_t=seq.fov_mask, depth_s=d_s, depth_t=d_t,
                          K_s=seq.K, K_t=seq.K, T_ts=relative_pose(seq.cam_from_world[s], seq.cam_from_world[t]),
                          frame_gap=t - s, rel_threshold=cfg.depth_rel_threshold)
        bucket = gap_bucket(t - s, cfg.gap_buckets)
        shown[bucket] = shown.get(bucket, 0) + 1
        meta = {"source": str(folder), "pair": f"{seq.name}:{s}-{t}", "gap": t - s, "kind": "depth",
                "domain": f"depth:{seq.name}"}
        _eval_truth_pair(truth, im_s, im_t, meta, methods, timers, accs, cfg,
                         png if (png is not None and shown[bucket] <= cfg.png_pairs) else None)
    return len(pairs)


def _eval_motion(label_file: Path, methods: list[Any], timers: list[_Timer], accs: list[_Acc], cfg: EvalConfig
                 ) -> int:
    items = load_motion_labels(label_file)
    items = [items[i] for i in _subset(len(items), cfg.max_pairs)]
    for it in progress(items, desc=f"mdpa {label_file.name}", total=len(items)):
        a, b = read_image(it.frame_a), read_image(it.frame_b)
        ma, mb = fov_mask_for(a, None, cfg.fov), fov_mask_for(b, None, cfg.fov)
        for m, timer, acc in zip(methods, timers, accs, strict=True):
            r = timer(a, b, ma, mb)
            pred = predict_direction(r.xy0, r.xy1, (a.shape[1], a.shape[0]), cfg.mdpa_min_matches,
                                     cfg.mdpa_ransac_threshold, cfg.mdpa_expansion_ratio)
            acc.mdpa.append(pred == it.direction)
            acc.details.setdefault("motion", []).append(
                {"a": str(it.frame_a), "b": str(it.frame_b), "label": it.direction, "predicted": pred})
            log.debug("%s: %s -> %s: %s (label %s)", m.name, it.frame_a.name, it.frame_b.name, pred,
                      it.direction)
    return len(items)


def gt_summary(records: Sequence[dict[str, Any]], cfg: EvalConfig) -> dict[str, Any]:
    """Ground-truth metrics over pair records: precision, correct@t, coverage, unscored share, pose AUC."""
    from matcher.eval.metrics import pose_auc

    out: dict[str, Any] = {"gt_pairs": len(records)}
    for t in cfg.precision_thresholds:
        out[f"P@{t:g}"] = float(np.mean([r[f"P@{t:g}"] for r in records])) if records else None
    out[f"correct@{cfg.correct_threshold:g}"] = float(np.mean([r["correct"] for r in records])) if records else None
    cov = [r["coverage"] for r in records if r["coverage"] is not None]
    out["coverage"] = float(np.mean(cov)) if cov else None
    n_all = sum(r["N_pt"] for r in records)
    out["unscored"] = 100.0 * (n_all - sum(r["scored"] for r in records)) / n_all if n_all else None
    poses = [r["pose_error"] for r in records if r["pose_error"] is not None]
    out["pose_pairs"] = len(poses)
    for k, v in pose_auc(poses, cfg.pose_thresholds).items():
        out[k] = v if poses else None
    return out


@dataclass
class EvalReport:
    """The table: ``rows`` (one per method, ``columns`` in order; None = the method or data cannot give
    it) and ``buckets`` (one row per method and gap bucket, ``bucket_columns``), per-method details
    (``details[name]["pairs"]`` holds every ground-truth pair record), the data and the config."""

    rows: list[dict[str, Any]]
    columns: list[str]
    details: dict[str, Any]
    data: dict[str, Any]
    config: dict[str, Any]
    buckets: list[dict[str, Any]] = field(default_factory=list)
    bucket_columns: list[str] = field(default_factory=list)


#: Columns measured without ground truth (the paper's protocol: RANSAC self-consistency, speed).
NO_GROUND_TRUTH = ("pairs", "N_pt", "N_inlier", "KR", "FPS", "FPS/1K")


def evaluate(methods: list[Any], cfg: EvalConfig, sequences: Sequence[str | Path] = (),
             datasets: Sequence[str | Path] = (), motion: Sequence[str | Path] = (),
             depth: Sequence[str | Path] = (), png: str | Path | None = None) -> EvalReport:
    """Run every method on every data source and return the table (see the module docstring)."""
    if not (sequences or datasets or motion or depth):
        raise InputError("nothing to evaluate on: pass --sequence DIR, --data DATASET, --depth DIR "
                         "and/or --motion LABELS")
    png_dir = Path(png) if png is not None else None
    accs = [_Acc() for _ in methods]
    timers = [_Timer(m, a, cfg.warmup) for m, a in zip(methods, accs, strict=True)]
    data: dict[str, Any] = {"sequences": [], "datasets": {}, "motion": {}, "depth": {}}
    for folder in sequences:
        _eval_sequence(Path(folder), methods, timers, accs, cfg)
        data["sequences"].append(str(folder))
    has_hea = False
    for d in datasets:
        counts = _eval_dataset(Path(d), methods, timers, accs, cfg, png_dir)
        data["datasets"][str(d)] = counts
        has_hea |= counts["homography"] > 0
    for f in depth:
        data["depth"][str(f)] = _eval_depth(Path(f), methods, timers, accs, cfg, png_dir)
    for f in motion:
        data["motion"][str(f)] = _eval_motion(Path(f), methods, timers, accs, cfg)
    has_gt = any(acc.gt for acc in accs)
    has_pose = any(r["pose_error"] is not None for acc in accs for r in acc.gt)
    has_pck = any(acc.pck for acc in accs)
    gt_cols = []
    if has_gt:
        gt_cols += [f"P@{t:g}" for t in cfg.precision_thresholds]
        gt_cols += [f"correct@{cfg.correct_threshold:g}", "coverage", "unscored"]
    if has_pose:
        gt_cols += [f"AUC@{t:g}" for t in cfg.pose_thresholds]
    columns = ["method"]
    if sequences or has_gt:
        columns += ["pairs", "N_pt", "N_inlier", "KR"]
    columns += gt_cols
    if has_pck:
        columns += [f"PCK@{t:g}" for t in cfg.pck_thresholds]
    if has_hea:
        columns += [f"HEA@{t:g}" for t in cfg.hea_thresholds]
    if motion:
        columns += ["MDPA"]
    columns += ["FPS", "FPS/1K"]
    rows, details, buckets = [], {}, []
    bucket_columns = ["method", "gap", "gt_pairs", *gt_cols, "N_pt", "KR"]
    for m, acc in zip(methods, accs, strict=True):
        row: dict[str, Any] = {"method": m.name}
        if sequences or has_gt:
            row.update(pairs=len(acc.npt), N_pt=float(np.mean(acc.npt)) if acc.npt else 0.0,
                       N_inlier=float(np.mean(acc.ninl)) if acc.ninl else 0.0,
                       KR=float(np.mean(acc.kr)) if acc.kr else 0.0)
        if has_gt:
            summary = gt_summary(acc.gt, cfg)
            row.update({c: summary.get(c) for c in gt_cols})
            order = [gap_bucket(lo, cfg.gap_buckets) for lo, _ in cfg.gap_buckets] + ["other", "synthetic"]
            for b in order:
                recs = [r for r in acc.gt if r["bucket"] == b]
                if recs:
                    bs = gt_summary(recs, cfg)
                    buckets.append({"method": m.name, "gap": b, "gt_pairs": len(recs),
                                    **{c: bs.get(c) for c in gt_cols},
                                    "N_pt": float(np.mean([r["N_pt"] for r in recs])),
                                    "KR": float(np.mean([keep_ratio(r["N_inlier"], r["N_pt"]) for r in recs]))})
        pck = acc.pck_summary(cfg.pck_thresholds)
        if has_pck:
            for t in cfg.pck_thresholds:
                row[f"PCK@{t:g}"] = pck["mean"][f"pck@{t:g}"] if pck else None
        if has_hea:
            for t in cfg.hea_thresholds:
                row[f"HEA@{t:g}"] = float(np.mean([h[f"HEA@{t:g}"] for h in acc.hea])) if acc.hea else 0.0
        if motion:
            row["MDPA"] = 100.0 * float(np.mean(acc.mdpa)) if acc.mdpa else 0.0
        fps = acc.timed_pairs / acc.time_s if acc.time_s > 0 else 0.0
        mean_matches = acc.timed_matches / acc.timed_pairs if acc.timed_pairs else 0.0
        row["FPS"] = fps
        row["FPS/1K"] = fps * mean_matches / 1000.0
        rows.append(row)
        details[m.name] = {**acc.details, "timed_pairs": acc.timed_pairs, "time_s": acc.time_s,
                           "mean_matches": mean_matches, "pck": pck,
                           "pck_at": "labelled points" if getattr(m, "dense", False) else "own matches",
                           "pairs": acc.gt}
    data["no_ground_truth"] = [c for c in columns if c in NO_GROUND_TRUTH]
    return EvalReport(rows, columns, details, data, to_dict(cfg), buckets, bucket_columns if buckets else [])
