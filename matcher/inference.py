"""Dense matching with EndoMatcher: argmax of response heatmaps, cycle consistency, optional RANSAC.

The paper's inference (Sec. III-A4, field notes): keypoints in the source image (SIFT at the model
input size, or a regular grid); for each, the full-resolution heatmap ``<F_s1(p), F_t1(q)>`` over
every target pixel ``q`` inside the target's field of view, whose argmax is the match; the match is
kept only if matching back from it lands within ``cross_check`` pixels of the keypoint (cycle
consistency); optionally RANSAC on the fundamental matrix (or a homography) rejects the rest.

Memory stays bounded: heatmaps are computed ``chunk`` keypoints at a time, so the largest
intermediate is one ``(chunk, H*W)`` float32 block (``chunk * H * W * 4`` bytes: 302 MB for 512
keypoints at 384x384), never ``(K, H, W)`` (5.9 GB for 10,000 keypoints). ``mode="coarse-to-fine"``
searches the 1/8 map first and then only a ``(2*window+1)^2`` window at full resolution.

Coordinates: matching runs on images resized to ``input_size`` (integer pixel centres there);
matches are mapped back to each original image with :func:`endomix.geometry.scale_points`. See
docs/matching.md.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.geometry import erode_mask, scale_points
from endomix.imagefiles import imread
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.matchers import MatchResult as SfmMatchResult
from endomix.labels.sfm.matchers import register_seed_matcher
from endomix.paths import natural_sorted

log = logging.getLogger(__name__)

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: The paper's match colour (rgb 0.1, 0.5, 0.32) and red for RANSAC-rejected matches, RGB uint8.


@dataclass(frozen=True)
class MatchConfig:
    """How EndoMatcher matches one pair (docs/matching.md lists every field)."""

    input_size: int | None = None  # square model input; None: the model's own img_size
    keypoints: Literal["sift", "grid"] = "sift"
    max_keypoints: int = 10000
    grid_stride: int = 4  # px at the model input, for keypoints="grid"
    sift_octave_layers: int = 8  # the paper's SIFT settings, at the model input size
    sift_contrast: float = 5e-5
    sift_edge: float = 100.0
    sift_sigma: float = 1.1
    mode: Literal["dense", "coarse-to-fine"] = "dense"
    coarse_scale: Literal[2, 4, 8] = 8
    window: int = 8  # coarse-to-fine refinement radius: a (2*window+1)^2 px window at full resolution
    cross_check: float | None = 5.0  # px at the model input; None switches the cycle check off
    ransac: bool = False
    ransac_method: Literal["fundamental", "homography"] = "fundamental"
    ransac_threshold: float = 5.0  # px in the original images
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 10000
    chunk: int = 512  # keypoints per heatmap block
    fov: Literal["auto", "none"] = "auto"  # FOV mask when none is given: estimated, or the whole image
    mask_erode_px: int = 2  # keypoints stay this far inside the source FOV (model input px)
    device: str = "auto"  # auto = cuda when available

    def validate(self) -> None:
        """Reject settings that cannot work."""
        if self.input_size is not None and (self.input_size < 32 or self.input_size % 32):
            raise InputError(f"input_size must be a multiple of 32 (e.g. 384), got {self.input_size}")
        if self.max_keypoints < 1 or self.grid_stride < 1 or self.chunk < 1:
            raise InputError("max_keypoints, grid_stride and chunk must be >= 1")
        if self.window < 1:
            raise InputError(f"window must be >= 1 px, got {self.window}")
        if self.cross_check is not None and self.cross_check < 0:
            raise InputError(f"cross_check must be >= 0 px (or unset to disable), got {self.cross_check}")
        if self.ransac_threshold <= 0 or not 0 < self.ransac_confidence < 1:
            raise InputError("ransac_threshold must be > 0 and ransac_confidence in (0, 1)")

    def __post_init__(self) -> None:
        self.validate()


@dataclass
class MatchResult:
    """Matches of one pair, in pixels of the original images (integer pixel centres).

    ``xy0[k]`` in image 0 matches ``xy1[k]`` in image 1; ``scores`` are the cosine similarities at
    the heatmap argmax (baselines: their own confidence); ``inliers`` is the RANSAC mask (all true
    when RANSAC did not run). ``size0``/``size1`` are (width, height). ``stats`` holds counts and
    timings (``n_keypoints``, ``n_cycle``, ``forward_s``, ``match_s``, ``max_block_elems``, ...).
    The first three fields are build-sfm's ``MatchResult``.
    """

    xy0: np.ndarray
    xy1: np.ndarray
    scores: np.ndarray
    inliers: np.ndarray | None = None
    size0: tuple[int, int] = (0, 0)
    size1: tuple[int, int] = (0, 0)
    method: str = "endomatcher"
    config: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.xy0)

    @property
    def inlier_mask(self) -> np.ndarray:
        """The inlier mask, all true where no RANSAC ran."""
        return np.ones(len(self.xy0), bool) if self.inliers is None else np.asarray(self.inliers, bool)

    @property
    def n_inlier(self) -> int:
        """Number of RANSAC inliers (all matches when RANSAC did not run)."""
        return int(self.inlier_mask.sum())


# ----------------------------------------------------------------------------------------------
# Models and devices
# ----------------------------------------------------------------------------------------------


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when available, else 'cpu'; anything else as given (checked)."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device {device} asked for, but no CUDA GPU is available; use --device cpu")
    return device


def load_model(checkpoint: str | Path | None = None, preset: str | None = None, random_weights: bool = False,
               device: str = "auto", seed: int = 0) -> tuple[torch.nn.Module, dict[str, Any]]:
    """An EndoMatcher in eval mode, and a dict describing where its weights came from.

    ``checkpoint``: a file from `endomix train` (``matcher.checkpoint``). Without one,
    ``random_weights=True`` builds ``preset`` with seeded random weights: plumbing and speed tests
    only, logged as a warning, never for figures.
    """
    dev = resolve_device(device)
    if checkpoint is not None:
        model, info = _load_checkpoint(Path(checkpoint))
    elif random_weights:
        from matcher.model import build_model

        name = preset or "tiny"
        # Module init draws from torch's default generator: fork it so no global state leaks out.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = build_model(name)
        log.warning("EndoMatcher '%s' with RANDOM weights (seed %d): for plumbing and speed only; its "
                    "matches mean nothing", name, seed)
        info = {"source": "random", "preset": name, "seed": seed}
    else:
        raise InputError("EndoMatcher needs --checkpoint PATH (from `endomix train`); for plumbing only, "
                         "--preset tiny --random-weights")
    model = model.to(dev).eval()
    info["device"] = dev
    return model, info


def _load_checkpoint(path: Path) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The training contributor's loader: model state + ``model_config`` JSON, ``weights_only``."""
    from matcher.train import load_model_from_checkpoint

    model, state = load_model_from_checkpoint(path)
    info = {"source": "checkpoint", "path": str(path), "preset": getattr(model.cfg, "name", "?"),
            "img_size": int(getattr(model.cfg, "img_size", 0))}
    prog = state.get("progress") if isinstance(state, dict) else None
    if isinstance(prog, dict) and "global_step" in prog:
        info["global_step"] = int(prog["global_step"])
    return model, info


