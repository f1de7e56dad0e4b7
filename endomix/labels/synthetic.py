"""Synthetic pairs: random homographies (optionally with a smooth elastic field) applied to real frames.

Each source frame (one work unit, see :mod:`endomix.labels.sources`) is cropped to its field of
view's bounding square and resized to ``size x size``. For each of ``pairs_per_image`` pairs a
homography ``H`` (source pixel -> target pixel, integer pixel centres) is drawn from the unit's
generator: a similarity about the image centre (rotation ``U(-r, r)`` degrees, scale log-uniform in
``[1/s, s]``, translation ``U(-t, t) * size`` in x and y) followed by independent moves of the four
image corners by ``U(-p, p) * size`` in x and y; ``H`` is the exact 4-point homography from the image
corners to the moved corners (``cv2.getPerspectiveTransform``).

A draw is rejected and redrawn (at most ``max_retries`` times) when the moved quad is not convex
or flips orientation, when the local distortion over the source FOV is too strong (the ratio of the
singular values of H's Jacobian exceeds ``max_anisotropy``, or its determinant, the local area
change, leaves ``area_ratio``), or when less than ``min_overlap`` of the source FOV lands inside the
target FOV. A pair whose every draw fails is skipped (counted in the clip's ``quality`` and, as
requested minus written pairs, in the manifest); a unit with no pair left is a recorded failure.

The target is ``cv2.warpPerspective(src, H, flags=INTER_LINEAR, borderValue=0)``, i.e.
``target(y) = src(H^-1 y)`` with OpenCV's integer-centre convention, the same as ours. The target
mask is the source FOV eroded by 1 px, warped with nearest neighbour (so every target pixel kept has
all four bilinear neighbours inside the source FOV), and intersected with the camera FOV (the same
endoscope, so the same black border; ``mask_target_with_fov``). Pixels outside it are zeroed.

Correspondences are sampled on the target: ``corr_per_pair`` distinct valid target pixels chosen at
random, each jittered by ``U(-0.5, 0.5)`` px (so coordinates are not integers), mapped back exactly
by ``x_s = H^-1 y``; points whose source position falls outside the source FOV are dropped. They
are therefore exact by construction (to float32 rounding, ~3e-5 px at 384 px).

With ``elastic`` on, a smooth backward field ``B`` (target pixel -> pre-elastic position; Gaussian-
smoothed noise, maximum displacement ``elastic_alpha`` px, smoothness ``elastic_sigma`` px) follows
the homography: ``target(y) = src(H^-1 B(y))``, rendered in one ``cv2.remap`` from the source (no
double resampling), and each correspondence is ``x_s = H^-1 B(y)`` with ``B`` bilinearly
interpolated at the jittered ``y``, again exact by construction rather than a numerical inversion.
The stored homography is then the rigid part only (the clip's quality says ``elastic``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.executors import ExecutorConfig
from endomix.geometry import bilinear_sample, inside_mask, project_h
from endomix.labels.sources import collect_sources, load_source, square_crop_resize
from endomix.shards.builder import BuildSpec, build_dataset
from endomix.shards.format import ClipRecord

log = logging.getLogger(__name__)

# Keys that say where the build runs, not what it writes: left out of the build key so that a
# build resumed with another --workers is still the same build.
_EXECUTION_KEYS = ("workers", "executor")
# Smaller source frames are refused: upsampled to --size they give pairs with nothing to match.
MIN_SOURCE_SIDE = 16
# How a unit whose frame was fine but whose every draw missed the ranges fails: not a bad input.
NO_WARP = "no acceptable warp"


@dataclass(frozen=True)
class SyntheticConfig:
    """Settings of ``endomix build-synthetic`` (TOML table ``[build_synthetic]``)."""

    size: int = 384
    pairs_per_image: int = 4
    seed: int = 0
    domain: str = "synthetic"
    corr_per_pair: int = 2000
    corner_perturb: float = 0.15  # each corner moves by U(-p, p) * size in x and in y
    translation: float = 0.1  # U(-t, t) * size in x and in y
    rotation_deg: float = 30.0  # U(-r, r)
    scale: float = 1.3  # log-uniform in [1/s, s]
    max_anisotropy: float = 3.0  # largest / smallest singular value of H's Jacobian over the source FOV
    area_ratio: tuple[float, float] = (0.4, 2.5)  # allowed det(J) (local area change) over the source FOV
    min_overlap: float = 0.3  # share of the source FOV that must land inside the target FOV
    max_retries: int = 20  # draws per pair before the pair is skipped
    elastic: bool = False
    elastic_alpha: float = 4.0  # maximum displacement of the elastic field, px
    elastic_sigma: float = 24.0  # smoothness of the elastic field, px
    mask_target_with_fov: bool = True  # the target keeps the camera's FOV (same endoscope)
    video_stride: int = 10  # every k-th frame of a video or clip source
    encoding: Literal["png", "jpeg", "raw"] = "png"
    jpeg_quality: int = 95
    images_per_shard: int = 64
    workers: int = 1
    executor: Literal["local", "ray"] = "local"

    def validate(self) -> None:
        """Reject values that cannot give a sensible build."""
        if self.size < 16:
            raise InputError(f"size must be at least 16 px, got {self.size}")
        if self.pairs_per_image < 1:
            raise InputError(f"pairs_per_image must be at least 1, got {self.pairs_per_image}")
        if self.corr_per_pair < 1:
            raise InputError(f"corr_per_pair must be at least 1, got {self.corr_per_pair}")
        if self.scale < 1.0:
            raise InputError(f"scale must be >= 1 (scales are drawn in [1/s, s]), got {self.scale}")
        for name in ("corner_perturb", "translation", "rotation_deg", "elastic_alpha"):
            if getattr(self, name) < 0:
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.elastic_sigma <= 0:
            raise InputError(f"elastic_sigma must be > 0, got {self.elastic_sigma}")
        lo, hi = self.area_ratio
        if not 0 < lo <= 1 <= hi:
            raise InputError(f"area_ratio must be [lo, hi] with 0 < lo <= 1 <= hi, got {[lo, hi]}")
        if self.max_anisotropy < 1:
            raise InputError(f"max_anisotropy must be >= 1, got {self.max_anisotropy}")
        if not 0 <= self.min_overlap <= 1:
            raise InputError(f"min_overlap is a share of the FOV and must be in [0, 1], got {self.min_overlap}")
        if self.max_retries < 1:
            raise InputError(f"max_retries must be at least 1, got {self.max_retries}")
        if self.images_per_shard < 1:
            raise InputError(f"images_per_shard must be at least 1, got {self.images_per_shard}")
        if self.video_stride < 1:
            raise InputError(f"video_stride must be at least 1, got {self.video_stride}")
        if not 1 <= self.jpeg_quality <= 100:
            raise InputError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")


@dataclass
class SyntheticPair:
    """One accepted warp: the target image and mask, H, correspondences and its quality figures."""

    image: np.ndarray
    mask: np.ndarray
    H: np.ndarray
    corr: np.ndarray
    retries: int
    overlap: float
    anisotropy: float
    area_range: tuple[float, float]
    field: np.ndarray | None = None  # (2, size, size) backward displacement B(y) - y, when elastic


# --------------------------------------------------------------------------------------------------
# Geometry of one draw
# --------------------------------------------------------------------------------------------------

def image_corners(size: int) -> np.ndarray:
    """Corners of the image extent [-0.5, size-0.5]^2 (integer pixel centres), clockwise from top-left."""
    lo, hi = -0.5, size - 0.5
    return np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], dtype=np.float64)


def sample_homography(rng: np.random.Generator, size: int, cfg: SyntheticConfig) -> np.ndarray:
    """Draw one H: similarity about the image centre, then independent corner moves (see module doc)."""
    c = (size - 1) / 2.0
    ang = math.radians(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg))
    ls = math.log(cfg.scale)
    s = math.exp(rng.uniform(-ls, ls))
    t = rng.uniform(-cfg.translation, cfg.translation, 2) * size
    pert = rng.uniform(-cfg.corner_perturb, cfg.corner_perturb, (4, 2)) * size
    R = s * np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    src = image_corners(size)
    dst = (src - c) @ R.T + c + t + pert
    # OpenCV solves the 4-point homography from float32 corners: H is exact for the corners as rounded
    # (within 2e-5 px of the drawn ones at 384 px); the warp and the labels use that same H.
    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))


def _quad_ok(H: np.ndarray, size: int) -> bool:
    """The image square maps to a convex quad of the same orientation, all in front (w > 0)."""
    src = image_corners(size)
    w = src @ H[2, :2] + H[2, 2]
    if np.any(w <= 0):
        return False
    q = project_h(H, src)
    e = np.roll(q, -1, axis=0) - q
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(cross > 0))


def jacobian_figures(H: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: singular-value ratio (anisotropy) and determinant (area change) of H's Jacobian."""
    x, y = xy[:, 0], xy[:, 1]
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    u = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w
    v = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w
    a = (H[0, 0] - u * H[2, 0]) / w
    b = (H[0, 1] - u * H[2, 1]) / w
    c = (H[1, 0] - v * H[2, 0]) / w
    d = (H[1, 1] - v * H[2, 1]) / w
    det = a * d - b * c
    # Singular values of [[a, b], [c, d]] in closed form.
    fro = a * a + b * b + c * c + d * d
    disc = np.sqrt(np.maximum(fro * fro - 4 * det * det, 0.0))
    s1 = np.sqrt((fro + disc) / 2)
    s2 = np.sqrt(np.maximum((fro - disc) / 2, 0.0))
    with np.errstate(divide="ignore"):
        aniso = np.where(s2 > 0, s1 / np.maximum(s2, 1e-300), np.inf)
    return aniso, det


