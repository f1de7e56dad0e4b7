"""Field-of-view (FOV) mask detection, once per video, from a sample of its frames.

Method (see docs/clips.md):

1. Per pixel, over the sample: the maximum brightness (max of R, G, B) and the temporal standard
   deviation of the gray level.
2. Pixels whose maximum brightness stays below ``dark_threshold`` are outside (black borders, the
   corners around a circular FOV). The rest is cleaned with a morphological opening and closing,
   reduced to its largest connected component, and its holes are filled (a dark lumen inside the
   view is still inside).
3. Static overlays (text, UI): pixels whose temporal std is below ``static_std`` *and* which are
   bright or saturated are overlay candidates; they are grown by a few pixels into neighbouring
   static pixels (anti-aliased text edges) and only blobs of text size or more are kept. They are
   removed only when the rest of the view moves (at least ``min_moving_fraction`` of the FOV has a
   std above ``static_std``) and when they take at most ``max_overlay_fraction`` of the FOV;
   otherwise the darkness-only mask is kept (a nearly static camera must not lose its FOV).
4. Never empty: if nothing is left, the mask is all true and ``info["warning"]`` says why.
5. Shape: a circle fitted to the boundary (least squares, outliers dropped) is reported when its
   disk overlaps the mask with IoU >= ``circle_iou``; a mask that fills its bounding box is a
   ``"rectangle"``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FovParams:
    """Thresholds of :func:`detect_fov` (gray levels are 0-255)."""

    dark_threshold: float = 30.0
    static_std: float = 2.0
    bright_level: float = 180.0
    saturation_level: float = 100.0
    contrast_level: float = 40.0
    min_overlay_frames: int = 4
    min_moving_fraction: float = 0.5
    max_overlay_fraction: float = 0.25
    circle_iou: float = 0.95


@dataclass(frozen=True)
class FovResult:
    """A boolean mask (true = inside) at the resolution of the analysed frames, and how it was found."""

    mask: np.ndarray
    info: dict[str, Any]

    def resized(self, size: tuple[int, int]) -> tuple[np.ndarray, dict[str, Any]]:
        """The mask resized to ``size`` (W, H) and ``info`` with pixel figures in that frame."""
        h, w = self.mask.shape
        W, H = size
        if (W, H) == (w, h):
            mask = self.mask.copy()
        else:
            m = cv2.resize(self.mask.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
            mask = m >= 0.5
        if not mask.any():
            mask[:] = True
        sx, sy = W / w, H / h
        info = dict(self.info)
        info["area_fraction"] = round(float(mask.mean()), 6)
        ys, xs = np.nonzero(mask)
        info["bbox"] = [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())]
        circle = self.info.get("circle")
        if circle is not None:
            # Integer pixel centres: x -> (x + 0.5) * s - 0.5 (docs/conventions.md).
            rx, ry = circle["r"] * sx, circle["r"] * sy
            info["circle"] = {
                "cx": round((circle["cx"] + 0.5) * sx - 0.5, 3),
                "cy": round((circle["cy"] + 0.5) * sy - 0.5, 3),
                "r": round((rx + ry) / 2, 3),
                "rx": round(rx, 3),
                "ry": round(ry, 3),
                "iou": circle["iou"],
            }
        return mask, info


def _largest_component(mask: np.ndarray) -> np.ndarray:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == best


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill regions not connected to the image border through the outside."""
    h, w = mask.shape
    pad = np.zeros((h + 2, w + 2), np.uint8)
    pad[1:-1, 1:-1] = mask.astype(np.uint8)
    flood = pad.copy()
    ff_mask = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(flood, ff_mask, (0, 0), 1)
    holes = flood[1:-1, 1:-1] == 0
    return mask | holes