def model_input_size(model: torch.nn.Module, cfg: MatchConfig) -> int:
    """The square input size: ``cfg.input_size``, else the model config's ``img_size``, else 384."""
    if cfg.input_size is not None:
        return int(cfg.input_size)
    mcfg = getattr(model, "cfg", None)
    return int(getattr(mcfg, "img_size", 384) or 384)


# ----------------------------------------------------------------------------------------------
# Images, masks, keypoints
# ----------------------------------------------------------------------------------------------


def read_image(path: str | Path) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3)."""
    img = imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path}; pass a PNG or JPEG file")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: str | Path) -> np.ndarray:
    """A 0/255 mask PNG as bool (H, W)."""
    m = imread(path, cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError(f"cannot read mask {path}; pass a PNG with 0 outside and 255 inside the FOV")
    return m > 127


def fov_mask_for(img: np.ndarray, mask: np.ndarray | None, mode: str) -> np.ndarray:
    """The given mask, or one estimated from the image (``auto``), or the whole image (``none``)."""
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != img.shape[:2]:
            raise InputError(f"FOV mask is {m.shape[::-1]} but the image is {img.shape[1::-1]} (W x H)")
        return m
    if mode == "none":
        return np.ones(img.shape[:2], bool)
    from endomix.labels.sources import estimate_fov_mask

    return estimate_fov_mask(img)


def sequence_images(folder: str | Path) -> list[Path]:
    """The images of a sequence folder (or of its ``frames/`` subfolder, a clip), in natural order."""
    d = Path(folder)
    if not d.exists():
        raise InputError(f"--sequence {d} not found; check the path")
    if not d.is_dir():
        raise InputError(f"--sequence {d} is not a folder of images")
    if (d / "frames").is_dir():
        d = d / "frames"
    files = natural_sorted([p for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS])
    if len(files) < 2:
        raise InputError(f"{d} holds {len(files)} image(s); a sequence needs at least 2")
    return files


def sequence_pairs(n: int, max_gap: int) -> list[tuple[int, int]]:
    """Every pair (i, j) with 0 < j - i <= max_gap, by position in the sequence."""
    if max_gap < 1:
        raise InputError(f"--max-gap must be >= 1, got {max_gap}")
    return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + max_gap + 1))]


def resize_pair_input(img: np.ndarray, mask: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Image (area or linear) and mask (nearest) resized to size x size."""
    h, w = img.shape[:2]
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    im = cv2.resize(img, (size, size), interpolation=interp)
    m = cv2.resize(mask.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST).astype(bool)
    return im, m


