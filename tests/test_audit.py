"""audit: SfM-style labels scored against exact ground truth, and the similarity alignment."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scenes import label_seq_pair, write_generic  # the analytic sphere scene, generic layout
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from endomix.cli import app
from endomix.errors import InputError
from endomix.geometry import invert_pose, scale_intrinsics, scale_points
from endomix.labels.depth import DepthLabelConfig, build_depth
from endomix.labels.readers import get_reader
from endomix.labels.sfm.colmap import estimate_sim3
from endomix.report.audit import AuditConfig, align_trajectory, audit_dataset, camera_centres, umeyama
from endomix.shards.builder import BuildSpec, build_dataset
from endomix.shards.format import ClipRecord
from endomix.shards.verify import verify_dataset

SIM_S = 0.37
SIM_R = Rotation.from_euler("zyx", [30, -20, 10], degrees=True).as_matrix()
SIM_T = np.array([1.0, 2.0, -3.0])


def _produce(unit, rng, records):  # the builder's producer: hand back the prepared records
    return [r for r in records if r.clip_id == unit["id"]]


def sfm_world(T_gt: np.ndarray) -> np.ndarray:
    """Poses in an SfM world X_sfm = s R X_gt + t, whose camera frames are scaled by s too."""
    out = []
    for T in T_gt:
        R = T[:3, :3] @ SIM_R.T
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = SIM_S * T[:3, 3] - R @ SIM_T
        out.append(M)
    return np.array(out)


def make_fake_sfm(tmp_path: Path, per_clip_sfi: bool = False, unscorable: int = 0):
    """A clip of GT frames 2..21, upscaled x2, 16 of 20 frames 'registered', noisy exact labels.

    ``unscorable`` extra labels per pair have their source in the image corner, outside the FOV
    circle, where the ground truth has no depth."""
    gt_dir = write_generic(tmp_path / "gt", n=24)
    seq = get_reader("generic")(gt_dir)
    rng = np.random.default_rng(7)
    first, n_clip = 2, 20
    registered = np.array([0, 1, 2, 4, 5, 6, 7, 9, 10, 11, 12, 13, 15, 16, 17, 19])
    gidx = first + registered
    sx = 2.0
    w1, h1 = 128, 96
    pairs, corrs, noise = [], [], []
    for a in range(len(registered)):
        for b in range(a + 1, min(len(registered), a + 4)):
            s, t = gidx[a], gidx[b]
            exact, _ = label_seq_pair(seq, s, t, 120, rng)
            c = np.concatenate([scale_points(exact[:, :2], sx, sx), scale_points(exact[:, 2:], sx, sx)], 1)
            n = len(c)
            d = rng.normal(0.0, 0.5, (n, 2))
            out = rng.random(n) < 0.1
            ang = rng.uniform(0, 2 * np.pi, n)
            d[out] = 10.0 * np.stack([np.cos(ang[out]), np.sin(ang[out])], 1)
            moved = c[:, 2:] + d
            inside = (
                (moved[:, 0] >= 0) & (moved[:, 0] <= w1 - 1) & (moved[:, 1] >= 0) & (moved[:, 1] <= h1 - 1)
            )
            c = np.concatenate([c[:, :2], moved], 1)[inside].astype(np.float32)
            if unscorable:
                corner = np.tile(np.array([[1.0, 1.0, 5.0, 5.0]], np.float32), (unscorable, 1))
                c = np.concatenate([c, corner])
            pairs.append((a, b))
            corrs.append(c)
            # the error the audit must find: what float32 storage leaves of the noise
            noise.append(
                np.linalg.norm(
                    c[: int(inside.sum()), 2:].astype(np.float64) - scale_points(exact[inside, 2:], sx, sx),
                    axis=1,
                )
            )
    frames = [cv2.resize(seq.read_frame(int(i)), (w1, h1), interpolation=cv2.INTER_LINEAR) for i in gidx]
    mask = cv2.resize(seq.fov_mask.astype(np.uint8), (w1, h1), interpolation=cv2.INTER_NEAREST) > 0
    sfi = (first + np.arange(n_clip)).tolist() if per_clip_sfi else gidx.tolist()
    rec = ClipRecord(
        clip_id="gt_c0000",
        domain="sim",
        label_type="sfm",
        frames=frames,
        fov_masks=[mask] * len(frames),
        pairs=np.array(pairs, np.int32),
        correspondences=corrs,
        K=np.repeat(scale_intrinsics(seq.K, sx, sx)[None], len(frames), 0),
        cam_from_world=sfm_world(seq.cam_from_world[gidx]),
        frame_ids=registered.astype(np.int64),
        source=str(gt_dir / "video.mp4"),
        provenance={
            "clip": {
                "clip_id": "gt_c0000",
                "source": str(gt_dir / "video.mp4"),
                "n_frames": n_clip,
                "size": [w1, h1],
                "original_size": [64, 48],
            },
            "source_frame_indices": sfi,
        },
    )
    out_dir = tmp_path / "sfm"
    build_dataset(
        out_dir, [{"id": "gt_c0000"}], _produce, [rec], BuildSpec(command="test", config={}, seed=0)
    )
    return out_dir, gt_dir, np.concatenate(noise), corrs


@pytest.mark.parametrize("per_clip_sfi", [False, True])
def test_audit_recovers_known_label_noise_and_similarity(tmp_path, per_clip_sfi):
    ds, gt_dir, noise, corrs = make_fake_sfm(tmp_path, per_clip_sfi)
    assert verify_dataset(ds) == []
    res = audit_dataset(ds, [gt_dir], AuditConfig())
    o = res.summary["overall"]
    clip = res.summary["clips"][0]
    assert clip["registered"] == "16/20" and abs(o["registered_ratio"] - 0.8) < 1e-12
    assert o["err_n"] == len(noise) and o["gt_hidden"] == 0.0  # every label's GT is visible
    np.testing.assert_allclose(np.sort(res.errors), np.sort(noise), atol=1e-3)
    assert abs(o["err_median"] - np.median(noise)) < 1e-3
    assert abs(o["err_p95"] - np.percentile(noise, 95)) < 1e-3
    for t in (1, 3, 5):
        assert abs(o[f"err_within_{t}px"] - np.mean(noise <= t)) < 1e-3
    # and the realised noise is what was asked for: 90% N(0, 0.5^2) per axis, 10% at 10 px
    assert abs(o["err_median"] - 0.637) < 0.06
    assert abs(o["err_within_1px"] - 0.9 * (1 - np.exp(-2))) < 0.04
    assert abs(o["err_within_5px"] - 0.9) < 0.03 and abs(o["err_p95"] - 10.0) < 0.05
    assert abs(o["corr_per_pair"] - np.mean([len(c) for c in corrs])) < 1e-9
    assert 0.0 < o["coverage"] <= 1.0
    # the SfM world is a similarity of the GT one: the alignment undoes it exactly
    assert abs(clip["scale"] - 1 / SIM_S) < 1e-9
    assert clip["ate_rmse"] < 1e-9 and clip["rot_err_deg"] < 1e-5
    assert abs(clip["focal_rel_err"]) < 1e-12
    assert o["labels"] == len(noise) and o["unscorable"] == 0
    assert abs(o["within_3px_of_all"] - np.mean(noise <= 3)) < 1e-3
    gaps = {r["gap"]: r for r in o["by_gap"]}
    assert set(gaps) == {"1-5"} and gaps["1-5"]["labels"] == len(noise)


def test_audit_scores_hidden_labels_and_counts_unscorable_ones(tmp_path):
    """No label leaves the headline figures: hidden GT targets are scored, no-depth sources counted."""
    ds, gt_dir, noise, corrs = make_fake_sfm(tmp_path, unscorable=3)
    n_pairs = len(corrs)
    res = audit_dataset(ds, [gt_dir], AuditConfig())
    o = res.summary["overall"]
    assert o["labels"] == len(noise) + 3 * n_pairs and o["unscorable"] == 3 * n_pairs
    assert o["err_n"] == len(noise)
    np.testing.assert_allclose(np.sort(res.errors), np.sort(noise), atol=1e-3)
    # the unscorable labels count as misses in the share over all labels
    assert abs(o["within_3px_of_all"] - np.sum(noise <= 3) / o["labels"]) < 1e-9
    # an occlusion check nothing passes (rel < 0) hides every target: all still scored, same errors
    res0 = audit_dataset(ds, [gt_dir], AuditConfig(rel_threshold=0.0))
    o0 = res0.summary["overall"]
    assert o0["gt_hidden"] == (o0["labels"] - o0["unscorable"]) / o0["labels"]
    assert o0["err_hidden_n"] == len(noise) and o0["err_visible_n"] == 0
    assert o0["err_median"] == o["err_median"] and o0["err_within_3px"] == o["err_within_3px"]


def test_umeyama_recovers_scale_rotation_translation():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 3))
    dst = SIM_S * src @ SIM_R.T + SIM_T
    s, R, t = umeyama(src, dst)
    assert abs(s - SIM_S) < 1e-9
    np.testing.assert_allclose(R, SIM_R, atol=1e-9)
    np.testing.assert_allclose(t, SIM_T, atol=1e-9)
    s, R, t = umeyama(src, dst + rng.normal(0, 0.01, dst.shape))
    assert abs(s - SIM_S) < 0.01 and np.abs(R - SIM_R).max() < 0.05
    with pytest.raises(InputError, match="lie on a line"):
        umeyama(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [3, 2, 1]))


@pytest.mark.parametrize("where", ["general", "plane_through_origin", "plane_off_origin"])
def test_pycolmap_similarity_recovers_a_known_one_exactly(where):
    """estimate_sim3 (pycolmap's Umeyama) gives back a known similarity, also for points on a plane through
    the origin: COLMAP refuses those by the rank of the raw coordinates, the adapter moves them off it."""
    rng = np.random.default_rng(4)
    src = rng.normal(size=(12, 3)) * [3.0, 2.0, 1.0] + [0.5, -1.0, 2.0]
    if where != "general":
        src[:, 2] = 0.0 if where == "plane_through_origin" else 4.0
    # the second one turns about z and does not translate: a plane z = 0 stays there (dst on it too)
    for s0, R0, t0 in ((SIM_S, SIM_R, SIM_T), (2.5, Rotation.from_rotvec([0.0, 0.0, np.pi - 1e-3]).as_matrix(),
                                             np.zeros(3))):
        s, R, t = estimate_sim3(src, s0 * src @ R0.T + t0)
        assert abs(s - s0) < 1e-6
        np.testing.assert_allclose(R, R0, atol=1e-6)
        np.testing.assert_allclose(t, t0, atol=1e-6)


def test_pycolmap_similarity_is_the_least_squares_one():
    """With noise no similarity fits exactly; the one found is the minimum of the squared distances:
    moving any of its 7 parameters a little makes the fit worse."""
    rng = np.random.default_rng(2)
    src = rng.normal(size=(40, 3))
    dst = SIM_S * src @ SIM_R.T + SIM_T + rng.normal(0, 0.05, (40, 3))
    s, R, t = estimate_sim3(src, dst)

    def cost(s_, R_, t_):
        return float(np.sum((dst - (s_ * src @ R_.T + t_)) ** 2))

    best = cost(s, R, t)
    assert best > 0
    for h in (1e-4, -1e-4):
        assert cost(s + h, R, t) > best
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            assert cost(s, Rotation.from_rotvec(e).as_matrix() @ R, t) > best
            assert cost(s, R, t + e) > best
    assert abs(s - SIM_S) < 0.02
    # collinear points leave the rotation about the line free: no answer, and malformed input is refused
    line = np.outer(np.arange(6.0), [1.0, 2.0, 3.0]) + [5.0, 0.0, 0.0]
    assert estimate_sim3(line, 2 * line) is None
    with pytest.raises(InputError, match="N >= 3"):
        estimate_sim3(src[:2], dst[:2])
    with pytest.raises(InputError, match="two matching"):
        estimate_sim3(src, dst[:-1])


def test_alignment_of_a_straight_trajectory_uses_orientations():
    """Collinear centres leave the roll about the line free: orientations must fix it."""
    T_gt = []
    for i in range(10):
        R_cw = Rotation.from_euler("xyz", [3 * i, -2 * i, i], degrees=True).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R_cw
        T[:3, 3] = -R_cw @ np.array([0.0, 0.0, 1.5 * i])
        T_gt.append(T)
    T_gt = np.array(T_gt)
    al = align_trajectory(sfm_world(T_gt), T_gt)
    assert al["method"] == "orientation"
    assert abs(al["scale"] - 1 / SIM_S) < 1e-9 and al["ate_rmse"] < 1e-9 and al["rot_err_deg_max"] < 1e-5
    # a 0.1 unit error on one camera centre shows in the ATE
    T_bad = sfm_world(T_gt)
    c = camera_centres(T_bad)
    c[4] += np.array([0.1, 0.0, 0.0])
    T_bad[4, :3, 3] = -T_bad[4, :3, :3] @ c[4]
    assert align_trajectory(T_bad, T_gt)["ate_rmse"] > 0.01


def test_audit_cli_json_plots_overlay_and_errors(tmp_path):
    ds, gt_dir, noise, _ = make_fake_sfm(tmp_path)
    runner = CliRunner()
    r = runner.invoke(
        app,
        [
            "audit",
            str(ds),
            "--ground-truth",
            str(gt_dir),
            "--json",
            "--max-pairs",
            "10",
            "--plots",
            str(tmp_path / "plots"),
            "--overlay",
            str(tmp_path / "ov"),
            "-q",
        ],
    )
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["overall"]["pairs_scored"] == 10 and rep["clips"][0]["registered"] == "16/20"
    assert (tmp_path / "plots" / "error_distribution.png").stat().st_size > 1000
    assert len(list((tmp_path / "ov").glob("*_pair*.png"))) == 8 and list(
        (tmp_path / "ov").glob("*_points.png")
    )
    img = cv2.imread(str(next((tmp_path / "ov").glob("*_pair*.png"))))
    # Two 128x96 frames enlarged 3x (readable at >= 720 px wide) under a 62 px title and legend.
    assert img.shape == (62 + 3 * 96, 3 * 256, 3)
    head = img[:62]
    assert (head.min(axis=2) > 200).sum() > 500  # light title text on the dark header
    legend = head[44:54, 6:166]
    assert len(np.unique(legend.reshape(-1, 3), axis=0)) > 100  # the colour-order bar
    pts = cv2.imread(str(next((tmp_path / "ov").glob("*_points.png"))))
    assert pts.shape[1] == 6 * 128 and (pts[:44].min(axis=2) > 200).sum() > 300
    r = runner.invoke(app, ["audit", str(ds)])  # no ground truth: density and coverage only
    assert r.exit_code == 0 and "overall" in r.output
    r = runner.invoke(app, ["audit", str(tmp_path / "nothing"), "--ground-truth", str(gt_dir)])
    assert r.exit_code == 2 and "manifest.json" in r.output and len(r.output.strip().splitlines()) == 1
    with pytest.raises(InputError, match="frames"):
        audit_dataset(ds, [write_generic(tmp_path / "short", n=5)], AuditConfig())


def test_audit_of_a_synthetic_dataset_against_ground_truth_says_why_not(tmp_path, bladder_frames):
    from endomix.labels.synthetic import SyntheticConfig, build_synthetic

    _, gt_dir, _, _ = make_fake_sfm(tmp_path)
    build_synthetic(bladder_frames[:1], tmp_path / "syn", SyntheticConfig(size=64, pairs_per_image=1))
    r = CliRunner().invoke(app, ["audit", str(tmp_path / "syn"), "--ground-truth", str(gt_dir)])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "is synthetic" in r.output and "no ground truth to audit it against" in r.output
    assert "rebuild" not in r.output


def test_audit_of_depth_labels_on_a_simulated_sequence(tmp_path):
    """Real simulator output: build-depth labels scored by the audit are exact."""
    sim_api = pytest.importorskip("endomix.simulate.api")
    from endomix.simulate.config import SimulateConfig

    sim = tmp_path / "sim"
    sim_api.simulate(sim, SimulateConfig(frames=20, size=96, video=False), threads=1)
    ds = tmp_path / "ds"
    build_depth([sim], ds, DepthLabelConfig(format="generic", max_gap=4, points_per_pair=150, size=(64, 64)))
    assert verify_dataset(ds) == []
    res = audit_dataset(ds, [sim], AuditConfig(max_pairs=20))
    o = res.summary["overall"]
    assert o["err_n"] > 1000 and o["err_p95"] < 1e-3 and o["err_within_1px"] == 1.0
    assert o["gt_hidden"] < 0.1  # resized labels near the FOV rim can fail the sub-pixel depth check
    clip = res.summary["clips"][0]
    assert abs(clip["scale"] - 1.0) < 1e-9 and clip["ate_rmse"] < 1e-9
    T = np.load(sim / "cam_from_world.npy")
    assert np.allclose(T[:, 3], [0, 0, 0, 1]) and np.allclose(invert_pose(T[0]) @ T[0], np.eye(4))
