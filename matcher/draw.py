"""Match pictures people can read: a title, keypoint dots, coloured lines and a legend with counts.

A line's colour says what was checked, and nothing else:

- ground truth known (``errors`` given): correct (error <= ``threshold`` px) green, wrong red,
  unscorable (no ground truth at the source point) grey;
- RANSAC ran (``inliers`` given): inlier green, rejected red;
- neither: every line yellow, and the legend says "not verified" (never a green count).

At most ``max_lines`` lines are drawn (an even, deterministic subset), and the legend says so when
it subsamples; the counts are over all matches.
"""

from __future__ import annotations

import cv2
import numpy as np

GREEN = (26, 128, 82)  # the paper's inlier colour (RGB)
RED = (220, 40, 40)
GREY = (150, 150, 150)
YELLOW = (240, 200, 40)
DOT = (0, 200, 255)


def _text(canvas: np.ndarray, text: str, org: tuple[int, int], scale: float, colour=(255, 255, 255)) -> None:
    # A black outline keeps the text readable on bright tissue and on the dark title bar alike.
    cv2.putText(canvas, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(canvas, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def match_figure(img0: np.ndarray, img1: np.ndarray, xy0: np.ndarray, xy1: np.ndarray, title: str,
                 inliers: np.ndarray | None = None, errors: np.ndarray | None = None,
                 threshold: float = 3.0, max_lines: int = 300, unit: str = "px") -> np.ndarray:
    """The pair side by side under a title bar, matches drawn and counted (RGB uint8).

    ``errors`` (N,) are ground-truth errors (NaN = unscorable) judged at ``threshold``; otherwise
    ``inliers`` (N,) bool from RANSAC; otherwise nothing was checked.
    """
    xy0 = np.asarray(xy0, np.float64).reshape(-1, 2)
    xy1 = np.asarray(xy1, np.float64).reshape(-1, 2)
    n = len(xy0)
    if errors is not None:
        e = np.asarray(errors, np.float64)
        status = np.where(~np.isfinite(e), 2, np.where(e <= threshold, 0, 1))
        names = [(f"correct (<= {threshold:g} {unit})", GREEN), ("wrong", RED), ("no ground truth", GREY)]
    elif inliers is not None:
        status = np.where(np.asarray(inliers, bool), 0, 1)
        names = [("RANSAC inlier", GREEN), ("RANSAC rejected", RED)]
    else:
        status = np.full(n, 3)
        names = []
    colours = {0: GREEN, 1: RED, 2: GREY, 3: YELLOW}
    h = max(img0.shape[0], img1.shape[0])
    w = img0.shape[1] + img1.shape[1]
    scale = float(np.clip(w / 1400.0, 0.4, 0.9))
    line_h = int(30 * scale) + 6
    bar = 3 * line_h + 6
    canvas = np.zeros((h + bar, w, 3), np.uint8)
    canvas[bar:bar + img0.shape[0], :img0.shape[1]] = img0
    canvas[bar:bar + img1.shape[0], img0.shape[1]:] = img1
    sel = np.arange(n) if n <= max_lines else np.linspace(0, n - 1, max_lines).round().astype(np.int64)
    order = sel[np.argsort(-status[sel], kind="stable")]  # good ones drawn last, on top
    off = img0.shape[1]
    for k in order:
        a = (int(round(xy0[k, 0])), int(round(xy0[k, 1])) + bar)
        b = (int(round(xy1[k, 0])) + off, int(round(xy1[k, 1])) + bar)
        c = colours[int(status[k])]
        cv2.line(canvas, a, b, c, 1, cv2.LINE_8)  # exact colours, no blending
        cv2.circle(canvas, a, 2, DOT, -1, cv2.LINE_AA)
        cv2.circle(canvas, b, 2, DOT, -1, cv2.LINE_AA)
    _text(canvas, title, (6, line_h - 6), scale)
    x, y = 6, 2 * line_h - 6
    if names:
        for i, (label, c) in enumerate(names):
            piece = f"{label}: {int((status == i).sum())}"
            cv2.rectangle(canvas, (x, y - line_h // 2), (x + line_h // 2, y), c, -1)
            _text(canvas, piece, (x + line_h // 2 + 4, y), scale)
            x += line_h // 2 + 16 + cv2.getTextSize(piece, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]
    else:
        cv2.rectangle(canvas, (x, y - line_h // 2), (x + line_h // 2, y), YELLOW, -1)
        _text(canvas, f"{n} matches, not verified (no RANSAC, no ground truth)", (x + line_h // 2 + 4, y), scale)
    drawn = f"{n} matches, all drawn" if n <= max_lines else f"{len(sel)} of {n} matches drawn (even subset)"
    _text(canvas, drawn + "; dots: matched keypoints", (6, 3 * line_h - 6), scale)
    return canvas
