"""Every kornia LoFTR call of the toolkit: weights, device, batching and coordinate conventions.

kornia returns LoFTR keypoints in the reference implementation's frame (pixel centres at +0.5), on
the resized matching image; :meth:`LoftrMatcher.match_pairs` converts them to our integer-centre
pixels of the clip frames. LoFTR refines only its second image (``keypoints0`` stay on the 8 px
coarse grid), so with ``both_directions`` each pair also runs swapped and both results are kept:
every image then gets sub-pixel coordinates, and keypoint merging fuses the two.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from endomix.errors import InputError, MissingDependencyError
from endomix.features.config import LoftrConfig
from endomix.features.device import resolve_device
from endomix.features.types import MatchResult
from endomix.geometry import scale_points

__all__ = ["LoftrMatcher", "find_weights", "load_loftr", "resolve_device", "weight_candidates"]

log = logging.getLogger(__name__)

WEIGHTS_NAME = "loftr_outdoor.ckpt"


def weight_candidates(weights: str | os.PathLike | None = None) -> list[Path]:
    """Where LoFTR weights are looked for, in order (endomix.weights): --weights, $ENDOMIX_WEIGHTS_DIR,
    kornia's torch hub cache, ~/.cache."""
    from endomix.weights import candidate_dirs

    return [p if (source == "explicit" and not p.is_dir()) else p / WEIGHTS_NAME
            for source, p in candidate_dirs("loftr", weights)]


def find_weights(weights: str | os.PathLike | None = None) -> Path | None:
    """The first existing LoFTR weights file, or None."""
    from endomix.weights import find

    r = find("loftr", weights)
    return r.files["model"] if r is not None else None


def _random_init(model, seed: int) -> None:
    """Deterministic random weights without touching torch's global RNG."""
    import torch

    g = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        for name, p in sorted(model.named_parameters()):
            # The inits LoFTR's own modules use: kaiming-normal (fan_out) convolutions in the
            # backbone, xavier-uniform matrices in the transformers, zero biases, unit norm scales.
            if p.ndim == 4:
                fan_out = p.shape[0] * int(np.prod(p.shape[2:]))
                p.copy_(torch.randn(p.shape, generator=g) * math.sqrt(2.0 / fan_out))
            elif p.ndim > 1:
                a = math.sqrt(6.0 / (p.shape[0] + int(np.prod(p.shape[1:]))))
                p.copy_((torch.rand(p.shape, generator=g) * 2 - 1) * a)
            elif name.endswith("bias"):
                p.zero_()
            else:
                p.fill_(1.0)  # norm-layer scales


def load_loftr(weights: str | None = None, allow_random: bool = False, download: bool = True,
               min_conf: float = 0.2, seed: int = 0):
    """A kornia LoFTR in eval mode with outdoor weights (local file, or kornia's download).

    ``allow_random`` gives random weights (tests and speed benchmarks only). Without weights a
    one-line :class:`MissingDependencyError` names the file to provide.
    """
    import copy

    import kornia.feature as KF
    import torch

    cfg = copy.deepcopy(KF.loftr.loftr.default_cfg)
    cfg["match_coarse"]["thr"] = float(min_conf)
    model = KF.LoFTR(pretrained=None, config=cfg)
    path = find_weights(weights)
    if weights and path is None:
        raise MissingDependencyError(f"LoFTR weights not found at {Path(weights).expanduser()}; pass an "
                                     "existing checkpoint with --weights, or use --matcher sift (works "
                                     "offline)")
    if path is not None:
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
            model.load_state_dict(ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else ckpt)
        except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same one-line advice
            raise InputError(f"LoFTR weights at {path} could not be loaded ({type(exc).__name__}); "
                             f"replace the file with kornia's {WEIGHTS_NAME}") from None
        log.info("LoFTR weights: %s", path)
        return model.eval()
    if allow_random:
        log.warning("LoFTR IS RUNNING WITH RANDOM WEIGHTS (matching.loftr.allow_random): matches are meaningless; "
                    "use this for tests and speed benchmarks only")
        _random_init(model, seed)
        return model.eval()
    if download:
        log.info("no local LoFTR weights; trying kornia's download")
        try:
            # kornia/torch.hub print retries on stderr; the one-line error below says it all.
            with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
                warnings.simplefilter("ignore")
                ref = KF.LoFTR(pretrained="outdoor", config=cfg)
            return ref.eval()
        except Exception as exc:  # noqa: BLE001 - offline machines fail in many ways
            log.debug("LoFTR download failed: %s", exc)
    target = weight_candidates(None)[0]
    raise MissingDependencyError(f"LoFTR weights not found: put kornia's {WEIGHTS_NAME} at {target} (or pass "
                                 "--weights PATH); --matcher sift works offline")


