"""Source frames for synthetic pairs: clip folders, image folders, single images and videos.

:func:`collect_sources` turns the paths a user passes into a list of *work units*, one per source
frame, each a small JSON-able dict::

    {"id": "000003_case_002_frame_0028", "kind": "image", "path": "/abs/frame_0028.png",
     "index": 0, "domain": "synthetic"}

``kind`` is ``image`` (``index`` 0), ``clip`` (``path`` is the clip folder, ``index`` the frame in
it; every ``video_stride``-th frame is used) or ``video`` (``index`` the decoded frame number; every
``video_stride``-th frame is used).
:func:`load_source` reads one unit back as an RGB frame and its field-of-view mask, and
:func:`square_crop_resize` brings both to the ``size x size`` working resolution.

Clip folders carry their own FOV mask (``fov_mask.png``). Loose images and videos do not, so their
mask is estimated from the frame (:func:`estimate_fov_mask`): the black border of an endoscope is
what it is meant to find; a frame without one gets a full mask.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.imagefiles import check_frame_size, imread, video_path
from endomix.ingest.fov import detect_fov
from endomix.paths import natural_key

log = logging.getLogger(__name__)

VIDEO_EXTS = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".mpg", ".mpeg", ".webm", ".wmv")
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
# Frames up to 1080p keep their full-resolution FOV analysis (and its exact masks); larger ones are
# analysed at FOV_ANALYSIS_SIDE.
FOV_FULL_RES_MAX = 2048
FOV_ANALYSIS_SIDE = 1024


def _safe(name: str) -> str:
    """A name usable as an HDF5 group name (no slashes, no odd characters)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "frame"


def _images_in(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS]
    return sorted(files, key=lambda p: natural_key(p.name))


def _is_clip_folder(p: Path) -> bool:
    return (p / "clip.json").is_file()


def _is_clips_root(p: Path) -> bool:
    return (p / "clips.json").is_file() or any(_is_clip_folder(c) for c in p.iterdir() if c.is_dir())


def _clip_len(clip: Any) -> int:
    # docs/layouts.md promises ``frame_paths``; the ingest module also offers ``n_frames``.
    paths = getattr(clip, "frame_paths", None)
    return len(paths) if paths is not None else int(clip.n_frames)


def _clip_mask(clip: Any) -> np.ndarray:
    m = clip.fov_mask
    return np.asarray(m() if callable(m) else m, dtype=bool)


