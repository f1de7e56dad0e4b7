"""The focal check (docs/sfm.md, "Focal check"): independent SIMPLE_PINHOLE self-calibrations of a
clip, and the self-audit's flag for a focal they do not support."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from endomix.config import override
from endomix.labels.sfm.config import SfmConfig
from endomix.report.audit import focal_check_flag

SINUS = "sinus-liu/bag_1/_start_004259_end_004629_stride_25_segment_13"
SINUS_F = 677.171  # the authors' reference focal at 1920 px


def _check(frames, mask, cfg) -> dict:
    """The focal check of a clip, seed-matched as build-sfm matches it (dense long gaps)."""
    from endomix.features.matchers import make_matcher, match_clip
    from endomix.labels.sfm.intrinsics import focal_check
    from endomix.labels.sfm.seed import seed_pairs

    graph = match_clip(make_matcher(cfg.matching, "cpu"), frames, [mask] * len(frames), seed_pairs(cfg, len(frames)),
                       cfg.matching.cell_px, cfg.mask_erode_px)
    need = cfg.mapping.need(len(frames))
    return focal_check(graph, frames, need, cfg.intrinsics.focal_check, cfg.mapping, 0, "test")


SIFT_CHECK = override(SfmConfig(), {"matching.matcher": "sift", "labels.max_gap": 20,
                                    "intrinsics.focal_check.factors": (1.2, 0.6, 0.35)})


def test_focal_check_flag_says_why():
    ok = {"determined": True, "median": 100.0, "focals": [99.0, 100.0, 101.0], "spread": 0.02,
          "max_spread": 0.1, "attempts": [{}, {}, {}]}
    assert focal_check_flag(105.0, ok) is None and focal_check_flag(91.0, ok) is None
    assert "+15%" in focal_check_flag(115.0, ok) and "-20%" in focal_check_flag(80.0, ok)
    bad = {**ok, "determined": False, "focals": [164.0, 580.5, 666.0], "spread": 3.06}
    assert focal_check_flag(100.0, bad).startswith("focal not determined by the clip")
    none = {**ok, "determined": False, "focals": [], "spread": None}
    assert "none mapped" in focal_check_flag(100.0, none)
    with pytest.raises(Exception, match="intrinsics.focal_check.max_spread"):
        override(SfmConfig(), {"intrinsics.focal_check.max_spread": 0.0}).validate()


def test_focal_check_on_a_simulated_clip_flags_a_wrong_focal(sim24):
    sim, frames, mask = sim24
    f_true = float(np.loadtxt(sim / "K.txt")[0, 0])
    chk = _check(frames, mask, SIFT_CHECK)
    # independent starts agree on this clip, near the truth
    assert chk["determined"] and len(chk["focals"]) >= 2, chk
    assert abs(chk["median"] / f_true - 1) < 0.05, chk
    assert focal_check_flag(f_true, chk) is None
    # a focal forced 25% long or short (e.g. --camera with a wrong K) is flagged
    assert focal_check_flag(1.25 * f_true, chk) and focal_check_flag(0.75 * f_true, chk)


def test_focal_check_on_a_subset_of_a_long_clip(sim24):
    """A clip longer than max_frames is checked on every k-th frame, k the smallest whose steps are
    SfM pairs: every 5th of a 150-frame clip (gaps 1-3 are pairs, 4 is not, 5 is), every other of the
    simulated 24-frame clip at max_frames 12, where the check still finds the true focal."""
    from endomix.features.types import KeypointGraph
    from endomix.labels.sfm.intrinsics import check_frames
    from endomix.labels.sfm.seed import seed_pairs

    cfg = SfmConfig()
    assert cfg.intrinsics.focal_check.factors and cfg.intrinsics.focal_check.max_frames == 20  # on by default

    def graph(n):
        return KeypointGraph([np.zeros((0, 2), np.float32)] * n, seed_pairs(cfg, n), [], [])

    assert np.array_equal(check_frames(graph(150), 40), np.arange(0, 150, 5))
    assert np.array_equal(check_frames(graph(35), 40), np.arange(35))
    assert np.array_equal(check_frames(graph(150), 0), np.arange(150))
    # no step that keeps the chain connected: every frame
    g = KeypointGraph([np.zeros((0, 2), np.float32)] * 60, np.array([[i, i + 1] for i in range(59)], np.int32), [], [])
    assert len(check_frames(g, 20)) == 60
    with pytest.raises(Exception, match="intrinsics.focal_check.max_frames"):
        override(SfmConfig(), {"intrinsics.focal_check.max_frames": 5}).validate()

    sim, frames, mask = sim24
    f_true = float(np.loadtxt(sim / "K.txt")[0, 0])
    chk = _check(frames, mask, override(SIFT_CHECK, {"intrinsics.focal_check.max_frames": 12}))
    assert chk["frames"] == 12 and chk["frame_step"] == 2
    assert chk["determined"] and abs(chk["median"] / f_true - 1) < 0.05, chk


def test_focal_check_on_the_real_sinus_clip(shared_data: Path):
    """35 real frames at 240 px with the dataset's mask: a wrong focal is flagged (the clip either does
    not determine its focal, which is flagged too, or determines one far from the wrong one)."""
    d = shared_data / SINUS
    if not d.is_dir():
        pytest.skip("sinus sample not present")
    w, h = 240, 135
    frames = [cv2.resize(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), (w, h), interpolation=cv2.INTER_AREA)
              for p in sorted(d.glob("0*.jpg"))]
    mask = cv2.resize(cv2.imread(str(d / "undistorted_mask.bmp"), cv2.IMREAD_GRAYSCALE), (w, h),
                      interpolation=cv2.INTER_NEAREST) > 127
    chk = _check(frames, mask, SIFT_CHECK)
    f_ref = SINUS_F * w / 1920
    for wrong in (0.6 * f_ref, 1.5 * f_ref):
        assert focal_check_flag(wrong, chk), (wrong, chk)


def test_self_audit_flags_the_focal_check(tmp_path):
    """`endomix audit DATASET` reads the build's focal check from the clip's quality and flags it."""
    from test_label_quality import _quality

    from endomix.report.audit import AuditConfig, audit_dataset
    from endomix.shards.builder import BuildSpec, build_dataset
    from endomix.shards.format import ClipRecord

    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(3)]
    corrs = [rng.uniform(2, 29, (n, 4)).astype(np.float32) for n in (50, 70)]
    qual = [_quality(len(c), rng) for c in corrs]
    chk = {"determined": True, "median": 20.0, "focals": [19.5, 20.0, 20.5], "spread": 0.05, "max_spread": 0.1,
           "attempts": [{}, {}, {}]}
    rows = {}
    for name, focal, check in (("ok", 21.0, chk), ("off", 26.0, chk),
                               ("free", 21.0, {**chk, "determined": False, "spread": 2.0})):
        intr = {"status": "given", "suspect": False, "reasons": [], "focal_check": check}
        rec = ClipRecord(clip_id=name, domain="sim", label_type="sfm", frames=frames,
                         fov_masks=[np.ones((32, 32), bool)] * 3, pairs=np.array([[0, 1], [1, 2]], np.int32),
                         correspondences=corrs, frame_ids=np.arange(3), K=np.diag([focal, focal, 1.0]),
                         corr_quality=qual, provenance={"clip": {"n_frames": 3}},
                         quality={"intrinsics": intr, "frames_total": 3})
        build_dataset(tmp_path / name, [{"id": name}], lambda u, r, c, rec=rec: [rec], None,
                      BuildSpec(command="test", config={}, seed=0))
        rows[name] = audit_dataset(tmp_path / name, None, AuditConfig(residual_p95_limit=5.0)).summary["clips"][0]
    assert rows["ok"]["flags"] == [] and rows["ok"]["focal_check"]["median"] == 20.0
    assert rows["off"]["flags"] == [focal_check_flag(26.0, chk)] and "+30%" in rows["off"]["flags"][0]
    assert rows["free"]["flags"][0].startswith("focal not determined by the clip")


def test_subgraph_keeps_the_pairs_among_the_chosen_images():
    """KeypointGraph.subgraph: images renumbered in the order given, only pairs with both ends kept,
    each with its own matches and scores."""
    from endomix.features.types import KeypointGraph

    kps = [np.full((i + 1, 2), i, np.float32) for i in range(5)]
    pairs = np.array([[0, 1], [0, 2], [1, 3], [2, 4], [0, 4]], np.int32)
    matches = [np.full((p + 1, 2), p, np.int64) for p in range(5)]
    scores = [np.full(p + 1, p, np.float32) for p in range(5)]
    sub = KeypointGraph(kps, pairs, matches, scores).subgraph(np.array([0, 2, 4]))
    assert [len(k) for k in sub.keypoints] == [1, 3, 5]
    assert sub.pairs.tolist() == [[0, 1], [1, 2], [0, 2]] and sub.pairs.dtype == np.int32
    assert [int(m[0, 0]) for m in sub.matches] == [1, 3, 4] and [float(s[0]) for s in sub.scores] == [1, 3, 4]