def detect_keypoints(img: np.ndarray, mask: np.ndarray, cfg: MatchConfig) -> np.ndarray:
    """Source keypoints (K, 2) as integer pixel centres (float32) inside ``mask``, strongest first.

    SIFT with the paper's settings (up to ``max_keypoints``) on the model-input image, rounded to
    pixel centres and de-duplicated; or a grid with ``grid_stride`` (thinned evenly to
    ``max_keypoints``).
    """
    h, w = mask.shape
    if cfg.keypoints == "grid":
        s = cfg.grid_stride
        ys, xs = np.mgrid[s // 2:h:s, s // 2:w:s]
        xy = np.stack([xs.ravel(), ys.ravel()], axis=1)
        xy = xy[mask[xy[:, 1], xy[:, 0]]]
        if len(xy) > cfg.max_keypoints:
            xy = xy[np.linspace(0, len(xy) - 1, cfg.max_keypoints).round().astype(np.int64)]
        return xy.astype(np.float32)
    sift = cv2.SIFT_create(nfeatures=cfg.max_keypoints, nOctaveLayers=cfg.sift_octave_layers,
                           contrastThreshold=cfg.sift_contrast, edgeThreshold=cfg.sift_edge,
                           sigma=cfg.sift_sigma)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    kps = sift.detect(gray, mask.astype(np.uint8) * 255)
    if not kps:
        return np.zeros((0, 2), np.float32)
    kps = sorted(kps, key=lambda k: -k.response)
    xy = np.rint(np.array([k.pt for k in kps], np.float64)).astype(np.int64)
    xy[:, 0] = np.clip(xy[:, 0], 0, w - 1)
    xy[:, 1] = np.clip(xy[:, 1], 0, h - 1)
    _, first = np.unique(xy, axis=0, return_index=True)
    xy = xy[np.sort(first)]
    xy = xy[mask[xy[:, 1], xy[:, 0]]]
    return xy[:cfg.max_keypoints].astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Heatmap search (torch), chunked
# ----------------------------------------------------------------------------------------------


def _mask_bias(mask: Tensor) -> Tensor:
    """0 inside, -inf outside: added to a flattened heatmap so the argmax stays in the FOV."""
    return torch.zeros(mask.shape, dtype=torch.float32, device=mask.device).masked_fill_(~mask, float("-inf"))


def _coarse_mask(mask: Tensor, hn: int, wn: int) -> Tensor:
    """A coarse cell is valid where any of its full-resolution pixels is."""
    m = mask[None, None].float()
    return F.adaptive_max_pool2d(m, (hn, wn))[0, 0] > 0


def dense_argmax(query: Tensor, target: Tensor, mask: Tensor, chunk: int, stats: dict[str, Any]
                 ) -> tuple[Tensor, Tensor]:
    """For each query descriptor, the best target pixel over the whole map.

    ``query`` (K, C); ``target`` (C, H, W); ``mask`` (H, W) bool. Returns the flat index (K,) and
    the best score (K,). One ``(chunk, H*W)`` block at a time; ``stats["max_block_elems"]`` records
    the largest block, so tests can check the bound.
    """
    c, h, w = target.shape
    flat = target.reshape(c, h * w)
    bias = _mask_bias(mask.reshape(-1))[None]
    idx = torch.empty(len(query), dtype=torch.long, device=target.device)
    best = torch.empty(len(query), dtype=torch.float32, device=target.device)
    for i in range(0, len(query), chunk):
        # (k, H*W): the response heatmaps of this chunk, -inf outside the FOV, in one pass.
        heat = torch.addmm(bias, query[i:i + chunk], flat)
        stats["max_block_elems"] = max(stats.get("max_block_elems", 0), heat.numel())
        best[i:i + chunk], idx[i:i + chunk] = heat.max(dim=1)
        del heat
    return idx, best


def window_argmax(query: Tensor, target: Tensor, mask: Tensor, centres: Tensor, radius: int, chunk: int,
                  stats: dict[str, Any]) -> tuple[Tensor, Tensor]:
    """For each query, the best target pixel in a (2r+1)^2 window around its integer centre.

    ``centres`` (K, 2) long (x, y). Window pixels outside the image are clamped to the border and
    pixels outside ``mask`` excluded. Returns flat indices (K,) and scores (K,).
    """
    c, h, w = target.shape
    rows = target.reshape(c, h * w).T.contiguous()  # (H*W, C): gathering whole rows is cache-friendly
    bias = _mask_bias(mask.reshape(-1))
    off = torch.arange(-radius, radius + 1, device=target.device)
    oy, ox = torch.meshgrid(off, off, indexing="ij")
    ox, oy = ox.reshape(-1), oy.reshape(-1)
    idx = torch.empty(len(query), dtype=torch.long, device=target.device)
    best = torch.empty(len(query), dtype=torch.float32, device=target.device)
    for i in range(0, len(query), chunk):
        cen = centres[i:i + chunk]
        xs = (cen[:, :1] + ox).clamp_(0, w - 1)
        ys = (cen[:, 1:] + oy).clamp_(0, h - 1)
        lin = ys * w + xs  # (k, n_win)
        cand = rows.index_select(0, lin.reshape(-1)).view(*lin.shape, c)  # (k, n_win, C)
        heat = torch.bmm(cand, query[i:i + chunk, :, None])[:, :, 0] + bias[lin]
        stats["max_block_elems"] = max(stats.get("max_block_elems", 0), cand.numel())
        s, j = heat.max(dim=1)
        best[i:i + chunk] = s
        idx[i:i + chunk] = lin.gather(1, j[:, None])[:, 0]
    return idx, best


def search(query: Tensor, query_coarse: Tensor | None, desc_t: dict[int, Tensor], mask_t: Tensor,
           cfg: MatchConfig, stats: dict[str, Any]) -> tuple[Tensor, Tensor]:
    """Best target pixel (K, 2) long (x, y) and score (K,) for full-resolution query descriptors.

    ``desc_t`` holds (C, H/n, W/n) maps. Dense: argmax over the full-resolution map. Coarse-to-fine:
    argmax of ``query_coarse`` (K, C) on the 1/``coarse_scale`` map, then the argmax of ``query``
    in a window around that cell at full resolution.
    """
    t1 = desc_t[1]
    h, w = t1.shape[-2:]
    if cfg.mode == "dense":
        idx, score = dense_argmax(query, t1, mask_t, cfg.chunk, stats)
    else:
        n = cfg.coarse_scale
        tn = desc_t[n]
        hn, wn = tn.shape[-2:]
        cidx, _ = dense_argmax(query_coarse, tn, _coarse_mask(mask_t, hn, wn), cfg.chunk, stats)
        cx, cy = (cidx % wn).double(), (cidx // wn).double()
        # The coarse cell's centre at full resolution: x -> (x + 0.5) * (W / Wn) - 0.5.
        fx = ((cx + 0.5) * (w / wn) - 0.5).round().long().clamp_(0, w - 1)
        fy = ((cy + 0.5) * (h / hn) - 0.5).round().long().clamp_(0, h - 1)
        idx, score = window_argmax(query, t1, mask_t, torch.stack([fx, fy], 1), cfg.window, cfg.chunk, stats)
    return torch.stack([idx % w, idx // w], dim=1), score


def _queries(desc: dict[int, Tensor], xy: Tensor, cfg: MatchConfig) -> tuple[Tensor, Tensor | None]:
    """Descriptors at pixels xy (K, 2): full resolution (K, C), and at the coarse scale when needed.

    Integer (long) pixels index the full-resolution map directly; float ones are sampled bilinearly.
    """
    from matcher.model import sample_descriptors

    if xy.dtype == torch.long:
        q = desc[1][:, xy[:, 1], xy[:, 0]].T.contiguous()
    else:
        q = sample_descriptors(desc[1][None], xy[None], 1)[0].contiguous()
    qn = None
    if cfg.mode == "coarse-to-fine":
        n = cfg.coarse_scale
        qn = sample_descriptors(desc[n][None], xy[None].float(), n)[0].contiguous()
    return q, qn


def match_descriptors(desc0: dict[int, Tensor], desc1: dict[int, Tensor], kp0: np.ndarray, mask0: np.ndarray,
                      mask1: np.ndarray, cfg: MatchConfig, stats: dict[str, Any] | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cycle-consistent matches between two descriptor pyramids ({n: (C, H/n, W/n)}), model pixels.

    For each keypoint (integer pixel) of image 0: its best pixel in image 1; then that pixel's best
    pixel back in image 0; kept if it lies within ``cfg.cross_check`` px of the keypoint. Returns
    (xy0 (M,2), xy1 (M,2), scores (M,)), float32.
    """
    stats = {} if stats is None else stats
    dev = desc0[1].device
    if len(kp0) == 0:
        z = np.zeros((0, 2), np.float32)
        return z, z.copy(), np.zeros(0, np.float32)
    m0 = torch.from_numpy(np.ascontiguousarray(mask0)).to(dev)
    m1 = torch.from_numpy(np.ascontiguousarray(mask1)).to(dev)
    src = torch.from_numpy(np.rint(kp0).astype(np.int64)).to(dev)
    fwd, score = search(*_queries(desc0, src, cfg), desc1, m1, cfg, stats)
    if cfg.cross_check is None:
        keep = torch.ones(len(src), dtype=torch.bool, device=dev)
    else:
        # Back-match each distinct target pixel once (many keypoints often land on one pixel).
        uniq, inv = torch.unique(fwd, dim=0, return_inverse=True)
        back, _ = search(*_queries(desc1, uniq, cfg), desc0, m0, cfg, stats)
        d = (back[inv] - src).double().norm(dim=1)
        keep = d <= cfg.cross_check
    keep &= torch.isfinite(score)
    stats["n_keypoints"] = int(len(src))
    stats["n_cycle"] = int(keep.sum())
    return (src[keep].cpu().numpy().astype(np.float32), fwd[keep].cpu().numpy().astype(np.float32),
            score[keep].cpu().numpy().astype(np.float32))


def predict_points(desc0: dict[int, Tensor], desc1: dict[int, Tensor], xy0: np.ndarray, mask1: np.ndarray,
                   cfg: MatchConfig) -> np.ndarray:
    """Predicted target pixel (N, 2) float32 for arbitrary (sub-pixel) source points, model pixels.

    The source descriptor is sampled bilinearly; the target is the argmax of its heatmap inside
    ``mask1`` (dense or coarse-to-fine as ``cfg.mode``); no cycle check. Used for PCK.
    """
    if len(xy0) == 0:
        return np.zeros((0, 2), np.float32)
    dev = desc0[1].device
    pts = torch.from_numpy(np.asarray(xy0, np.float32)).to(dev)
    m1 = torch.from_numpy(np.ascontiguousarray(mask1)).to(dev)
    xy, _ = search(*_queries(desc0, pts, cfg), desc1, m1, cfg, {})
    return xy.cpu().numpy().astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Geometric verification
# ----------------------------------------------------------------------------------------------


def ransac_inliers(xy0: np.ndarray, xy1: np.ndarray, method: str = "fundamental", threshold: float = 5.0,
                   confidence: float = 0.999, max_iters: int = 10000) -> np.ndarray:
    """RANSAC inlier mask (M,) bool: fundamental matrix (>= 8 matches) or homography (>= 4).

    Too few matches, or a failed estimate, gives no inliers. OpenCV's RANSAC seeds its own
    generator on every call, so the mask is deterministic.
    """
    n = len(xy0)
    need = 8 if method == "fundamental" else 4
    if n < need:
        return np.zeros(n, bool)
    p0 = np.ascontiguousarray(xy0, np.float64)
    p1 = np.ascontiguousarray(xy1, np.float64)
    if method == "fundamental":
        _, mask = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, threshold, confidence, max_iters)
    else:
        _, mask = cv2.findHomography(p0, p1, cv2.RANSAC, threshold, maxIters=max_iters, confidence=confidence)
    if mask is None or len(mask) != n:
        return np.zeros(n, bool)
    return mask.ravel().astype(bool)


# ----------------------------------------------------------------------------------------------
# The pair API
# ----------------------------------------------------------------------------------------------


def to_input(img: np.ndarray, device: str) -> Tensor:
    """RGB uint8 (H, W, 3) -> float (1, 3, H, W) in [0, 1]."""
    t = torch.from_numpy(np.ascontiguousarray(img)).to(device)
    return t.permute(2, 0, 1)[None].float().div_(255.0)


def descriptors(model: torch.nn.Module, im0: np.ndarray, im1: np.ndarray, cfg: MatchConfig
                ) -> tuple[dict[int, Tensor], dict[int, Tensor]]:
    """The model's descriptor pyramids for one pair at the model input size: ({n: (C, h, w)}, ...)."""
    dev = str(next(model.parameters()).device)
    with torch.inference_mode():
        d0, d1 = model(to_input(im0, dev), to_input(im1, dev))
    scales = (1, cfg.coarse_scale) if cfg.mode == "coarse-to-fine" else (1,)
    return {n: d0[n][0] for n in scales}, {n: d1[n][0] for n in scales}


def prepare_pair(model: torch.nn.Module, img0: np.ndarray, img1: np.ndarray, cfg: MatchConfig,
                 mask0: np.ndarray | None = None, mask1: np.ndarray | None = None) -> dict[str, Any]:
    """Resize a pair to the model input and fix the FOV masks; returns the pieces match_pair uses."""
    for im in (img0, img1):
        if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise InputError(f"images must be RGB uint8 (H, W, 3), got {im.dtype} {im.shape}")
    size = model_input_size(model, cfg)
    m0 = fov_mask_for(img0, mask0, cfg.fov)
    m1 = fov_mask_for(img1, mask1, cfg.fov)
    im0, mm0 = resize_pair_input(img0, m0, size)
    im1, mm1 = resize_pair_input(img1, m1, size)
    return {"size": size, "im0": im0, "im1": im1, "mask0": mm0, "mask1": mm1,
            "scale0": (img0.shape[1] / size, img0.shape[0] / size),
            "scale1": (img1.shape[1] / size, img1.shape[0] / size)}


def match_pair(model: torch.nn.Module, img0: np.ndarray, img1: np.ndarray, cfg: MatchConfig | None = None,
               mask0: np.ndarray | None = None, mask1: np.ndarray | None = None) -> MatchResult:
    """Match one pair of RGB uint8 images with EndoMatcher; coordinates in the original images.

    Masks are bool FOV masks of each image (estimated when missing and ``cfg.fov == "auto"``).
    ``stats`` carries ``n_keypoints`` (detected), ``n_cycle`` (kept by the cycle check),
    ``forward_s``, ``match_s`` and ``max_block_elems`` (the largest heatmap block).
    """
    cfg = cfg or MatchConfig()
    p = prepare_pair(model, img0, img1, cfg, mask0, mask1)
    stats: dict[str, Any] = {"input_size": p["size"]}
    sync = _sync_fn(model)
    t0 = time.perf_counter()
    kp = detect_keypoints(p["im0"], erode_mask(p["mask0"], cfg.mask_erode_px), cfg)
    t1 = time.perf_counter()
    d0, d1 = descriptors(model, p["im0"], p["im1"], cfg)
    sync()
    t2 = time.perf_counter()
    with torch.inference_mode():
        xy0, xy1, sc = match_descriptors(d0, d1, kp, p["mask0"], p["mask1"], cfg, stats)
    sync()
    t3 = time.perf_counter()
    stats.update(detect_s=t1 - t0, forward_s=t2 - t1, match_s=t3 - t2)
    o0 = scale_points(xy0, *p["scale0"]).astype(np.float32)
    o1 = scale_points(xy1, *p["scale1"]).astype(np.float32)
    inl = None
    if cfg.ransac:
        inl = ransac_inliers(o0, o1, cfg.ransac_method, cfg.ransac_threshold, cfg.ransac_confidence,
                             cfg.ransac_max_iters)
        stats["ransac_s"] = time.perf_counter() - t3
    return MatchResult(o0, o1, sc, inl, (img0.shape[1], img0.shape[0]), (img1.shape[1], img1.shape[0]),
                       "endomatcher", to_dict(cfg), stats)


def _sync_fn(model: torch.nn.Module):
    dev = next(model.parameters()).device
    if dev.type == "cuda":
        return lambda: torch.cuda.synchronize(dev)
    return lambda: None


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


def _seed_matcher(cfg: SfmConfig) -> EndoMatcherSeedMatcher:
    """build-sfm's factory for ``--matcher endomatcher``: the checkpoint is ``cfg.weights``."""
    if not cfg.weights:
        raise InputError("--matcher endomatcher needs --checkpoint PATH (a checkpoint from `endomix train`)")
    return EndoMatcherSeedMatcher(cfg.weights, device=cfg.device)


register_seed_matcher("endomatcher", _seed_matcher)


# ----------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------


def _result_arrays(r: MatchResult, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    meta = {"method": r.method, "config": r.config, "stats": r.stats, **(extra or {})}
    return {
        "xy0": np.asarray(r.xy0, np.float32).reshape(-1, 2),
        "xy1": np.asarray(r.xy1, np.float32).reshape(-1, 2),
        "scores": np.asarray(r.scores, np.float32).reshape(-1),
        "inliers": r.inlier_mask,
        "ransac": np.array(r.inliers is not None),
        "size0": np.array(r.size0, np.int64),
        "size1": np.array(r.size1, np.int64),
        "method": np.array(r.method),
        "config": np.array(json.dumps(meta, sort_keys=True, default=str)),
    }


def save_matches(path: str | Path, r: MatchResult, extra: dict[str, Any] | None = None) -> Path:
    """Write matches to ``.npz`` or ``.h5`` (keys in docs/matching.md), atomically."""
    out = Path(path)
    suffix = out.suffix.lower()
    if suffix not in (".npz", ".h5", ".hdf5"):
        raise InputError(f"--out {out}: use a .npz or .h5 file name")
    out.parent.mkdir(parents=True, exist_ok=True)
    arrays = _result_arrays(r, extra)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        if suffix == ".npz":
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
        else:
            import h5py

            with h5py.File(tmp, "w") as f:
                for k, v in arrays.items():
                    if v.dtype.kind == "U":
                        f.attrs[k] = str(v)
                    else:
                        f.create_dataset(k, data=v)
                f.attrs["schema"] = "endomix.matches"
                f.attrs["schema_version"] = 1
        tmp.replace(out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def load_matches(path: str | Path) -> MatchResult:
    """Read a file written by :func:`save_matches`."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"matches file {p} not found")
    if p.suffix.lower() == ".npz":
        with np.load(p, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        meta = json.loads(str(d["config"]))
    else:
        import h5py

        with h5py.File(p, "r") as f:
            d = {k: f[k][()] for k in f}
            meta = json.loads(str(f.attrs["config"]))
            d["method"] = f.attrs["method"]
    return MatchResult(d["xy0"], d["xy1"], d["scores"], d["inliers"] if bool(d["ransac"]) else None,
                       tuple(int(v) for v in d["size0"]), tuple(int(v) for v in d["size1"]),
                       str(d["method"]), meta.get("config", {}), meta.get("stats", {}))


def draw_matches(img0: np.ndarray, img1: np.ndarray, r: MatchResult, max_lines: int = 300,
                 title: str | None = None, errors: np.ndarray | None = None, threshold: float = 3.0
                 ) -> np.ndarray:
    """The pair side by side under a title and a legend with counts (:func:`matcher.draw.match_figure`).

    Lines are coloured by ground-truth correctness when ``errors`` are given, else by RANSAC when it
    ran (``r.inliers``), else marked "not verified"; at most ``max_lines`` are drawn (said so).
    """
    from matcher.draw import match_figure

    return match_figure(img0, img1, r.xy0, r.xy1, title or r.method, inliers=r.inliers, errors=errors,
                        threshold=threshold, max_lines=max_lines)


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB image as PNG, atomically."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(f"could not encode {out}")
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.write_bytes(buf.tobytes())
    tmp.replace(out)
    return out


# ----------------------------------------------------------------------------------------------
# The `endomix match` driver
# ----------------------------------------------------------------------------------------------


def _match_baseline(method: Any, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray,
                    cfg: MatchConfig) -> MatchResult:
    """A baseline's matches (``method.match``, e.g. matcher.baselines.LightGlueBaseline), RANSAC as configured."""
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
    given = [read_mask(m) if m else None for m in (mask0, mask1)] if sequence is None else []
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
        tmp = out / f".summary.json.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(summary, indent=2, sort_keys=True, default=str))
        tmp.replace(out / "summary.json")
    return rows
