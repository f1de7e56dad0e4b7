"""The pair API: descriptors of a pair at the model input size and :func:`match_pair`."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from torch import Tensor

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.geometry import erode_mask, ransac_inliers, scale_points
from matcher.inference.config import MatchConfig
from matcher.inference.dense import match_descriptors
from matcher.inference.images import detect_keypoints, fov_mask_for, resize_pair_input
from matcher.inference.models import _sync_fn, model_input_size
from matcher.inference.results import MatchResult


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