def _kernel(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _fit_circle(mask: np.ndarray) -> dict[str, float] | None:
    """Least-squares circle through the mask boundary, ignoring boundary on the image edge."""
    h, w = mask.shape
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    pts = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
    keep = (pts[:, 0] > 1) & (pts[:, 0] < w - 2) & (pts[:, 1] > 1) & (pts[:, 1] < h - 2)
    pts = pts[keep]
    if len(pts) < 12:
        return None
    for _ in range(3):
        # Kasa fit: x^2 + y^2 = 2 a x + 2 b y + c, linear in (a, b, c).
        A = np.column_stack([2 * pts[:, 0], 2 * pts[:, 1], np.ones(len(pts))])
        rhs = (pts**2).sum(1)
        (a, b, c), *_ = np.linalg.lstsq(A, rhs, rcond=None)
        r2 = c + a * a + b * b
        if r2 <= 0:
            return None
        r = float(np.sqrt(r2))
        resid = np.abs(np.hypot(pts[:, 0] - a, pts[:, 1] - b) - r)
        # Drop notches and flats (points well inside the circle) and re-fit.
        tol = max(1.5, 3.0 * float(np.median(resid)))
        inl = resid <= tol
        if inl.all() or inl.sum() < 12:
            break
        pts = pts[inl]
    # Contour points are pixel centres on the boundary: the disk edge lies half a pixel further out.
    r = r + 0.5
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    disk = (xs - a) ** 2 + (ys - b) ** 2 <= r * r
    inter = np.logical_and(disk, mask).sum()
    union = np.logical_or(disk, mask).sum()
    return {"cx": float(a), "cy": float(b), "r": r, "iou": round(float(inter / max(union, 1)), 4)}


def detect_fov(frames: np.ndarray, params: FovParams | None = None) -> FovResult:
    """Detect the field-of-view mask from sample frames ``(N, H, W, 3)`` RGB uint8 (N >= 1)."""
    p = params or FovParams()
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[0] < 1 or frames.shape[3] != 3:
        raise ValueError(f"detect_fov needs frames of shape (N, H, W, 3), got {frames.shape}")
    n, h, w, _ = frames.shape
    info: dict[str, Any] = {
        "method": "darkness",
        "n_sample_frames": int(n),
        "analysis_size": [int(w), int(h)],
        "dark_threshold": p.dark_threshold,
        "static_std": p.static_std,
        "warning": None,
    }
    vmax = frames.max(axis=3).max(axis=0).astype(np.float32)
    gray = frames.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    tstd = gray.std(axis=0)

    # The border's own level (limited-range black is ~16, not 0) sets how dark "outside" is, so dark
    # tissue at the edge of the view is not cut away: border level + 20 (above the ringing of
    # compressed black), capped at dark_threshold.
    edge = np.concatenate([vmax[0], vmax[-1], vmax[:, 0], vmax[:, -1]])
    edge_dark = edge[edge < p.dark_threshold]
    thr = p.dark_threshold
    if edge_dark.size >= 0.25 * edge.size:
        thr = min(p.dark_threshold, float(np.median(edge_dark)) + 20.0)
    info["dark_threshold"] = round(thr, 2)
    lit = vmax >= thr
    # The opening also removes text drawn on the black border: its strokes are thinner than the kernel.
    r_open = max(2, round(min(h, w) / 100))
    opened = cv2.morphologyEx(lit.astype(np.uint8), cv2.MORPH_OPEN, _kernel(r_open))
    # Give back what the opening shaved off the view's own corners (a rectangle stays a rectangle).
    lit &= cv2.dilate(opened, _kernel(r_open)).astype(bool)
    lit = cv2.morphologyEx(lit.astype(np.uint8), cv2.MORPH_CLOSE, _kernel(r_open // 2)).astype(bool)
    base = _fill_holes(_largest_component(lit))
    mask = base

    moving = float((tstd[base] > p.static_std).mean()) if base.any() else 0.0
    info["moving_fraction"] = round(moving, 4)
    info["overlay_fraction"] = 0.0
    if base.any() and n < p.min_overlay_frames:
        info["note"] = f"only {n} sample frames: no overlay removal (darkness-only mask)"
    elif base.any():
        if moving >= p.min_moving_fraction:
            overlay = _overlays(frames, gray, tstd, base, p)
            frac = float(overlay[base].mean())
            if frac > p.max_overlay_fraction:
                info["note"] = (
                    f"static bright pixels cover {frac:.0%} of the view: kept as content (darkness-only mask)"
                )
            elif overlay.any():
                cut = _largest_component(base & ~overlay)
                if cut.any():
                    mask = cut
                    info["method"] = "darkness+static-overlay"
                    info["overlay_fraction"] = round(float(overlay.mean()), 6)
        else:
            info["note"] = "content mostly static: no overlay removal (darkness-only mask)"
    if not mask.any():
        mask = np.ones((h, w), bool)
        info["method"] = "fallback-all"
        info["warning"] = "no field of view found (frames all dark?): mask is the whole frame"

    info.update(_describe(mask, p.circle_iou))
    return FovResult(mask, info)


def _describe(mask: np.ndarray, circle_iou: float) -> dict[str, Any]:
    """Area fraction, shape (full, circle, rectangle, other) and the fitted circle of a non-empty mask."""
    info: dict[str, Any] = {"area_fraction": round(float(mask.mean()), 6), "circle": None}
    ys, xs = np.nonzero(mask)
    bbox_area = (xs.max() - xs.min() + 1) * (ys.max() - ys.min() + 1)
    shape = "other"
    if mask.all():
        shape = "full"
    else:
        circle = _fit_circle(mask)
        if circle is not None and circle["iou"] >= circle_iou:
            info["circle"] = circle
            shape = "circle"
        elif mask.sum() / bbox_area >= 0.97:
            shape = "rectangle"
    info["shape"] = shape
    return info


def given_fov(path: str, width: int, height: int) -> FovResult:
    """A known FOV mask (``--mask``) at the source's ``width`` x ``height`` as a :class:`FovResult`,
    described like a detected one (``method = "given"``); :func:`read_mask` validates it."""
    mask = read_mask(path, width, height)
    info = {"method": "given", "mask": str(path), "analysis_size": [int(width), int(height)], "warning": None}
    info.update(_describe(mask, FovParams().circle_iou))
    return FovResult(mask, info)


def _overlays(
    frames: np.ndarray, gray: np.ndarray, tstd: np.ndarray, base: np.ndarray, p: FovParams
) -> np.ndarray:
    """Static, bright or saturated, text-sized blobs of thin strokes inside ``base``."""
    n, h, w, _ = frames.shape
    mean = frames.mean(axis=0).astype(np.float32)
    vmean = mean.max(axis=2)
    sat = (vmean - mean.min(axis=2)) / np.maximum(vmean, 1.0) * 255.0
    # Gray level at its dimmest over time: white glyphs stay high in every frame, moving content not.
    gmin = gray.min(axis=0)
    # Compression smears moving content into the 8x8 blocks that hold an overlay, so an overlay's std
    # is not near zero: judge "static" relative to the motion of the view, and also accept pixels
    # that stay bright in every frame (moving content does not).
    static_thr = max(p.static_std, 0.25 * float(np.median(tstd[base])))
    static = (tstd <= static_thr) & base
    r = max(1, round(min(h, w) / 160))
    # Overlay glyphs are thin strokes brighter than what surrounds them (a white top-hat); static
    # tissue under a nearly still camera is bright or saturated too, but not thin and sharp. Outside
    # the view counts as bright so that a highlight touching the FOV edge is not a "thin stroke".
    filled = np.where(base, vmean, 255.0).astype(np.float32)
    opened = cv2.morphologyEx(filled, cv2.MORPH_OPEN, _kernel(3 * r))
    sharp = (vmean - opened) >= p.contrast_level
    colourful = (vmean >= p.bright_level) | ((sat >= p.saturation_level) & (vmean >= 80))
    seeds = base & sharp & ((gmin >= p.bright_level) | (static & colourful))
    # Text is made of thin strokes; a solid static blob (a specular highlight that travels with the
    # light, a lens mark) survives an opening and is kept as content.
    solid = cv2.morphologyEx(seeds.astype(np.uint8), cv2.MORPH_OPEN, _kernel(3 * r)).astype(bool)
    n_seed, seed_lab = cv2.connectedComponents(seeds.astype(np.uint8), connectivity=8)
    solid_frac = np.bincount(seed_lab[solid], minlength=n_seed) / np.maximum(
        np.bincount(seed_lab.ravel(), minlength=n_seed), 1
    )
    thin = solid_frac <= 0.2
    thin[0] = False
    seeds = thin[seed_lab]
    if not seeds.any():
        return np.zeros((h, w), bool)
    # Anti-aliased glyph edges are neither fully bright nor fully static: grow into steady neighbours.
    steady = static | (gmin >= 0.5 * p.bright_level)
    grown = cv2.dilate(seeds.astype(np.uint8), _kernel(r)).astype(bool) & (steady | seeds)
    # Letters sit close together: join them into words before judging blob size.
    joined = cv2.dilate(grown.astype(np.uint8), _kernel(2 * r))
    n_lab, labels, _, _ = cv2.connectedComponentsWithStats(joined, connectivity=8)
    min_area = max(12, int(2e-4 * h * w))
    counts = np.bincount(labels[grown], minlength=n_lab)
    keep = counts >= min_area
    keep[0] = False
    overlay = keep[labels] & grown
    return cv2.dilate(overlay.astype(np.uint8), _kernel(r)).astype(bool) & base


def read_mask(path: str | Path, width: int | None = None, height: int | None = None, *, resize: bool = True,
              what: str = "--mask") -> np.ndarray:
    """A known FOV mask (an image, white = inside) as bool (H, W): the one mask reader of the toolkit.

    With ``width`` and ``height`` the mask must have that size: with ``resize`` a mask of another size
    with the same aspect ratio (within 1%) is resized (nearest neighbour), so the mask of the original
    video serves clips cut at a smaller size; without it any other size is refused. A mask with
    nothing inside is refused. ``what`` names the mask in the messages (the flag, or the file's role).
    Raises InputError.
    """
    from endomix.errors import InputError
    from endomix.imagefiles import imread

    m = imread(path, cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError(f"{what} {path}: cannot read it as an image; pass a PNG, white inside the view")
    mh, mw = m.shape
    if width is not None and height is not None and (mw, mh) != (width, height):
        if not resize:
            raise InputError(f"{what} {path} is {mw}x{mh} but the frames are {width}x{height}; pass a mask of "
                             "the frames' size")
        if abs(mw / mh - width / height) > 0.01 * width / height:
            raise InputError(f"{what} {path} is {mw}x{mh} but the frames are {width}x{height} "
                             "(another aspect ratio); pass the mask of this video")
        m = cv2.resize(m, (width, height), interpolation=cv2.INTER_NEAREST)
    out = m > 127
    if not out.any():
        raise InputError(f"{what} {path} is all black (nothing inside the view); white marks the view")
    return out
