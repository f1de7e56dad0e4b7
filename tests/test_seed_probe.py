"""The seed probe (features/probe.py): SIFT's keypoint density on 8 frames tells smooth texture, where
``auto`` runs the learned matcher alone, from texture SIFT seeds well. On the real samples in place."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from endomix.config import override
from endomix.errors import InputError
from endomix.features.config import MatchingConfig
from endomix.features.matchers import choose_matcher
from endomix.features.probe import probe_seed, sift_density
from endomix.ingest.fov import detect_fov
from endomix.labels.sfm.config import SfmConfig

ERODE = SfmConfig().mask_erode_px


def _rgb(paths: list[Path]) -> list[np.ndarray]:
    return [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]


@pytest.fixture(scope="module")
def simcol(shared_data):
    frames = _rgb(sorted((shared_data / "simcol3d-colon").glob("FrameBuffer_*.png")))
    return frames, np.ones(frames[0].shape[:2], bool)


@pytest.fixture(scope="module")
def bladder(bladder_frames):
    frames = _rgb(bladder_frames)
    return frames, detect_fov(np.stack(frames)).mask


@pytest.fixture(scope="module")
def sinus(shared_data):
    seq = next((shared_data / "sinus-liu" / "bag_1").iterdir())
    frames = _rgb(sorted(seq.glob("0*.jpg"))[::5])
    mask = cv2.imread(str(seq / "undistorted_mask.bmp"), cv2.IMREAD_GRAYSCALE) > 127
    return frames, mask


def _auto_cpu() -> MatchingConfig:
    m, reason = choose_matcher(MatchingConfig(), "cpu")
    assert m.probe and m.matcher == "sift+aliked-lightglue" and "seed probe" in reason
    return m


def test_density_separates_smooth_texture(simcol, bladder, sinus, sim24):
    """Measured: SimCol3D 40 keypoints per 10,000 FOV px, the real sinus 49, the real bladder 117,
    the simulator's 384 px colon 190 (docs/sfm.md, "The seed probe"); the threshold is 45, so both
    real samples keep the hybrid (the sinus lost labels and accuracy with ALIKED alone)."""
    m = MatchingConfig()
    smooth = sift_density(*simcol, m, ERODE)
    real = sift_density(*bladder, m, ERODE)
    sin = sift_density(sinus[0], sinus[1], m, 10)
    sim = sift_density(sim24[1], sim24[2], m, ERODE)
    assert smooth.frames == 8 and real.frames == 8 and not smooth.capped
    assert smooth.density < m.probe_min_sift_density < sin.density < real.density, (smooth, sin, real)
    assert real.density > 2 * m.probe_min_sift_density, real
    assert sim.density > m.probe_min_sift_density, sim


def test_density_is_measured_at_one_scale(sinus):
    """The sinus frames at 1920 px and halved give the same density (probed at 384 px)."""
    frames, mask = sinus
    m = MatchingConfig()
    full = sift_density(frames, mask, m, 10)
    half = sift_density([cv2.resize(f, (960, 540), interpolation=cv2.INTER_AREA) for f in frames],
                        cv2.resize(mask.astype(np.uint8), (960, 540), interpolation=cv2.INTER_NEAREST) > 0, m, 5)
    assert abs(full.density / half.density - 1) < 0.15, (full, half)


def test_probe_switches_auto_to_the_learned_matcher_on_smooth_texture_only(simcol, bladder):
    auto = _auto_cpu()
    m, why = probe_seed(auto, *simcol, ERODE)
    assert m.matcher == "aliked-lightglue"
    assert m.lightglue == auto.lightglue and "alone on every pair" in why and "< 45" in why
    kept, why = probe_seed(auto, *bladder, ERODE)
    assert kept == auto and "kept" in why
    # an explicit hybrid (no probe), a probe turned off, and plain SIFT are never switched
    explicit, _ = choose_matcher(MatchingConfig(matcher="sift+aliked-lightglue"), "cpu")
    assert probe_seed(explicit, *simcol, ERODE) == (explicit, None)
    assert probe_seed(replace(auto, probe_min_sift_density=0.0), *simcol, ERODE)[1] is None
    assert probe_seed(replace(auto, matcher="sift"), *simcol, ERODE)[1] is None
    gpu, reason = choose_matcher(MatchingConfig(), "cuda")
    assert gpu.probe and gpu.hybrid_all_pairs and "seed probe" in reason
    m, _ = probe_seed(gpu, *simcol, ERODE)
    assert m.matcher == "aliked-lightglue" and not m.hybrid_all_pairs


def test_probe_threshold_is_validated():
    with pytest.raises(InputError, match="probe_min_sift_density must be >= 0"):
        override(SfmConfig(), {"matching.probe_min_sift_density": -1.0}).validate()
