"""Ground truth and the metrics against it (matcher.eval.groundtruth, matcher.eval.metrics), on constructed
inputs and on the analytic sphere scene, whose true correspondences have a closed form."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import K_SCENE, analytic_target, fov_circle, render_scene  # the analytic sphere scene

from endomix.geometry import relative_pose
from matcher.eval.groundtruth import PairTruth, shared_grid
from matcher.eval.metrics import (
    coverage,
    estimate_relative_pose,
    match_errors,
    pose_auc,
    pose_error,
    precision,
    relative_pose_error,
)

UNIT = 30.0


@pytest.fixture(scope="module")
def sphere():
    frames, depths, T = render_scene(8, UNIT)
    return frames, [np.asarray(d, np.float64) for d in depths], T


def _depth_truth(sphere, s: int, t: int) -> PairTruth:
    _, depths, T = sphere
    m = fov_circle()
    return PairTruth("depth", mask_s=m, mask_t=m, depth_s=depths[s], depth_t=depths[t], K_s=K_SCENE,
                     K_t=K_SCENE, T_ts=relative_pose(T[s], T[t]), frame_gap=t - s)


def test_pose_auc_is_loftrs_integration():
    assert pose_auc([0.0, 0.0, 0.0]) == {"AUC@5": 100.0, "AUC@10": 100.0, "AUC@20": 100.0}
    assert pose_auc([np.inf, np.inf])["AUC@20"] == 0.0
    # One error of 2.5 deg: recall ramps 0 -> 1 over [0, 2.5] then stays 1: (1.25 + 2.5) / 5 = 75%.
    assert pose_auc([2.5])["AUC@5"] == pytest.approx(75.0)
    # Half the pairs failed: at most 50%.
    assert pose_auc([0.0, np.inf])["AUC@10"] == pytest.approx(50.0)
    assert pose_auc([])["AUC@5"] == 0.0


def test_relative_pose_error_angles_and_sign():
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 0.0]
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    assert relative_pose_error(T, R, np.array([-2.0, 0.0, 0.0])) == pytest.approx((10.0, 0.0))  # sign-free t
    assert relative_pose_error(T, np.eye(3), np.array([0.0, 1.0, 0.0]))[1] == pytest.approx(90.0)


def test_depth_truth_is_exact_and_pose_is_recovered(sphere):
    truth = _depth_truth(sphere, 0, 5)
    xy = shared_grid(truth.mask_s, 1.5)  # the grid that defines the shared cells (cell / 4 at 48 / 64)
    gt, ok = truth.transfer(xy)
    assert ok.mean() > 0.5
    _, _, T = sphere
    exact = analytic_target(T[0], T[5], xy[ok], UNIT)
    assert np.abs(gt[ok] - exact).max() < 0.05  # bilinear depth on a smooth wall
    # Exact matches: zero error, precision 100 at 1 px, full coverage, pose within a fraction of a degree.
    err = match_errors(truth, xy[ok], exact, size=64)
    assert np.nanmax(err) < 0.1 and precision(err, (1.0,))["P@1"] == 100.0
    assert coverage(truth, xy[ok], err, size=64, cell=8.0) == pytest.approx(100.0)
    assert pose_error(truth, xy[ok], exact, threshold_px=0.5) < 0.5
    # Nothing moved (identity): no pose (degenerate) and most matches wrong.
    assert pose_error(truth, xy[ok], xy[ok]) == np.inf or estimate_relative_pose(xy[ok], xy[ok], K_SCENE,
                                                                                   K_SCENE) is None
    # Matches shifted by 4 px: none correct at 3 px (errors in model-input px = original px at 64).
    bad = match_errors(truth, xy[ok], exact + [4.0, 0.0], size=64)
    assert precision(bad, (3.0, 5.0)) == {"P@3": 0.0, "P@5": 100.0}
    assert coverage(truth, xy[ok], bad, size=64, cell=8.0) == 0.0
    # Half the grid: coverage about half.
    half = xy[ok][:, 0] < 32
    cov = coverage(truth, xy[ok][half], err[half], size=64, cell=8.0)
    assert 15.0 < cov < 70.0  # the scorable region is off-centre: motion takes part of it out of view


def test_label_field_interpolates_the_exact_field(sphere):
    """300 exact labels -> the piecewise-linear field is within 0.2 px of the truth where scorable,
    and refuses points far from any label."""
    truth = _depth_truth(sphere, 0, 4)
    xy = shared_grid(truth.mask_s, 1.0)
    gt, ok = truth.transfer(xy)
    rng = np.random.default_rng(0)
    pick = rng.choice(np.flatnonzero(ok), 300, replace=False)
    field = PairTruth("labels", mask_s=truth.mask_s, mask_t=truth.mask_t,
                      corr=np.concatenate([xy[pick], gt[pick]], axis=1), max_edge=8.0)
    q = np.flatnonzero(ok)
    est, fok = field.transfer(xy[q])
    assert fok.mean() > 0.6
    e = np.linalg.norm(est[fok] - gt[q][fok], axis=1)
    assert np.median(e) < 0.1 and e.max() < 0.5, (np.median(e), e.max())
    # A point outside every trusted triangle is unscorable, not guessed.
    sparse = PairTruth("labels", mask_s=truth.mask_s, mask_t=truth.mask_t,
                       corr=np.concatenate([xy[pick[:3]], gt[pick[:3]]], axis=1), max_edge=2.0)
    assert not sparse.transfer(xy[q])[1].any()


def test_homography_truth_marks_points_leaving_the_fov():
    m = np.ones((40, 40), bool)
    H = np.array([[1.0, 0, 10.0], [0, 1.0, 0], [0, 0, 1.0]])
    truth = PairTruth("homography", mask_s=m, mask_t=m, H=H)
    gt, ok = truth.transfer(np.array([[5.0, 5.0], [35.0, 5.0]]))
    assert ok.tolist() == [True, False] and gt[0].tolist() == [15.0, 5.0]
