"""Motion-direction labels and MDPA: the camera's direction from a pair's matches (docs/evaluation.md)."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from endomix.errors import InputError
from matcher.inference import sequence_images

DIRECTIONS = ("forward", "backward", "left", "right", "up", "down")
MOTION_SCHEMA = "endomix.motion"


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
