"""Baselines for `endomix eval`: SIFT + FLANN (OpenCV) and LoFTR (kornia, through endomix/features/loftr.py).

Every method, EndoMatcher included, sees the same input: both images resized to ``size x size``
(the model input of the paper's protocol, 384 by default) with their FOV masks; matches are mapped
back to the original pixels with :func:`endomix.geometry.scale_points` and kept only where both ends
lie inside the FOV masks. A method object has ``name``, ``dense`` (whether it can predict a match
for an arbitrary source point, which PCK needs) and ``match(img0, img1, mask0, mask1) ->
MatchResult``. See docs/evaluation.md.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from endomix.geometry import erode_mask, inside_mask, scale_points
from matcher.inference import MatchResult, resize_pair_input

log = logging.getLogger(__name__)


def _to_original(xy: np.ndarray, size: int, shape: tuple[int, ...]) -> np.ndarray:
    return scale_points(xy, shape[1] / size, shape[0] / size).astype(np.float32).reshape(-1, 2)


class SiftFlannMatcher:
    """OpenCV SIFT (default detector settings, as the paper's baseline) + FLANN k-d tree, ratio test.

    Scores are ``1 - d1/d2`` (distance ratio of the two nearest neighbours).
    """

    name = "SIFT+FLANN"
    dense = False

    def __init__(self, size: int | None = 384, ratio: float = 0.8, max_keypoints: int = 0,
                 contrast: float = 0.04, trees: int = 5, checks: int = 50, erode_px: int = 2):
        self.size = size
        self.ratio = ratio
        self.max_keypoints = max_keypoints
        self.contrast = contrast
        self.trees = trees
        self.checks = checks
        self.erode_px = erode_px

    def _detect(self, img: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        from endomix.features.sift import detect_sift

        xy, des = detect_sift(img, mask, self.max_keypoints, self.contrast, self.erode_px)
        return xy, None if des is None else des.astype(np.float32)

    def match(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray) -> MatchResult:
        """Match one pair; coordinates in the original images."""
        size = self.size
        if size:
            im0, m0 = resize_pair_input(img0, mask0, size)
            im1, m1 = resize_pair_input(img1, mask1, size)
        else:
            im0, m0, im1, m1 = img0, mask0, img1, mask1
        k0, d0 = self._detect(im0, m0)
        k1, d1 = self._detect(im1, m1)
        xy0 = np.zeros((0, 2), np.float32)
        xy1 = xy0.copy()
        scores = np.zeros(0, np.float32)
        if d0 is not None and d1 is not None and len(d0) >= 2 and len(d1) >= 2:
            flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": self.trees}, {"checks": self.checks})
            knn = flann.knnMatch(d0, d1, k=2)
            good = [(m[0].queryIdx, m[0].trainIdx, m[0].distance / max(m[1].distance, 1e-12))
                    for m in knn if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
            if good:
                q, t, r = (np.array(v) for v in zip(*good, strict=True))
                xy0, xy1, scores = k0[q], k1[t], (1.0 - r).astype(np.float32)
        if size:
            xy0, xy1 = _to_original(xy0, size, img0.shape), _to_original(xy1, size, img1.shape)
        return MatchResult(xy0, xy1, scores, None, (img0.shape[1], img0.shape[0]),
                           (img1.shape[1], img1.shape[0]), self.name,
                           {"ratio": self.ratio, "size": size, "contrast": self.contrast},
                           {"n_keypoints": int(len(k0))})


class IdentityMatcher:
    """The trivial matcher that says nothing moved: ``x_t = x_s`` (in model-input pixels).

    Its matches are a grid (every ``stride`` model-input px, inside the source FOV eroded by 2 px and
    the target FOV); it is dense: :meth:`predict` returns the source points themselves (rescaled to the
    target image). A real matcher is only good where it beats this row.
    """

    name = "identity"
    dense = True

    def __init__(self, size: int = 384, stride: int = 8):
        self.size = size
        self.input_size = size
        self.stride = stride

    def match(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray) -> MatchResult:
        """Grid matches ``x_t = x_s``; coordinates in the original images."""
        _, m0 = resize_pair_input(img0, mask0, self.size)
        _, m1 = resize_pair_input(img1, mask1, self.size)
        g = np.arange(self.stride // 2, self.size, self.stride, dtype=np.float32)
        xy = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
        xy = xy[inside_mask(erode_mask(m0, 2), xy) & inside_mask(m1, xy)]
        return MatchResult(_to_original(xy, self.size, img0.shape), _to_original(xy, self.size, img1.shape),
                           np.ones(len(xy), np.float32), None, (img0.shape[1], img0.shape[0]),
                           (img1.shape[1], img1.shape[0]), self.name, {"size": self.size, "stride": self.stride},
                           {"n_keypoints": int(len(xy))})

    def predict(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray,
                xy0: np.ndarray) -> np.ndarray:
        """The source points, moved to the same model-input position in image 1 (original pixels)."""
        h0, w0 = img0.shape[:2]
        h1, w1 = img1.shape[:2]
        xy = scale_points(np.asarray(xy0, np.float64), self.size / w0, self.size / h0)
        return scale_points(xy, w1 / self.size, h1 / self.size).astype(np.float32)


class LoftrBaseline:
    """kornia LoFTR through :mod:`endomix.features.loftr` (weights found as build-sfm finds them).

    One direction per pair, as the reference implementation reports; matches outside either FOV
    mask are dropped. ``random=True`` gives random weights: plumbing and speed only (logged).
    """

    name = "LoFTR"
    dense = False

    def __init__(self, weights: str | None = None, random: bool = False, size: int = 384, device: str = "cpu",
                 min_conf: float = 0.2, download: bool = False, seed: int = 0):
        from endomix.features.device import resolve_device
        from endomix.features.loftr import LoftrMatcher, load_loftr

        model = load_loftr(weights, allow_random=random, download=download, min_conf=min_conf, seed=seed)
        self.size = size
        self.random = random
        self.inner = LoftrMatcher(model, resolve_device(device), batch=1, both_directions=False,
                                  max_side=size)
        if random:
            self.name = "LoFTR (random)"

    def match(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray) -> MatchResult:
        """Match one pair; coordinates in the original images."""
        im0, m0 = resize_pair_input(img0, mask0, self.size)
        im1, m1 = resize_pair_input(img1, mask1, self.size)
        r = self.inner.match(im0, im1, m0, m1)
        xy0 = np.asarray(r.xy0, np.float32).reshape(-1, 2)
        xy1 = np.asarray(r.xy1, np.float32).reshape(-1, 2)
        ok = inside_mask(m0, xy0) & inside_mask(m1, xy1)
        return MatchResult(_to_original(xy0[ok], self.size, img0.shape),
                           _to_original(xy1[ok], self.size, img1.shape),
                           np.asarray(r.scores, np.float32)[ok], None, (img0.shape[1], img0.shape[0]),
                           (img1.shape[1], img1.shape[0]), self.name,
                           {"size": self.size, "random": self.random}, {"n_raw": int(len(xy0))})


class LightGlueBaseline:
    """DISK or ALIKED + LightGlue through :mod:`endomix.features.lightglue` (weights as build-sfm finds them).

    Same protocol as the other baselines: both images at ``size x size`` with their FOV masks,
    matches mapped back to the original pixels. Sparse: PCK is scored at its own matches.
    """

    dense = False

    def __init__(self, features: str = "disk", weights: str | None = None, size: int = 384, device: str = "cpu",
                 max_keypoints: int = 2048, filter_threshold: float = 0.1):
        from endomix.features.device import resolve_device
        from endomix.features.lightglue import LightGlueMatcher

        self.size = size
        # erode_px 2: the same FOV erosion as the SIFT baseline
        self.inner = LightGlueMatcher(features, weights, resolve_device(device), max_keypoints=max_keypoints,
                                      filter_threshold=filter_threshold, max_side=max(size, 16), erode_px=2)
        self.name = {"disk": "DISK+LightGlue", "aliked": "ALIKED+LightGlue"}[features]

    def match(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray) -> MatchResult:
        """Match one pair; coordinates in the original images."""
        im0, m0 = resize_pair_input(img0, mask0, self.size)
        im1, m1 = resize_pair_input(img1, mask1, self.size)
        r = self.inner.match(im0, im1, m0, m1)
        return MatchResult(_to_original(r.xy0, self.size, img0.shape), _to_original(r.xy1, self.size, img1.shape),
                           np.asarray(r.scores, np.float32), None, (img0.shape[1], img0.shape[0]),
                           (img1.shape[1], img1.shape[0]), self.name, {"size": self.size, **self.inner.config},
                           {"n_keypoints": int(len(r))})
