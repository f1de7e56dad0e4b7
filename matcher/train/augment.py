"""Training augmentations of EndoMatcher pairs, on numpy arrays: the resize to the model size, a random
similarity warp and a smooth elastic deformation of the target (its points moved exactly), and the
photometric jitter of each image.

Augmentations (each with its own probability, see :class:`AugmentConfig`): brightness and contrast
jitter, linear motion blur and Gaussian noise on each image independently; elastic deformation of
the target image, with the target points moved by the same field (exactly, see
:func:`elastic_field` and :func:`invert_backward_map`). Every function takes its generator
explicitly.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.geometry import bilinear_sample, project_h


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation probabilities and strengths (the paper's: brightness +-20%, contrast +-30%)."""

    p_brightness: float = 0.5
    brightness: float = 0.2
    p_contrast: float = 0.5
    contrast: float = 0.3
    p_motion_blur: float = 0.2
    motion_blur_max: int = 9  # longest blur kernel, pixels at the model resolution
    p_noise: float = 0.2
    noise_std: float = 0.03  # largest noise standard deviation, image in [0, 1]
    p_elastic: float = 0.3
    elastic_alpha: float = 6.0  # largest displacement, pixels at the model resolution
    elastic_cells: int = 4  # control-grid cells per side: fewer = smoother
    # A random similarity warp of the target image (labels moved exactly). Off by default (the
    # paper has none); it removes the "nothing moved" shortcut of video pairs (docs/training.md).
    p_warp: float = 0.0
    warp_rotation_deg: float = 0.0  # rotation U(-r, r) about the image centre (0: rotation cost steps)
    warp_scale: float = 1.25  # scale log-uniform in [1/s, s]
    warp_shift: float = 0.15  # translation U(-f, f) * size in x and y

    def validate(self) -> None:
        for name in ("p_brightness", "p_contrast", "p_motion_blur", "p_noise", "p_elastic", "p_warp"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise InputError(f"config key 'data.augment.{name}' must be in [0, 1], got {v}")
        for name in ("brightness", "contrast", "noise_std"):
            if getattr(self, name) < 0:
                raise InputError(f"config key 'data.augment.{name}' must be >= 0, got {getattr(self, name)}")
        if self.motion_blur_max < 3:
            raise InputError("config key 'data.augment.motion_blur_max' must be at least 3")
        if self.elastic_cells < 1 or self.elastic_alpha < 0:
            raise InputError(
                "config keys 'data.augment.elastic_cells' >= 1 and 'elastic_alpha' >= 0 are needed"
            )
        if not (0 <= self.warp_rotation_deg <= 180 and self.warp_scale >= 1 and 0 <= self.warp_shift < 0.5):
            raise InputError("config keys 'data.augment.warp_rotation_deg' in [0, 180], 'warp_scale' >= 1 and "
                             "'warp_shift' in [0, 0.5) are needed")


# --------------------------------------------------------------------------------------------------
# Geometry of the resize and the elastic warp


def resize_pair_arrays(
    image: np.ndarray, mask: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Resize an RGB frame (area/linear) and its mask (nearest) to ``size x size``; returns the scales."""
    h, w = image.shape[:2]
    sx, sy = size / w, size / h
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    img = cv2.resize(image, (size, size), interpolation=interp)
    m = cv2.resize(mask.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST).astype(bool)
    return img, m, sx, sy


def elastic_field(rng: np.random.Generator, height: int, width: int, alpha: float, cells: int) -> np.ndarray:
    """A smooth random displacement field U (H,W,2) float32 with |U| <= about ``alpha`` pixels.

    Control values on a ``(cells+1)^2`` grid, upsampled bicubically: the field's slope is about
    ``2 alpha cells / size``, far below 1, which is what makes :func:`invert_backward_map` converge.
    """
    ctrl = rng.uniform(-alpha, alpha, size=(cells + 1, cells + 1, 2)).astype(np.float32)
    return cv2.resize(ctrl, (width, height), interpolation=cv2.INTER_CUBIC)


def invert_backward_map(
    U: np.ndarray, points: np.ndarray, iters: int = 30, tol: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Where points of the old image land after remapping with the backward map ``B(y) = y + U(y)``.

    Solves ``y + U(y) = p`` by the fixed-point iteration ``y <- p - U(y)`` (a contraction because U
    is smooth); returns the new positions (N,2) and a mask of those whose residual
    ``|y + U(y) - p|`` is below ``tol`` pixels. Points that do not converge are to be dropped.
    """
    p = np.asarray(points, dtype=np.float64)
    Uf = U.astype(np.float64)
    y = p.copy()
    for _ in range(iters):
        y = p - bilinear_sample(Uf, y, outside="clamp")
    resid = np.linalg.norm(y + bilinear_sample(Uf, y, outside="clamp") - p, axis=1)
    h, w = U.shape[:2]
    inside = (y[:, 0] >= 0) & (y[:, 0] <= w - 1) & (y[:, 1] >= 0) & (y[:, 1] <= h - 1)
    return y, (resid < tol) & inside


def apply_elastic(
    image: np.ndarray,
    mask: np.ndarray,
    points: np.ndarray,
    rng: np.random.Generator,
    alpha: float,
    cells: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Warp an image, its mask and points on it by one random smooth field; returns (img, mask, pts, ok).

    The image is remapped exactly with the backward map (new pixel y reads old position y + U(y));
    the points are moved by inverting that map numerically, so ``B(new) = old`` to within 0.05 px.
    """
    h, w = image.shape[:2]
    U = elastic_field(rng, h, w, alpha, cells)
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_x, map_y = gx + U[..., 0], gy + U[..., 1]
    img = cv2.remap(
        image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    m = cv2.remap(
        mask.astype(np.uint8),
        map_x,
        map_y,
        interpolation=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    ).astype(bool)
    new_pts, ok = invert_backward_map(U, points)
    return img, m, new_pts, ok


def random_similarity(rng: np.random.Generator, size: int, rotation_deg: float, scale: float,
                      shift: float) -> np.ndarray:
    """A 3x3 similarity (old target pixel -> new pixel, integer centres) about the image centre.

    Rotation ``U(-r, r)`` degrees, scale log-uniform in ``[1/s, s]``, translation ``U(-f, f) * size``;
    all four numbers are drawn whatever the settings, so the stream does not depend on them.
    """
    u = rng.uniform(-1.0, 1.0, size=4)
    a = np.deg2rad(rotation_deg) * u[0]
    k = float(np.exp(np.log(scale) * u[1]))
    c = (size - 1) / 2.0
    t = shift * size * u[2:]
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * k
    H = np.eye(3)
    H[:2, :2] = R
    H[:2, 2] = c + t - R @ np.array([c, c])
    return H


def apply_warp(
    image: np.ndarray, mask: np.ndarray, points: np.ndarray, H: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp an image (linear), its mask (nearest) and points on it by the homography ``H`` (old -> new).

    OpenCV's ``warpPerspective`` puts pixel centres at integers, as we do, so ``new(H p) = old(p)``;
    pixels that come from outside the old image are black and outside the mask.
    """
    h, w = image.shape[:2]
    img = cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    m = cv2.warpPerspective(mask.astype(np.uint8), H, (w, h), flags=cv2.INTER_NEAREST,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    return img, m, project_h(H, np.asarray(points, np.float64).reshape(-1, 2))


# --------------------------------------------------------------------------------------------------
# Photometric augmentations (float32 images in [0, 1])


def motion_blur_kernel(rng: np.random.Generator, max_len: int) -> np.ndarray:
    """A normalised linear blur kernel of random odd length in [3, max_len] and random angle."""
    length = int(rng.integers(1, max_len // 2 + 1)) * 2 + 1
    length = min(length, max_len if max_len % 2 else max_len - 1)
    angle = rng.uniform(0.0, np.pi)
    k = np.zeros((length, length), np.float32)
    c = (length - 1) / 2.0
    dx, dy = np.cos(angle) * c, np.sin(angle) * c
    cv2.line(
        k,
        (int(round(c - dx)), int(round(c - dy))),
        (int(round(c + dx)), int(round(c + dy))),
        1.0,
        1,
        lineType=cv2.LINE_AA,
    )
    return k / max(float(k.sum()), 1e-6)


def photometric(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Brightness, contrast, motion blur and noise, each with its probability; float32 [0, 1] in and out.

    Every draw is made whether or not it is used, so the stream of draws (and thus every later
    augmentation) does not depend on which ones fired.
    """
    u = rng.uniform(size=4)
    b = rng.uniform(-cfg.brightness, cfg.brightness)
    c = rng.uniform(-cfg.contrast, cfg.contrast)
    kernel = motion_blur_kernel(rng, cfg.motion_blur_max)
    sd = rng.uniform(0.0, cfg.noise_std)
    noise_rng = np.random.default_rng(rng.integers(0, 2**63))
    out = img
    if u[0] < cfg.p_brightness:
        out = out * (1.0 + b)
    if u[1] < cfg.p_contrast:
        mean = out.mean(axis=(0, 1), keepdims=True)
        out = (out - mean) * (1.0 + c) + mean
    if u[2] < cfg.p_motion_blur:
        out = cv2.filter2D(
            np.ascontiguousarray(out, dtype=np.float32), -1, kernel, borderType=cv2.BORDER_REFLECT
        )
    if u[3] < cfg.p_noise and sd > 0:
        out = out + noise_rng.normal(0.0, sd, size=out.shape).astype(np.float32)
    return np.clip(out, 0.0, 1.0).astype(np.float32)
