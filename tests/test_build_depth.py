"""build-depth: exact labels from depth and poses, the dataset readers, and the command."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scenes import (  # the analytic sphere scene and its writers, shared with test_audit
    K_SCENE,
    H,
    W,
    analytic_target,
    label_seq_pair,
    scene_poses,
    write_c3vd,
    write_endoslam,
    write_generic,
)
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from endomix.cli import app
from endomix.errors import InputError
from endomix.geometry import relative_pose
from endomix.labels.depth import DepthLabelConfig, build_depth, label_pair
from endomix.labels.readers import get_reader
from endomix.labels.readers.simcol3d import read_poses as simcol_poses
from endomix.shards import ShardDataset
from endomix.shards.verify import verify_dataset

# ---- readers against the analytic scene ---------------------------------------------------------


@pytest.mark.parametrize(
    "fmt,writer,unit",
    [("generic", write_generic, 30.0), ("c3vd", write_c3vd, 30.0), ("endoslam", write_endoslam, 2.0)],
)
def test_reader_round_trip_matches_analytic_correspondences(tmp_path, fmt, writer, unit):
    src = writer(tmp_path / fmt, n=6, unit=unit)
    seq = get_reader(fmt)(src)
    T_true = scene_poses(6, unit)
    assert seq.n_frames == 6 and seq.size == (W, H)
    np.testing.assert_allclose(seq.K, K_SCENE)
    np.testing.assert_allclose(seq.cam_from_world, T_true, atol=1e-7)
    assert seq.read_frame(0).dtype == np.uint8 and seq.read_frame(0).shape == (H, W, 3)
    rng = np.random.default_rng(0)
    worst = 0.0
    for s, t in [(0, 1), (0, 3), (2, 5)]:
        corr, _ = label_seq_pair(seq, s, t, 300, rng)
        assert len(corr) > 100
        assert np.all(corr[:, :2] == np.rint(corr[:, :2]))  # integer source centres
        gt = analytic_target(T_true[s], T_true[t], corr[:, :2].astype(np.float64), unit)
        worst = max(worst, float(np.abs(corr[:, 2:] - gt).max()))
        if fmt == "generic":  # the FOV circle holds on both sides
            xi, yi = np.rint(corr[:, 2]).astype(int), np.rint(corr[:, 3]).astype(int)
            assert (
                seq.fov_mask[yi, xi].all()
                and seq.fov_mask[corr[:, 1].astype(int), corr[:, 0].astype(int)].all()
            )
    assert worst < 0.05, f"{fmt}: labels {worst:.3f} px from the analytic correspondences"


def test_resized_build_is_exact_and_verifies(tmp_path):
    src = write_generic(tmp_path / "gen", n=8)
    out = tmp_path / "ds"
    cfg = DepthLabelConfig(format="generic", max_gap=3, points_per_pair=200, size=(32, 24), frames_per_clip=5)
    man = build_depth([src], out, cfg)
    assert verify_dataset(out) == []
    assert man["totals"]["clips"] == 2  # 8 frames in chunks of 5: frames 0-4 and 5-7
    ds = ShardDataset(out)
    T_true = scene_poses(8, 30.0)
    for i in range(0, len(ds), 5):
        p = ds[i]
        assert p.label_type == "depth" and p.image_s.shape == (24, 32, 3)
        assert p.camera_model == "PINHOLE" and p.dist_s.shape == (0,)  # undistorted: K is the camera
        ids = {"gen_c0000": 0, "gen_c0001": 5}[p.clip_id]
        s, t = p.frames[0] + ids, p.frames[1] + ids
        assert 1 <= t - s <= 3
        # back to full resolution (inverse of scale_points), then the analytic target
        xs_full = (p.corr[:, :2] + 0.5) * 2.0 - 0.5
        gt = analytic_target(T_true[s], T_true[t], xs_full.astype(np.float64), 30.0)
        np.testing.assert_allclose(p.corr[:, 2:], (gt + 0.5) / 2.0 - 0.5, atol=2e-3)
        np.testing.assert_allclose(p.K_s[0, 0], K_SCENE[0, 0] / 2)
        np.testing.assert_allclose(p.K_s[0, 2], (K_SCENE[0, 2] + 0.5) / 2 - 0.5)


# ---- the real SimCol3D sample ----------------------------------------------------------------------


def _simcol_by_hand(root: Path):
    """SimCol3D's conventions written out independently of the reader (../shared/data/README.md)."""
    pos = np.loadtxt(root / "SavedPosition_S1.txt")
    quat = np.loadtxt(root / "SavedRotationQuaternion_S1.txt")
    F = np.diag([1.0, -1.0, 1.0, 1.0])
    Ts = []
    for p, q in zip(pos, quat, strict=False):
        P = np.eye(4)
        P[:3, :3] = Rotation.from_quat(q).as_matrix()
        P[:3, 3] = p
        Ts.append(np.linalg.inv(F @ P @ F))
    K = np.array([[227.60416, 0, 237.5], [0, 227.60416, 237.5], [0, 0, 1]])
    return np.array(Ts), K