def video_frame_count(path: Path) -> int:
    """Number of decodable frames of a video (counted by grabbing, since headers can be wrong)."""
    cap = cv2.VideoCapture(video_path(path))
    if not cap.isOpened():
        raise InputError(f"cannot open video {path}; check the file or convert it to mp4")
    try:
        check_frame_size(path, cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    except InputError:
        cap.release()
        raise
    n = 0
    try:
        while cap.grab():
            n += 1
    finally:
        cap.release()
    if n == 0:
        raise InputError(f"video {path} has no decodable frames")
    return n


def collect_sources(paths: list[str | Path], domain: str = "synthetic", video_stride: int = 10,
                    failures: list[dict[str, str]] | None = None) -> list[dict[str, Any]]:
    """Work units (one per source frame) for every path, in the order given.

    A path may be a clip folder or a clips root (``endomix clip`` output), a folder of images, one
    image, or one video (every ``video_stride``-th frame). Unit ids are numbered in order, so they
    are unique within a build. With a ``failures`` list, a bad path is appended there as
    ``{"input", "error"}`` and the others go on; without one, the first bad path raises.
    """
    if video_stride < 1:
        raise InputError(f"--video-stride must be at least 1, got {video_stride}")
    if not paths:
        raise InputError("no sources given; pass clip folders, image folders, images or videos")
    raw: list[dict[str, Any]] = []
    for given in paths:
        try:
            raw += _source_units(Path(given), video_stride)
        except InputError as exc:
            if failures is None:
                raise
            log.debug("source %s failed: %s", given, exc)
            failures.append({"input": str(given), "error": str(exc)})
    units = []
    for i, r in enumerate(raw):
        name = r.pop("name")
        units.append({"id": f"{i:06d}_{_safe(name)}", **r, "domain": domain})
    return units


def _source_units(p: Path, video_stride: int) -> list[dict[str, Any]]:
    """The raw units (before numbering) of one source path."""
    raw: list[dict[str, Any]] = []
    if not p.exists():
        raise InputError(f"source {p} does not exist; pass clip folders, image folders, images or videos")
    p = p.resolve()
    if p.is_dir() and (_is_clip_folder(p) or _is_clips_root(p)):
        from endomix.ingest.clips import find_clips, load_clip

        for found in find_clips([p]):
            clip = found if hasattr(found, "clip_id") else load_clip(found)
            for i in range(0, _clip_len(clip), video_stride):
                raw.append({"kind": "clip", "path": str(clip.path), "index": i,
                            "name": f"{clip.clip_id}_f{i:06d}"})
    elif p.is_dir():
        images = _images_in(p)
        if not images:
            raise InputError(f"folder {p} holds no images ({', '.join(IMAGE_EXTS)}) and no clips")
        raw += [{"kind": "image", "path": str(f), "index": 0, "name": f.stem} for f in images]
    elif p.suffix.lower() in IMAGE_EXTS:
        raw.append({"kind": "image", "path": str(p), "index": 0, "name": p.stem})
    elif p.suffix.lower() in VIDEO_EXTS:
        n = video_frame_count(p)
        raw += [{"kind": "video", "path": str(p), "index": i, "name": f"{p.stem}_f{i:06d}"}
                for i in range(0, n, video_stride)]
    else:
        raise InputError(f"source {p} is not a folder, an image ({', '.join(IMAGE_EXTS)}) or a video "
                         f"({', '.join(VIDEO_EXTS)})")
    return raw


def _read_image(path: str) -> np.ndarray:
    img = imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read image {path}")
    return _to_rgb(img)


def _to_rgb(img: np.ndarray) -> np.ndarray:
    if img.dtype != np.uint8:
        img = (img.astype(np.float64) / np.iinfo(img.dtype).max * 255.0 + 0.5).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_video_frame(path: str, index: int) -> np.ndarray:
    cap = cv2.VideoCapture(video_path(path))
    if not cap.isOpened():
        raise InputError(f"cannot open video {path}")
    try:
        check_frame_size(path, cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        # Decode forward from the start rather than seek: seeking is not frame-exact for every codec,
        # and a unit must always read the same frame.
        frame = None
        for _ in range(index + 1):
            ok = cap.grab()
            if not ok:
                raise InputError(f"video {path} has no frame {index}")
        ok, frame = cap.retrieve()
        if not ok or frame is None:
            raise InputError(f"video {path}: frame {index} could not be decoded")
    finally:
        cap.release()
    return _to_rgb(frame)


def estimate_fov_mask(img: np.ndarray) -> np.ndarray:
    """Field of view of one endoscopic frame, by the clip detector (:func:`endomix.ingest.fov.detect_fov`).

    A single frame gives no temporal statistics, so this is the detector's darkness-only mask (the
    black border cut away, the largest lit region kept, its holes filled). Returns a full mask if
    that leaves less than 10% of the frame (a dark frame must not lose its content).
    """
    img = np.asarray(img)
    h, w = img.shape[:2]
    if max(h, w) > FOV_FULL_RES_MAX:
        # The opening's kernel grows with the frame, so a 4K frame costs ~40x a 640 px one at full
        # resolution; the border is found as well on a copy with a 1024 px long side.
        s = FOV_ANALYSIS_SIDE / max(h, w)
        small = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        mask, _ = detect_fov(small[None]).resized((w, h))
    else:
        mask = detect_fov(img[None]).mask
    if mask.mean() < 0.1:
        return np.ones(img.shape[:2], bool)
    return mask


def load_source(unit: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, int]:
    """Read one unit: (RGB uint8 frame, bool FOV mask, source frame index)."""
    kind, path, index = unit["kind"], unit["path"], int(unit.get("index", 0))
    if kind == "image":
        img = _read_image(path)
        return img, estimate_fov_mask(img), index
    if kind == "video":
        img = _read_video_frame(path, index)
        return img, estimate_fov_mask(img), index
    if kind == "clip":
        from endomix.ingest.clips import load_clip

        clip = load_clip(path)
        img = clip.read_frame(index)
        mask = _clip_mask(clip)
        if mask.shape != img.shape[:2]:
            raise InputError(f"clip {path}: fov_mask.png is {mask.shape[::-1]} but frames are "
                             f"{img.shape[1::-1]}; re-run `endomix clip`")
        meta = getattr(clip, "meta", None)
        ids = meta.get("source_frame_indices") if isinstance(meta, dict) else None
        src_index = int(ids[index]) if ids and index < len(ids) else index
        return img, mask, src_index
    raise InputError(f"unknown source kind {kind!r} in work unit {json.dumps(unit)}")


def square_crop_resize(img: np.ndarray, mask: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Crop the FOV's bounding square (zero-padded where it leaves the frame) and resize to size x size.

    The square is centred on the FOV's bounding box with side max(box width, box height), so the
    whole field of view is kept at one scale in x and y; padding lies outside the mask. The image
    is resized with INTER_AREA (shrinking) or INTER_LINEAR (enlarging), the mask with nearest.
    """
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise InputError("the field-of-view mask is empty")
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()) + 1, int(ys.min()), int(ys.max()) + 1
    side = max(x1 - x0, y1 - y0)
    cx0 = (x0 + x1 - side) // 2
    cy0 = (y0 + y1 - side) // 2
    h, w = mask.shape
    crop = np.zeros((side, side, 3), np.uint8)
    mcrop = np.zeros((side, side), np.uint8)
    sx0, sy0 = max(cx0, 0), max(cy0, 0)
    sx1, sy1 = min(cx0 + side, w), min(cy0 + side, h)
    crop[sy0 - cy0:sy1 - cy0, sx0 - cx0:sx1 - cx0] = img[sy0:sy1, sx0:sx1]
    mcrop[sy0 - cy0:sy1 - cy0, sx0 - cx0:sx1 - cx0] = mask[sy0:sy1, sx0:sx1]
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    out = cv2.resize(crop, (size, size), interpolation=interp)
    mout = cv2.resize(mcrop, (size, size), interpolation=cv2.INTER_NEAREST).astype(bool)
    out[~mout] = 0  # nothing outside the FOV: the black border is the same in every frame
    return out, mout