class LoftrMatcher:
    """Dense LoFTR matching of many pairs of one clip, batched, optionally in both directions."""

    name = "loftr"

    def __init__(self, model, device: str = "cpu", batch: int = 4, both_directions: bool = True,
                 max_side: int = 640):
        self.model = model.to(device)
        self.device = device
        self.batch = max(1, int(batch))
        self.both_directions = both_directions
        self.max_side = max_side

    @classmethod
    def from_config(cls, cfg: LoftrConfig, weights: str | None = None, device: str = "cpu",
                    seed: int = 0) -> LoftrMatcher:
        """Build from the ``matching.loftr`` table (``seed``: random weights, ``allow_random`` only)."""
        model = load_loftr(weights, cfg.allow_random, cfg.download, cfg.min_conf, seed)
        return cls(model, device, cfg.batch, cfg.both_directions, cfg.max_side)

    def _size(self, h: int, w: int) -> tuple[int, int]:
        s = min(1.0, self.max_side / max(h, w))
        return max(8, int(round(h * s / 8)) * 8), max(8, int(round(w * s / 8)) * 8)

    def _prepare(self, frames: Sequence[np.ndarray]):
        import torch

        h, w = frames[0].shape[:2]
        hh, ww = self._size(h, w)
        grays = []
        for f in frames:
            g = cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)
            if (hh, ww) != (h, w):
                g = cv2.resize(g, (ww, hh), interpolation=cv2.INTER_AREA)
            grays.append(g)
        t = torch.from_numpy(np.stack(grays)).float().div_(255.0)[:, None]
        return t, (w / ww, h / hh)

    def match_pairs(self, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray],
                    pairs: np.ndarray) -> list[MatchResult]:
        """Match every pair; one MatchResult per pair, coordinates in the clip frames' pixels."""
        import torch

        from endomix.progress import progress

        imgs, (sx, sy) = self._prepare(frames)
        jobs = [(p, int(a), int(b), False) for p, (a, b) in enumerate(pairs)]
        if self.both_directions:
            jobs += [(p, int(b), int(a), True) for p, (a, b) in enumerate(pairs)]
        parts: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = [[] for _ in range(len(pairs))]
        chunks = [jobs[i:i + self.batch] for i in range(0, len(jobs), self.batch)]
        for chunk in progress(chunks, desc="loftr", total=len(chunks)):
            i0 = torch.stack([imgs[j[1]] for j in chunk]).to(self.device)
            i1 = torch.stack([imgs[j[2]] for j in chunk]).to(self.device)
            with torch.inference_mode():
                out = self.model({"image0": i0, "image1": i1})
            k0 = out["keypoints0"].double().cpu().numpy() - 0.5  # reference frame -> integer centres
            k1 = out["keypoints1"].double().cpu().numpy() - 0.5
            conf = out["confidence"].float().cpu().numpy()
            bidx = out["batch_indexes"].cpu().numpy()
            for bi, (p, _, _, swapped) in enumerate(chunk):
                sel = bidx == bi
                a_xy = scale_points(k0[sel], sx, sy).astype(np.float32)
                b_xy = scale_points(k1[sel], sx, sy).astype(np.float32)
                if swapped:
                    a_xy, b_xy = b_xy, a_xy
                parts[p].append((a_xy, b_xy, conf[sel]))
        results = []
        for pp in parts:
            results.append(MatchResult(np.concatenate([q[0] for q in pp]).reshape(-1, 2),
                                       np.concatenate([q[1] for q in pp]).reshape(-1, 2),
                                       np.concatenate([q[2] for q in pp])))
        return results

    def match(self, img0: np.ndarray, img1: np.ndarray, mask0: np.ndarray, mask1: np.ndarray) -> MatchResult:
        """Match one pair (the DenseMatcher interface)."""
        return self.match_pairs([img0, img1], [mask0, mask1], np.array([[0, 1]]))[0]
