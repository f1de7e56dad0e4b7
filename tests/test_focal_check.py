"""The focal check (docs/sfm.md, "Focal check"): independent SIMPLE_PINHOLE self-calibrations of a
clip, and the self-audit's flag for a focal they do not support."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from endomix.labels.sfm.config import SfmConfig
from endomix.report.audit import focal_check_flag

SINUS = "sinus-liu/bag_1/_start_004259_end_004629_stride_25_segment_13"
SINUS_F = 677.171  # the authors' reference focal at 1920 px


def _stage(frames, mask, cfg):
    from endomix.labels.sfm.build import SeedStage
    from endomix.labels.sfm.intrinsics import focal_prior
    from endomix.labels.sfm.matchers import make_matcher, match_clip
    from endomix.labels.sfm.pairs import sfm_pairs

    pairs = sfm_pairs(len(frames), cfg.window, cfg.long_gaps, cfg.max_gap)
    graph = match_clip(make_matcher(cfg, "cpu"), frames, [mask] * len(frames), pairs, cfg.cell_px,
                       cfg.mask_erode_px)
    return SeedStage(SimpleNamespace(clip_id="test"), cfg, cfg.matcher, "", "cpu", frames, mask,
                     focal_prior(mask, cfg.fov_deg), pairs, None, graph, None, {})


def test_focal_check_flag_says_why():
    ok = {"determined": True, "median": 100.0, "focals": [99.0, 100.0, 101.0], "spread": 0.02,
          "max_spread": 0.1, "attempts": [{}, {}, {}]}
    assert focal_check_flag(105.0, ok) is None and focal_check_flag(91.0, ok) is None
    assert "+15%" in focal_check_flag(115.0, ok) and "-20%" in focal_check_flag(80.0, ok)
    bad = {**ok, "determined": False, "focals": [164.0, 580.5, 666.0], "spread": 3.06}
    assert focal_check_flag(100.0, bad).startswith("focal not determined by the clip")
    none = {**ok, "determined": False, "focals": [], "spread": None}
    assert "none mapped" in focal_check_flag(100.0, none)
    with pytest.raises(Exception, match="focal_check_max_spread"):
        SfmConfig(focal_check_max_spread=0.0).validate()


def test_focal_check_on_a_simulated_clip_flags_a_wrong_focal(sim24):
    from endomix.labels.sfm.build import focal_check

    sim, frames, mask = sim24
    f_true = float(np.loadtxt(sim / "K.txt")[0, 0])
    p = _stage(frames, mask, SfmConfig(matcher="sift", max_gap=20))
    chk = focal_check(p, 0)
    # independent starts agree on this clip, near the truth
    assert chk["determined"] and len(chk["focals"]) >= 2, chk
    assert abs(chk["median"] / f_true - 1) < 0.05, chk
    assert focal_check_flag(f_true, chk) is None
    # a focal forced 25% long or short (e.g. --camera with a wrong K) is flagged
    assert focal_check_flag(1.25 * f_true, chk) and focal_check_flag(0.75 * f_true, chk)


def test_focal_check_on_the_real_sinus_clip(shared_data: Path):
    """35 real frames at 240 px with the dataset's mask: a wrong focal is flagged (the clip either does
    not determine its focal, which is flagged too, or determines one far from the wrong one)."""
    from endomix.labels.sfm.build import focal_check

    d = shared_data / SINUS
    if not d.is_dir():
        pytest.skip("sinus sample not present")
    w, h = 240, 135
    frames = [cv2.resize(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), (w, h), interpolation=cv2.INTER_AREA)
              for p in sorted(d.glob("0*.jpg"))]
    mask = cv2.resize(cv2.imread(str(d / "undistorted_mask.bmp"), cv2.IMREAD_GRAYSCALE), (w, h),
                      interpolation=cv2.INTER_NEAREST) > 127
    cfg = replace(SfmConfig(matcher="sift", max_gap=20))
    chk = focal_check(_stage(frames, mask, cfg), 0)
    f_ref = SINUS_F * w / 1920
    for wrong in (0.6 * f_ref, 1.5 * f_ref):
        assert focal_check_flag(wrong, chk), (wrong, chk)
