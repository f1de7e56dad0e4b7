"""The seed probe: whether SIFT can seed a clip, judged from a few of its frames before any matching.

``--matcher auto`` resolves to a hybrid seed (SIFT on every pair, ALIKED + LightGlue where SIFT is
weak, or on every pair on a GPU: ``matchers.choose_matcher``). On smooth texture SIFT finds few
keypoints, and their labels are both fewer and less accurate than a learned matcher's alone: on the
SimCol3D sample SIFT gave 366 labels per pair at 90.6% within 3 px, ALIKED + LightGlue alone 1,679
at 95.8%, and the union of both 94.1% (docs/sfm.md, "Learned seeds"). Pairs with few SIFT matches do
not reveal it: SIFT's matches there are as consistent with the epipolar geometry as on the
simulator (median residual 0.51 px against 0.60), only sparse.

:func:`sift_density` counts SIFT's keypoints per 10,000 px of the (eroded) FOV on 8 frames spread
over the clip, at 384 px; :func:`probe_seed` switches a probed hybrid seed to its learned matcher alone
when the median is below ``probe_min_sift_density`` and says why. A frame whose SIFT detection hit
``sift.max_keypoints`` counts as dense whatever its area (a large frame is not smooth because the
budget ran out). It costs SIFT detection on 8 frames: under a second at 384 px on 2 cores.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from endomix.features.config import HYBRID_MATCHERS, MatchingConfig

PROBE_FRAMES = 8
PROBE_SIDE = 384


@dataclass(frozen=True)
class SiftDensity:
    """SIFT keypoints per 10,000 px of FOV on the probed frames (median) and what it came from."""

    density: float
    keypoints_median: float
    frames: int
    capped: bool        # the median frame hit sift.max_keypoints


def sift_density(frames: list[np.ndarray], mask: np.ndarray, m: MatchingConfig, erode_px: int,
                 n: int = PROBE_FRAMES) -> SiftDensity:
    """SIFT (``m.sift``'s detector) on ``n`` frames evenly spread over the clip, inside ``mask``, the
    frames scaled down to ``PROBE_SIDE`` px on their larger side."""
    import cv2

    from endomix.features.sift import detect_sift
    from endomix.geometry import erode_mask

    idx = np.unique(np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int))
    # at PROBE_SIDE px whatever the clip's size: SIFT's keypoint count grows slower than the pixel count
    # (the sinus sample: 150 keypoints a frame at 384 px, 710 at 960), so a density is only comparable
    # at one scale
    h, w = mask.shape
    s = min(1.0, PROBE_SIDE / max(h, w))
    size = (max(1, round(w * s)), max(1, round(h * s)))
    small = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0 if s < 1 else mask
    erode = max(1, round(erode_px * s)) if erode_px else 0
    area = float(erode_mask(small, erode).sum())
    counts = np.array([len(detect_sift(cv2.resize(frames[i], size, interpolation=cv2.INTER_AREA) if s < 1
                                       else frames[i], small, m.sift.max_keypoints, m.sift.contrast, erode)[0])
                       for i in idx], np.float64)
    med = float(np.median(counts))
    capped = med >= 0.95 * m.sift.max_keypoints
    return SiftDensity(med / max(area, 1.0) * 1e4, med, int(len(idx)), bool(capped))


def probe_seed(m: MatchingConfig, frames: list[np.ndarray], mask: np.ndarray,
               erode_px: int) -> tuple[MatchingConfig, str | None]:
    """The seed for this clip: ``m`` unchanged (and None), unless it is a probed hybrid and SIFT is
    sparse here, then its learned matcher alone on every pair, and the reason."""
    if not m.probe or m.matcher not in HYBRID_MATCHERS or m.probe_min_sift_density <= 0:
        return m, None
    d = sift_density(frames, mask, m, erode_px)
    learned = m.matcher.split("+", 1)[1]
    if d.capped or d.density >= m.probe_min_sift_density:
        return m, (f"seed probe: SIFT finds {d.density:.0f} keypoints per 10,000 FOV px (median of {d.frames} "
                   f"frames, >= {m.probe_min_sift_density:g}): {m.matcher} kept")
    return (replace(m, matcher=learned, hybrid_all_pairs=False),
            f"seed probe: SIFT finds only {d.density:.0f} keypoints per 10,000 FOV px (median of {d.frames} "
            f"frames, < {m.probe_min_sift_density:g}: smooth texture), so {learned} alone on every pair")
