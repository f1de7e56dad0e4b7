"""LoFTR seed matches through kornia: weights handling, batching both ways, merging, end to end."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from endomix.config import override
from endomix.errors import MissingDependencyError
from endomix.executors import ExecutorConfig
from endomix.features.loftr import LoftrMatcher, find_weights, load_loftr, weight_candidates
from endomix.features.matchers import match_clip
from endomix.labels.sfm.config import SfmConfig
from tests.test_build_sfm import make_clip

# Random weights give coarse scores below kornia's 0.2 threshold: accept every mutual match.
RANDOM = override(SfmConfig(seed=0), {"matching.matcher": "loftr", "matching.loftr.allow_random": True,
                                       "matching.loftr.download": False, "matching.loftr.min_conf": 0.0,
                                       "pairs.window": 1, "pairs.long_gaps": (), "labels.max_gap": 3,
                                       "labels.min_corr_per_pair": 8})


def _frames(bladder_frames: list[Path], n: int, size: int) -> tuple[list[np.ndarray], np.ndarray]:
    frames = [cv2.resize(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), (size, size),
                         interpolation=cv2.INTER_AREA) for p in bladder_frames[:n]]
    return frames, np.stack(frames).max(axis=0).max(axis=-1) > 20


def test_missing_weights_error_names_the_path(tmp_path, monkeypatch):
    with pytest.raises(MissingDependencyError, match="not found at .*nope.ckpt.*--matcher sift"):
        load_loftr(str(tmp_path / "nope.ckpt"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert weight_candidates()[0] == tmp_path / "th" / "hub" / "checkpoints" / "loftr_outdoor.ckpt"
    with pytest.raises(MissingDependencyError) as exc:
        load_loftr(None, allow_random=False, download=False)
    msg = str(exc.value)
    assert str(tmp_path / "th" / "hub" / "checkpoints" / "loftr_outdoor.ckpt") in msg and "sift" in msg
    assert "\n" not in msg


def test_local_checkpoint_loads_like_kornias_cache(tmp_path):
    import torch

    a = load_loftr(None, allow_random=True, download=False, seed=3)
    path = tmp_path / "loftr_outdoor.ckpt"
    torch.save({"state_dict": a.state_dict()}, path)
    b = load_loftr(str(path))
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)
    c = load_loftr(None, allow_random=True, download=False, seed=3)  # seeded random init is reproducible
    assert all(torch.equal(x, y) for x, y in zip(a.parameters(), c.parameters(), strict=True))


def test_loftr_matches_both_directions_and_merges(bladder_frames):
    frames, mask = _frames(bladder_frames, 2, 96)
    model = load_loftr(None, allow_random=True, download=False, min_conf=0.0)
    one_way = LoftrMatcher(model, batch=2, both_directions=False)
    two_way = LoftrMatcher(model, batch=2, both_directions=True)
    pairs = np.array([[0, 1]])
    r1 = one_way.match_pairs(frames, [mask, mask], pairs)[0]
    r2 = two_way.match_pairs(frames, [mask, mask], pairs)[0]
    assert len(r1) > 10 and len(r2) > len(r1)
    assert r2.xy0.dtype == np.float32 and r2.xy0.shape == (len(r2), 2)
    # one way, image 0 stays on LoFTR's 8 px coarse grid (8k in kornia's +0.5 frame, so 8k - 0.5 in
    # ours); the swapped run gives image 0 sub-pixel coordinates too
    assert np.allclose(np.mod(r1.xy0 + 0.5, 8.0), 0.0, atol=1e-4)
    assert not np.allclose(np.mod(r2.xy0 + 0.5, 8.0), 0.0, atol=1e-4)
    g = match_clip(two_way, frames, [mask, mask], pairs, cell_px=2.0, erode_px=2)
    m = g.matches[0]
    assert len(m) > 0 and len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)
    assert len(g.keypoints[0]) <= len(r2)
    assert np.all(g.keypoints[0] >= -0.5) and np.all(g.keypoints[0] <= 95.5)


def test_loftr_random_weights_end_to_end_reports_not_crashes(tmp_path, bladder_frames):
    from endomix.labels.sfm.build import build_sfm

    frames, mask = _frames(bladder_frames, 4, 96)
    clip = make_clip(tmp_path / "bladder_c0000", frames, mask, "bladder_c0000")
    man = build_sfm([clip], tmp_path / "ds", RANDOM, ExecutorConfig())
    # Random weights may or may not give a model; either way the build finishes and says which.
    assert man["totals"]["clips"] + len(man["failures"]) == 1
    if man["failures"]:
        assert man["failures"][0]["unit"] == "bladder_c0000" and man["failures"][0]["reason"]
    assert (tmp_path / "ds" / "manifest.json").is_file()


def test_loftr_real_weights_match_bladder(bladder_frames):
    path = find_weights()
    if path is None:
        pytest.skip(f"LoFTR weights not found at {', '.join(str(p) for p in weight_candidates())}")
    frames, mask = _frames(bladder_frames, 2, 256)
    m = LoftrMatcher(load_loftr(str(path)), batch=2)
    r = m.match_pairs(frames, [mask, mask], np.array([[0, 1]]))[0]
    assert len(r) > 100
    cv2.setRNGSeed(0)
    _, inl = cv2.findFundamentalMat(r.xy0.astype(np.float64), r.xy1.astype(np.float64), cv2.FM_RANSAC,
                                    2.0, 0.999)
    assert inl.mean() > 0.5