def test_simcol3d_labels_agree_with_its_depth(shared_data, tmp_path):
    root = shared_data / "simcol3d-colon"
    seq = get_reader("simcol3d")(root)
    T_hand, K_hand = _simcol_by_hand(root)
    np.testing.assert_allclose(seq.cam_from_world, T_hand, atol=1e-9)
    np.testing.assert_allclose(seq.K, K_hand)
    raw = cv2.imread(str(root / "Depth_0004.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(seq.read_depth(4), raw / 255 / 256 * 20, rtol=1e-6)
    assert seq.read_frame(0).dtype == np.uint8 and seq.read_frame(0).mean() > 20

    out = tmp_path / "simcol"
    man = build_depth(
        [root], out, DepthLabelConfig(format="simcol3d", max_gap=9, points_per_pair=400, seed=3)
    )
    assert verify_dataset(out) == [] and man["totals"]["pairs"] == 45
    ds = ShardDataset(out)
    depth = [seq.read_depth(i) for i in range(10)]
    checked = 0
    for i in range(len(ds)):
        p = ds[i]
        s, t = p.frames
        if t - s < 3:
            continue
        # every kept label: the target frame's own depth agrees with the reprojected depth
        xs, ys = p.corr[:, 0].astype(int), p.corr[:, 1].astype(int)
        z = depth[s][ys, xs].astype(np.float64)
        X = np.stack([(xs - 237.5) / 227.60416 * z, (ys - 237.5) / 227.60416 * z, z], 1)
        T = T_hand[t] @ np.linalg.inv(T_hand[s])
        Xt = X @ T[:3, :3].T + T[:3, 3]
        uv = Xt[:, :2] / Xt[:, 2:] * 227.60416 + 237.5
        np.testing.assert_allclose(p.corr[:, 2:], uv, atol=1e-3)  # re-derived by hand
        d_t = depth[t][np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
        rel = np.abs(Xt[:, 2] - d_t) / d_t
        assert np.median(rel) < 0.02
        checked += 1
    assert checked == 28  # the pairs with gaps 3..9 of 10 frames


def test_simcol3d_wrong_handedness_is_caught(shared_data):
    """Without the F flip, far fewer points survive the depth check and they disagree more."""
    root = shared_data / "simcol3d-colon"
    seq = get_reader("simcol3d")(root)
    wrong = simcol_poses(root / "SavedPosition_S1.txt", root / "SavedRotationQuaternion_S1.txt", flip=False)
    d = [seq.read_depth(i) for i in (0, 6, 9)]
    for T, name in [(seq.cam_from_world, "right"), (wrong, "wrong")]:
        kept, rels = [], []
        for t, dt in ((6, d[1]), (9, d[2])):
            c, st = label_pair(
                d[0],
                dt,
                seq.fov_mask,
                seq.fov_mask,
                seq.K,
                seq.K,
                relative_pose(T[0], T[t]),
                1000,
                np.random.default_rng(0),
            )
            kept.append(len(c))
            rels.append(st["median_rel_depth"])
        if name == "right":
            right_kept, right_rel = sum(kept), max(rels)
        else:
            wrong_kept, wrong_rel = sum(kept), min(rels)
    assert right_rel < 0.02 and wrong_rel > 0.1
    assert wrong_kept < 0.3 * right_kept


# ---- the command ---------------------------------------------------------------------------------


def test_cli_good_run_and_one_line_errors(tmp_path):
    runner = CliRunner()
    src = write_c3vd(tmp_path / "seq", n=5)
    out = tmp_path / "ds"
    r = runner.invoke(
        app,
        [
            "build-depth",
            str(src),
            "--format",
            "c3vd",
            "--out",
            str(out),
            "--max-gap",
            "2",
            "--points-per-pair",
            "50",
            "--size",
            "32x24",
            "--json",
            "-q",
        ],
    )
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["totals"]["pairs"] == 7 and verify_dataset(out) == []

    r = runner.invoke(app, ["build-depth", str(src), "--format", "nope", "--out", str(tmp_path / "x")])
    assert (
        r.exit_code == 2 and "--format must be one of" in r.output and len(r.output.strip().splitlines()) == 1
    )

    (src / "0003_depth.tiff").unlink()
    r = runner.invoke(app, ["build-depth", str(src), "--format", "c3vd", "--out", str(tmp_path / "y")])
    assert r.exit_code == 2 and "0003_depth.tiff" in r.output and len(r.output.strip().splitlines()) == 1

    src2 = write_c3vd(tmp_path / "seq2", n=3)
    (src2 / "cam.txt").unlink()
    r = runner.invoke(app, ["build-depth", str(src2), "--format", "c3vd", "--out", str(tmp_path / "z")])
    assert r.exit_code == 2 and "cam.txt" in r.output


def test_pose_file_problems_are_input_errors(tmp_path):
    src = write_c3vd(tmp_path / "seq", n=4)
    (src / "pose.txt").write_text("1,2,3\n")
    with pytest.raises(InputError, match="16"):
        get_reader("c3vd")(src)
    with pytest.raises(InputError, match="missing SimCol3D frames"):
        get_reader("simcol3d")(tmp_path)


def test_one_bad_sequence_does_not_stop_the_others_and_workers_do_not_change_the_build(tmp_path):
    runner = CliRunner()
    good = write_c3vd(tmp_path / "good", n=4)
    bad = write_c3vd(tmp_path / "bad", n=3)
    (bad / "cam.txt").unlink()
    out = tmp_path / "ds"
    args = ["build-depth", str(bad), str(good), "--format", "c3vd", "--out", str(out), "--max-gap", "2",
            "--points-per-pair", "20", "-q"]
    r = runner.invoke(app, [*args, "--workers", "1"])
    assert r.exit_code == 2, r.output
    assert f"failed input {bad}:" in r.output and "cam.txt" in r.output
    assert r.output.strip().splitlines()[-1].startswith("error: 1 input(s) failed (listed above)")
    first = json.loads((out / "manifest.json").read_text())
    assert first["totals"]["pairs"] > 0 and first["input_failures"][0]["input"] == str(bad)
    # A resume with another worker count is the same build (execution options are not its identity).
    r = runner.invoke(app, [*args, "--workers", "2"])
    assert r.exit_code == 2 and "different inputs or settings" not in r.output, r.output
    again = json.loads((out / "manifest.json").read_text())
    assert [s["sha256"] for s in again["shards"]] == [s["sha256"] for s in first["shards"]]


def test_an_empty_depth_file_is_named_in_one_line(tmp_path):
    from endomix.simulate import load_ground_truth

    src = write_generic(tmp_path / "seq", n=3)
    (src / "depth.npy").write_bytes(b"")
    r = CliRunner().invoke(app, ["build-depth", str(src), "--format", "generic", "--out", str(tmp_path / "d")])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert f"{src / 'depth.npy'} is not a readable .npy file (it is empty, 0 bytes)" in r.output
    with pytest.raises(InputError, match=r"cannot read .*depth.npy: it is empty, 0 bytes"):
        load_ground_truth(src)


def test_a_missing_source_is_reported_as_missing_not_as_a_file(tmp_path):
    for fmt in ("c3vd", "generic", "simcol3d", "endoslam"):
        with pytest.raises(InputError, match=r"source .*nope not found; check the path"):
            get_reader(fmt)(tmp_path / "nope")
    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(InputError, match="is a file, not a folder"):
        get_reader("c3vd")(tmp_path / "f.txt")


def test_size_n_is_the_long_side_as_everywhere(tmp_path):
    src = write_c3vd(tmp_path / "seq", n=3)  # 64x48 frames
    r = CliRunner().invoke(app, ["build-depth", str(src), "--format", "c3vd", "--out", str(tmp_path / "d"),
                                 "--size", "32", "--max-gap", "1", "--points-per-pair", "20", "-q"])
    assert r.exit_code == 0, r.output
    assert ShardDataset(tmp_path / "d")[0].image_s.shape == (24, 32, 3)  # aspect kept, not 32x32


def test_given_mask_bounds_the_labels_and_is_stored(tmp_path):
    src = write_generic(tmp_path / "gen", n=5)
    mask = np.zeros((H, W), np.uint8)
    mask[:, : W // 2] = 255  # the left half only
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    out = tmp_path / "ds"
    cfg = DepthLabelConfig(format="generic", max_gap=2, points_per_pair=200, mask=str(tmp_path / "mask.png"))
    build_depth([src], out, cfg)
    assert verify_dataset(out) == []
    ds = ShardDataset(out)
    p = ds[0]
    np.testing.assert_array_equal(p.mask_s, mask > 0)
    assert len(p.corr) and np.all(np.rint(p.corr[:, 0]) < W // 2) and np.all(np.rint(p.corr[:, 2]) < W // 2)
    cv2.imwrite(str(tmp_path / "bad.png"), np.full((H, W * 2), 255, np.uint8))
    r = CliRunner().invoke(app, ["build-depth", str(src), "--format", "generic", "--out", str(tmp_path / "x"),
                                 "--mask", str(tmp_path / "bad.png")])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert f"is {W * 2}x{H} but the frames are {W}x{H}" in r.output


def test_principal_point_convention_against_image_content(sim24, shared_data):
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks" / "checks"))
    from check_principal_point import zncc_agreement as _zncc_agreement

    # The check itself: on the simulator (principal point (W - 1) / 2 = 79.5, integer pixel centres,
    # exact depth and poses) the images agree best at the true centre and worse 0.5 px off.
    sim = get_reader("generic")(sim24[0])
    assert sim.K[0, 2] == 79.5
    pairs = [(s, s + g) for s in (0, 6, 12) for g in (3, 6, 9) if s + g < sim.n_frames]
    at = {c: _zncc_agreement(sim, (c, c), pairs) for c in (79.0, 79.5, 80.0)}
    assert at[79.5] > max(at[79.0], at[80.0]), at
    # SimCol3D's cam.txt gives cx = cy = 237.5 for its 475 px frames. Read in our integer-centre
    # convention that is half a pixel past the centre (237.0), which a renderer's symmetric frustum
    # would put there; the images say otherwise: they agree better at 237.5 than at 237.0 (the full
    # sweep peaks near 238.2, docs/depth.md), so the reader keeps cam.txt's values unchanged.
    seq = get_reader("simcol3d")(shared_data / "simcol3d-colon")
    assert seq.K[0, 2] == seq.K[1, 2] == 237.5
    pairs = [(s, s + g) for s in range(0, 5) for g in (3, 5) if s + g < seq.n_frames]
    assert _zncc_agreement(seq, (237.5, 237.5), pairs) > _zncc_agreement(seq, (237.0, 237.0), pairs)