def elastic_field(rng: np.random.Generator, size: int, alpha: float, sigma: float) -> np.ndarray:
    """A smooth random backward displacement (2, size, size), float64, max |d| = alpha px.

    Gaussian noise is smoothed with std ``sigma`` px. For speed the noise lives on a grid ``f`` times
    coarser (``f = max(1, sigma // 4)``), is smoothed there with ``sigma / f`` and upsampled
    bilinearly; the result, sampled at pixel centres, *is* the field (between centres it is
    interpolated bilinearly, here and when labels are made).
    """
    f = max(1, int(sigma // 4))
    n = max(2, -(-size // f) + 1)
    noise = rng.standard_normal((2, n, n))
    sm = np.stack([cv2.GaussianBlur(noise[k], (0, 0), sigma / f, borderType=cv2.BORDER_REFLECT)
                   for k in range(2)])
    up = np.stack([cv2.resize(sm[k], (size, size), interpolation=cv2.INTER_LINEAR) for k in range(2)])
    peak = float(np.sqrt((up ** 2).sum(axis=0)).max())
    return up * (alpha / peak) if peak > 0 else np.zeros_like(up)


# --------------------------------------------------------------------------------------------------
# One pair
# --------------------------------------------------------------------------------------------------

def _grid_points(mask: np.ndarray, n: int) -> np.ndarray:
    """Pixel centres of ``mask`` on a stride grid of about n x n points."""
    step = max(1, mask.shape[0] // n)
    ys, xs = np.nonzero(mask[::step, ::step])
    return np.stack([xs * step, ys * step], axis=1).astype(np.float64)


def _score(H: np.ndarray, size: int, cfg: SyntheticConfig, jac_pts: np.ndarray, ov_pts: np.ndarray,
           cam_fov: np.ndarray) -> tuple[bool, float, float, tuple[float, float]]:
    """(accepted, overlap, worst anisotropy, (min, max) area change) of one draw."""
    if not _quad_ok(H, size):
        return False, 0.0, math.inf, (0.0, math.inf)
    aniso, det = jacobian_figures(H, jac_pts)
    amax = float(aniso.max())
    area = (float(det.min()), float(det.max()))
    target = cam_fov if cfg.mask_target_with_fov else np.ones_like(cam_fov)
    overlap = float(inside_mask(target, project_h(H, ov_pts)).mean())
    ok = (amax <= cfg.max_anisotropy and cfg.area_ratio[0] <= area[0] and area[1] <= cfg.area_ratio[1]
          and overlap >= cfg.min_overlap)
    return ok, overlap, amax, area


def make_pair(src: np.ndarray, src_mask: np.ndarray, rng: np.random.Generator, cfg: SyntheticConfig
              ) -> tuple[SyntheticPair | None, dict[str, Any]]:
    """Draw, check and render one synthetic pair from a ``size x size`` source and its FOV mask.

    Returns ``(pair, info)``; ``pair`` is None when all ``max_retries`` draws were rejected, and
    ``info`` then holds the best overlap seen and the number of draws.
    """
    size = src.shape[0]
    jac_pts = _grid_points(src_mask, 24)
    ov_pts = _grid_points(src_mask, 64)
    best = 0.0
    attempt = 0
    while True:  # bounded: at most max_retries draws
        H = sample_homography(rng, size, cfg)
        ok, overlap, aniso, area = _score(H, size, cfg, jac_pts, ov_pts, src_mask)
        best = max(best, overlap)
        if ok:
            break
        attempt += 1
        if attempt >= cfg.max_retries:
            return None, {"draws": cfg.max_retries, "best_overlap": best}
    Hinv = np.linalg.inv(H)
    # Eroding the source FOV (with the outside counted as background) before the nearest-neighbour
    # warp keeps only target pixels whose four bilinear neighbours all lie inside the source FOV.
    src_core = cv2.erode(src_mask.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                         borderValue=0)
    field = None
    if cfg.elastic:
        field = elastic_field(rng, size, cfg.elastic_alpha, cfg.elastic_sigma)
        xs, ys = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64))
        pre = np.stack([(xs + field[0]).ravel(), (ys + field[1]).ravel()], axis=1)
        back = project_h(Hinv, pre)
        mx = back[:, 0].reshape(size, size).astype(np.float32)
        my = back[:, 1].reshape(size, size).astype(np.float32)
        warped = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        wmask = cv2.remap(src_core, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    else:
        warped = cv2.warpPerspective(src, H, (size, size), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        wmask = cv2.warpPerspective(src_core, H, (size, size), flags=cv2.INTER_NEAREST,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if cfg.mask_target_with_fov:
        wmask &= src_mask.view(np.uint8)
    warped = cv2.bitwise_and(warped, warped, mask=wmask)  # zero outside the target mask
    mask_t = wmask.view(bool)
    corr = sample_correspondences(mask_t, src_mask, Hinv, rng, cfg.corr_per_pair, field)
    pair = SyntheticPair(image=warped, mask=mask_t, H=H, corr=corr, retries=attempt, overlap=overlap,
                         anisotropy=aniso, area_range=area, field=field)
    return pair, {"draws": attempt + 1, "best_overlap": best}


def sample_correspondences(mask_t: np.ndarray, mask_s: np.ndarray, Hinv: np.ndarray, rng: np.random.Generator,
                           n: int, field: np.ndarray | None = None) -> np.ndarray:
    """Up to ``n`` exact correspondences (M,4) float32 sampled on the target's valid pixels.

    Distinct valid target pixels are drawn at random and jittered by U(-0.5, 0.5) px (kept inside
    [0, size-1]); the source point is ``H^-1 y`` (or ``H^-1 B(y)`` with an elastic field). Points
    whose nearest source pixel is outside the source FOV, or whose jittered target left the target
    mask, are dropped.
    """
    h, w = mask_t.shape
    idx = np.flatnonzero(mask_t)
    if len(idx) == 0:
        return np.zeros((0, 4), np.float32)
    k = min(len(idx), n + n // 4 + 16)  # a margin for the few points dropped at the FOV border
    pick = idx[rng.choice(len(idx), size=k, replace=False)]
    yt = np.stack([pick % w, pick // w], axis=1).astype(np.float64)
    yt += rng.uniform(-0.5, 0.5, yt.shape)
    yt[:, 0] = np.clip(yt[:, 0], 0, w - 1)
    yt[:, 1] = np.clip(yt[:, 1], 0, h - 1)
    # yt lies in [0, size-1]^2 (clipped above), so clamping never moves a point
    pre = yt if field is None else yt + bilinear_sample(np.moveaxis(field, 0, -1), yt, outside="clamp")
    xs = project_h(Hinv, pre)
    keep = inside_mask(mask_s, xs) & inside_mask(mask_t, yt)
    out = np.concatenate([xs[keep], yt[keep]], axis=1)[:n]
    return out.astype(np.float32)


# --------------------------------------------------------------------------------------------------
# Producer and build
# --------------------------------------------------------------------------------------------------

def build_config_dict(cfg: SyntheticConfig) -> dict[str, Any]:
    """The config as recorded in the manifest and the build key (execution settings left out)."""
    d = to_dict(cfg)
    for k in _EXECUTION_KEYS:
        d.pop(k, None)
    return d


def produce_synthetic(unit: dict[str, Any], rng: np.random.Generator, cfg: SyntheticConfig
                      ) -> list[ClipRecord]:
    """Producer for :func:`endomix.shards.builder.build_dataset`: one source frame -> one ClipRecord.

    ``frames = [source, warp_1, ..., warp_k]``, pairs ``(0, j)``; ``frame_ids`` are all the source
    frame's index (the warps are views of the same instant, so the frame gap is 0).
    """
    img, mask, src_index = load_source(unit)
    h, w = img.shape[:2]
    if min(h, w) < MIN_SOURCE_SIDE:
        raise InputError(f"{unit['id']}: the source frame is {w}x{h} px; a source needs at least "
                         f"{MIN_SOURCE_SIDE} px a side (a tiny frame, upsampled, holds nothing to match)")
    inside = img[mask] if mask.any() else img.reshape(-1, img.shape[-1])
    if int(inside.max()) - int(inside.min()) < 2:
        raise InputError(f"{unit['id']}: the source frame is blank (one colour); not a usable source")
    src, smask = square_crop_resize(img, mask, cfg.size)
    if smask.mean() < 0.05:
        raise InputError(f"{unit['id']}: field of view covers under 5% of the frame; not a usable source")
    frames, masks, Hs, corrs = [src], [smask], [], []
    retries, overlaps, anisos, areas = [], [], [], []
    failed, best_failed = 0, []
    for _ in range(cfg.pairs_per_image):
        pair, info = make_pair(src, smask, rng, cfg)
        if pair is None or len(pair.corr) == 0:
            failed += 1
            best_failed.append(round(info["best_overlap"], 4))
            log.info("%s: no acceptable warp in %d draws (best overlap %.3f); pair skipped", unit["id"],
                     info["draws"], info["best_overlap"])
            continue
        frames.append(pair.image)
        masks.append(pair.mask)
        Hs.append(pair.H)
        corrs.append(pair.corr)
        retries.append(pair.retries)
        overlaps.append(round(pair.overlap, 4))
        anisos.append(round(pair.anisotropy, 4))
        areas.append([round(a, 4) for a in pair.area_range])
    if not Hs:
        raise InputError(f"{NO_WARP} for any of {cfg.pairs_per_image} pairs in {cfg.max_retries} "
                         f"draws each (best overlap {max(best_failed):.3f}, need {cfg.min_overlap}); relax "
                         "the ranges or lower min_overlap")
    n = len(frames)
    return [ClipRecord(
        clip_id=unit["id"],
        domain=unit.get("domain", cfg.domain),
        label_type="synthetic",
        frames=frames,
        fov_masks=masks,
        pairs=np.array([[0, j] for j in range(1, n)], dtype=np.int32),
        correspondences=corrs,
        homographies=np.stack(Hs),
        frame_ids=np.full(n, src_index, dtype=np.int64),
        source=unit["path"],
        provenance={"source": unit["path"], "kind": unit["kind"], "index": int(unit.get("index", 0)),
                    "source_frame": src_index, "generator": "endomix.labels.synthetic",
                    "config": build_config_dict(cfg)},
        quality={"retries": retries, "overlap": overlaps, "anisotropy": anisos, "area_change": areas,
                 "failed_pairs": failed, "failed_best_overlap": best_failed, "elastic": cfg.elastic},
    )]


def build_synthetic(sources: list[str | Path], out: str | Path, cfg: SyntheticConfig) -> dict[str, Any]:
    """Build (or resume) a synthetic-pair dataset in ``out`` from source paths; returns the manifest.

    The manifest's ``synthetic`` entry holds ``requested_pairs`` (units x pairs_per_image) and
    ``source_units``; :func:`failed_pairs` gives requested minus written pairs. A source path that
    cannot be read is listed in ``input_failures`` and the others are built.
    """
    input_failures: list[dict[str, str]] = []
    units = collect_sources(list(sources), cfg.domain, cfg.video_stride, failures=input_failures)
    if not units and input_failures:
        raise InputError(f"all {len(input_failures)} source(s) failed; first: {input_failures[0]['error']}")
    spec = BuildSpec(command="build-synthetic", config=build_config_dict(cfg), seed=cfg.seed,
                     units_per_shard=cfg.images_per_shard, encoding=cfg.encoding,
                     jpeg_quality=cfg.jpeg_quality)
    requested = len(units) * cfg.pairs_per_image
    return build_dataset(out, units, produce_synthetic, cfg, spec,
                         ExecutorConfig(kind=cfg.executor, workers=cfg.workers),
                         extra_manifest={"synthetic": {"requested_pairs": requested,
                                                       "source_units": len(units)},
                                         "input_failures": input_failures})


def failed_sources(manifest: dict[str, Any]) -> list[dict[str, Any]]:
    """Units that failed because their source frame could not be used (unreadable, too large, blank)."""
    return [f for f in manifest.get("failures") or [] if not str(f.get("reason", "")).startswith(NO_WARP)]


def failed_pairs(manifest: dict[str, Any]) -> int:
    """Pairs requested but not written (skipped after max_retries, or in failed units)."""
    return int(manifest["synthetic"]["requested_pairs"]) - int(manifest["totals"]["pairs"])
