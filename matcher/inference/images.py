"""Images, field-of-view masks, image sequences and pairs, and source keypoints (SIFT or grid).

Mask files are read by :func:`endomix.ingest.fov.read_mask` (re-exported by ``matcher.inference``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.imagefiles import imread
from endomix.paths import natural_sorted
from matcher.inference.config import MatchConfig

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def read_image(path: str | Path) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3)."""
    img = imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path}; pass a PNG or JPEG file")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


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
    named = [p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTS]
    # A frame name that is not a readable file (a broken link, a link loop) would silently drop a
    # frame and shift every pair after it: refuse it instead. Folders named like images are not frames.
    for p in named:
        if not p.is_file() and not p.is_dir():
            raise InputError(f"{p} in --sequence is not a readable file (a broken symlink or a symlink loop?); "
                             "fix or remove it")
    files = natural_sorted([p for p in named if p.is_file()])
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
