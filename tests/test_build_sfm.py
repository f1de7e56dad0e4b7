"""build-sfm: SIFT + COLMAP on real frames, labels against simulator ground truth, executors, resume,
failures, keypoint merging, visibility and occlusion rules."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from endomix.config import override
from endomix.errors import InputError
from endomix.executors import ExecutorConfig
from endomix.features.config import MatchingConfig
from endomix.features.keypoints import cell_ids, merge_dense_matches, unique_one_to_one
from endomix.features.types import MatchResult
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.labels import affine_outliers, observed_near, occluded, project_with_distortion
from endomix.labels.sfm.pairs import label_pairs, sfm_pairs
from endomix.shards.builder import sha256_file
from endomix.shards.verify import verify_dataset


def make_clip(out: Path, frames: list[np.ndarray], mask: np.ndarray, clip_id: str,
              source: str | None = None) -> Path:
    """A clip folder in the documented layout (docs/layouts.md), written by hand; ``source`` (the video
    it was cut from) defaults to one of its own, so that no two test clips share a camera by accident."""
    (out / "frames").mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(out / "frames" / f"{i:06d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(out / "fov_mask.png"), mask.astype(np.uint8) * 255)
    h, w = mask.shape
    n = len(frames)
    meta = {"schema": "endomix.clip", "schema_version": 1, "clip_id": clip_id, "source": source or f"test/{clip_id}",
            "source_kind": "images", "start_s": 0.0, "end_s": n / 30, "fps": 30.0, "n_frames": n,
            "original_size": [w, h], "size": [w, h], "timestamps_s": [i / 30 for i in range(n)],
            "source_frame_indices": list(range(n)), "fov": {"method": "test"}}
    (out / "clip.json").write_text(json.dumps(meta))
    return out


def _bladder(bladder_frames: list[Path], size: int | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    frames = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in bladder_frames]
    if size is not None:
        frames = [cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames]
    mask = np.stack(frames).max(axis=0).max(axis=-1) > 20  # black corners outside the circular FOV
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)).astype(bool)
    return frames, mask


SIFT = override(SfmConfig(seed=0), {"matching.matcher": "sift", "labels.max_gap": 10})


# ---------------------------------------------------------------- real frames


def test_bladder_sift_registers_and_labels_pass_ransac(tmp_path, bladder_frames, caplog):
    import logging

    from endomix.labels.sfm.build import reconstruct_clip

    frames, mask = _bladder(bladder_frames)
    clip = make_clip(tmp_path / "bladder_c0000", frames, mask, "bladder_c0000")
    logger = logging.getLogger("endomix")  # the CLI tests switch its propagation off: listen on it directly
    logger.addHandler(caplog.handler)
    try:
        with caplog.at_level(logging.INFO, logger="endomix"):
            res = reconstruct_clip(clip, SIFT, seed=0, export_dir=tmp_path / "colmap")
    finally:
        logger.removeHandler(caplog.handler)
    q = res.record.quality
    assert q["registered_frames"] >= 8, q
    # Mapping progress is reported as frames register (the last line: all of them, when all register).
    progress = [r.getMessage() for r in caplog.records if r.getMessage().startswith("SfM mapping:")]
    assert progress and progress[-1].endswith(f"of {len(frames)} frames registered"), progress
    assert q["points3D"] >= 200 and q["mean_reprojection_error"] < 1.5, q
    assert len(res.labels.pairs) >= 20 and q["corr_per_pair_min"] >= SIFT.labels.min_corr_per_pair
    assert (tmp_path / "colmap" / "points3D.bin").is_file()
    cam = res.record.provenance["camera"]
    K = res.model.K
    # Independent re-check: undistort with OpenCV (not our numpy model), fundamental RANSAC at 1 px.
    dist = np.zeros(5)
    dist[0] = cam["dist"][0] if cam["model"] == "SIMPLE_RADIAL" else 0.0
    ratios = []
    for c in res.labels.correspondences:
        assert inside(mask, c[:, :2]).all() and inside(mask, c[:, 2:]).all()
        p0 = cv2.undistortPoints(c[:, None, :2].astype(np.float64), K, dist, P=K)[:, 0]
        p1 = cv2.undistortPoints(c[:, None, 2:].astype(np.float64), K, dist, P=K)[:, 0]
        cv2.setRNGSeed(1)
        _, inl = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, 1.0, 0.9999, 10000)
        ratios.append(inl.mean())
    assert np.mean(ratios) >= 0.95 and np.min(ratios) >= 0.9, (np.mean(ratios), np.min(ratios))
    # Pairs are stored once, source earlier; frame ids are the registered clip frame indices.
    fid = res.record.frame_ids
    assert np.all(fid[res.labels.pairs[:, 0]] < fid[res.labels.pairs[:, 1]])
    assert np.all(np.diff(fid) > 0) and len(fid) == q["registered_frames"]


def inside(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    c, r = np.rint(xy[:, 0]).astype(int), np.rint(xy[:, 1]).astype(int)
    ok = (c >= 0) & (r >= 0) & (c < mask.shape[1]) & (r < mask.shape[0])
    return ok & mask[np.clip(r, 0, mask.shape[0] - 1), np.clip(c, 0, mask.shape[1] - 1)]


# ---------------------------------------------------------------- simulator ground truth


def test_simulated_clip_labels_match_ground_truth(tmp_path):
    pytest.importorskip("endomix.simulate.api")
    from endomix.geometry import backproject, bilinear_sample, project, relative_pose, transform
    from endomix.labels.sfm.build import reconstruct_clip
    from endomix.simulate.api import simulate
    from endomix.simulate.config import SimulateConfig

    sim = tmp_path / "sim"
    simulate(sim, SimulateConfig(frames=24, size=160, seed=1, video=False), threads=1)
    paths = sorted((sim / "frames").glob("*.png"))
    frames = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
    mask = cv2.imread(str(sim / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    clip = make_clip(tmp_path / "sim_c0000", frames, mask, "sim_c0000")
    res = reconstruct_clip(clip, override(SIFT, {"labels.max_gap": 20}), seed=0)
    assert res.record.quality["registered_frames"] >= 20, res.record.quality
    K = np.loadtxt(sim / "K.txt")
    depth = np.load(sim / "depth.npy")
    T = np.load(sim / "cam_from_world.npy")
    fid = res.model.frame_ids
    errs = []
    for (a, b), c in zip(res.labels.pairs, res.labels.correspondences, strict=True):
        s, t = fid[a], fid[b]
        z = bilinear_sample(depth[s], c[:, :2].astype(np.float64))
        xy, _ = project(transform(relative_pose(T[s], T[t]), backproject(c[:, :2], z, K)), K)
        errs.append(np.linalg.norm(xy - c[:, 2:], axis=1))
    e = np.concatenate(errs)
    e = e[np.isfinite(e)]
    assert len(e) > 3000
    print(f"simulated 160 px: {len(e)} labels, median error {np.median(e):.3f} px, "
          f"p90 {np.percentile(e, 90):.3f}")
    assert np.median(e) < 0.6, np.median(e)
    assert np.percentile(e, 90) < 3.0, np.percentile(e, 90)


def test_mapping_retries_from_another_focal_when_few_frames_register(tmp_path):
    """A focal guess far above the truth (simulator: f = 54 px at 160 px, guess 2 x 160) makes the
    mapper diverge; the retry from a wide-angle guess registers the clip, deterministically."""
    pytest.importorskip("endomix.simulate.api")
    from endomix.features.matchers import make_matcher, match_clip
    from endomix.labels.sfm.colmap import mapping_focal_factors, parse_camera, reconstruct
    from endomix.simulate.api import simulate
    from endomix.simulate.config import SimulateConfig

    sim = tmp_path / "sim"
    simulate(sim, SimulateConfig(frames=24, size=160, seed=1, video=False), threads=1)
    frames = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in sorted((sim / "frames").glob("*.png"))]
    mask = cv2.imread(str(sim / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    cfg = override(SIFT, {"labels.max_gap": 20, "mapping.init_focal_factor": 2.0,
                          "mapping.retry_focal_factors": (0.35,)})
    mcfg = cfg.mapping
    graph = match_clip(make_matcher(cfg.matching, "cpu"), frames, [mask] * len(frames),
                       sfm_pairs(len(frames), cfg.pairs.window, cfg.pairs.long_gaps, cfg.labels.max_gap),
                       cfg.matching.cell_px, cfg.mask_erode_px)
    ids, cam = np.arange(len(frames)), parse_camera("SIMPLE_RADIAL", 160, 160)
    once = reconstruct(graph, ids, 160, 160, cam, override(mcfg, {"retry_focal_factors": ()}), seed=0)
    assert once.mapping_attempts == 1 and len(once.frame_ids) < 12, len(once.frame_ids)
    m = reconstruct(graph, ids, 160, 160, cam, mcfg, seed=0)
    assert m.mapping_attempts == 2 and m.init_focal_factor == 0.35
    assert len(m.frame_ids) >= 22, len(m.frame_ids)
    assert m.mean_reprojection_error < 1.0
    # The retry reuses the database with only the camera changed: the same model as starting there.
    direct = reconstruct(graph, ids, 160, 160, cam, override(mcfg, {"init_focal_factor": 0.35}), seed=0)
    assert direct.mapping_attempts == 1
    np.testing.assert_array_equal(direct.frame_ids, m.frame_ids)
    np.testing.assert_allclose(direct.cam_from_world, m.cam_from_world, atol=1e-9)
    assert mapping_focal_factors(mcfg, fixed_intrinsics=True) == (0.0,)
    assert mapping_focal_factors(override(mcfg, {"retry_focal_factors": (2.0, 0.6, 0.6)}), False) == (2.0, 0.6)
    with pytest.raises(InputError, match="mapping.retry_focal_factors"):
        override(cfg, {"mapping.retry_focal_factors": (0.0,)}).validate()


# ---------------------------------------------------------------- dataset builds


@pytest.fixture(scope="module")
def small_clips(tmp_path_factory, bladder_frames) -> list[Path]:
    """Two tiny real clips (bladder frames 0-5 and 5-10 at 192 px) and one of pure noise."""
    root = tmp_path_factory.mktemp("clips")
    frames, mask = _bladder(bladder_frames, 192)
    a = make_clip(root / "bladder_c0000", frames[:6], mask, "bladder_c0000")
    b = make_clip(root / "bladder_c0001", frames[5:], mask, "bladder_c0001")
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, (96, 96, 3), dtype=np.uint8) for _ in range(5)]
    c = make_clip(root / "noise_c0000", noise, np.ones((96, 96), bool), "noise_c0000")
    return [a, b, c]


@pytest.fixture(scope="module")
def local_build(tmp_path_factory, small_clips):
    from endomix.labels.sfm.build import build_sfm

    out = tmp_path_factory.mktemp("ds") / "local"
    man = build_sfm(small_clips, out, SIFT, ExecutorConfig())
    return out, man


def test_build_writes_sfm_shards_and_reports_failures(local_build):
    out, man = local_build
    assert verify_dataset(out) == []
    assert man["totals"]["clips"] == 2 and man["label_types"] == ["sfm"]
    fails = {f["unit"]: f["reason"] for f in man["failures"]}
    assert list(fails) == ["noise_c0000"] and "SfM" in fails["noise_c0000"]
    assert len(man["shards"]) == 3  # one clip per shard: a resumed build redoes only unfinished clips
    with h5py.File(out / man["shards"][0]["file"]) as f:
        g = f["clips"]["bladder_c0000"]
        q = json.loads(g.attrs["quality"])
        prov = json.loads(g.attrs["provenance"])
        assert g.attrs["label_type"] == "sfm"
        assert q["registered_frames"] == len(g["frames"]) >= 4
        assert g["cam_from_world"].shape == (len(g["frames"]), 4, 4)
        # The camera model and its distortion sit next to K (schema version 2), as in the provenance.
        # SIMPLE_RADIAL unless the intrinsics check re-mapped an implausible camera (docs/sfm.md)
        assert g.attrs["camera_model"] == prov["camera"]["model"]
        assert prov["camera"]["model"] in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE", "PINHOLE")
        np.testing.assert_allclose(g["distortion"][()], np.tile(prov["camera"]["dist"], (len(g["frames"]), 1)))
        assert prov["matcher"] == "sift" and prov["options"]["labels"]["max_gap"] == 10
        assert len(prov["source_frame_indices"]) == len(g["frames"])
    assert (out / "colmap" / "bladder_c0000" / "images.bin").is_file()
    assert not (out / "colmap" / "noise_c0000").exists()


def test_interrupted_build_resumes_identically(local_build, small_clips, tmp_path):
    from endomix.labels.sfm.build import build_sfm

    out, man = local_build
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    before = {s["file"]: s["sha256"] for s in man["shards"]}
    (copy / "shard-00001.h5").unlink()
    (copy / "manifest.json").unlink()
    man2 = build_sfm(small_clips, copy, SIFT, ExecutorConfig())
    assert {s["file"]: s["sha256"] for s in man2["shards"]} == before
    assert sha256_file(copy / "shard-00001.h5") == before["shard-00001.h5"]


def test_ray_executor_gives_the_same_dataset(local_build, small_clips, tmp_path):
    pytest.importorskip("ray")
    from endomix.labels.sfm.build import build_sfm

    out, man = local_build
    man2 = build_sfm(small_clips[:2], tmp_path / "ray", SIFT, ExecutorConfig(kind="ray", workers=2))
    assert [s["sha256"] for s in man2["shards"]] == [s["sha256"] for s in man["shards"][:2]]


def test_pipelined_build_gives_the_same_bytes_with_matches_handed_over_by_the_cache(local_build, small_clips,
                                                                                  tmp_path, caplog):
    from typer.testing import CliRunner

    from endomix.cli import app
    from endomix.labels.sfm.build import build_sfm

    out, man = local_build
    caplog.set_level(logging.INFO, logger="endomix")
    got = build_sfm(small_clips, tmp_path / "p", SIFT, ExecutorConfig(workers=2, pipeline=True))
    assert [s["sha256"] for s in got["shards"]] == [s["sha256"] for s in man["shards"]]
    assert got["failures"] == man["failures"]
    # every clip was mapped from matches the side process had put in its cache
    assert sum("seed matches read from the cache" in m for m in caplog.messages) == 3
    r = CliRunner().invoke(app, ["build-sfm", str(small_clips[0]), "--out", str(tmp_path / "c"), "--pipeline"])
    assert r.exit_code == 2 and "--pipeline needs --executor local and --workers 2 or more" in r.output
    with pytest.raises(InputError, match="--pipeline hands the seed matches over through the seed cache"):
        build_sfm(small_clips[:1], tmp_path / "nc", SIFT, ExecutorConfig(workers=2, pipeline=True),
                  use_cache=False)


def test_cli_build_sfm_and_bad_camera(small_clips, tmp_path):
    from typer.testing import CliRunner

    from endomix.cli import app

    r = CliRunner().invoke(app, ["build-sfm", str(small_clips[0]), "--out", str(tmp_path / "d"),
                                 "--matcher", "sift", "--camera", "FISHEYE", "-q"])
    assert r.exit_code == 2 and "--camera must be one of" in r.output
    K = tmp_path / "K.txt"
    np.savetxt(K, [[150.0, 0, 95.5], [0, 150.0, 95.5], [0, 0, 1]])
    r = CliRunner().invoke(app, ["build-sfm", str(small_clips[0]), "--out", str(tmp_path / "d2"),
                                 "--matcher", "sift", "--camera", str(K), "--max-gap", "5", "--json", "-q"])
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "d2" / "shard-00000.h5") as f:
        g = f["clips"]["bladder_c0000"]
        np.testing.assert_allclose(g["K"][0], [[150, 0, 95.5], [0, 150, 95.5], [0, 0, 1]], atol=1e-9)
        assert json.loads(g.attrs["provenance"])["camera"]["fixed"] is True


def test_cli_build_sfm_where_every_clip_fails_exits_non_zero(small_clips, tmp_path):
    from typer.testing import CliRunner

    from endomix.cli import app

    r = CliRunner().invoke(app, ["build-sfm", str(small_clips[2]), "--out", str(tmp_path / "d"),
                                 "--matcher", "sift", "-q"])
    assert r.exit_code == 2, r.output
    assert "failed noise_c0000" in r.output and "no pairs were produced (1 unit(s) failed" in r.output
    assert verify_dataset(tmp_path / "d")  # and what it left never verifies
    r = CliRunner().invoke(app, ["build-sfm", str(small_clips[0]), "--out", str(tmp_path / "e"),
                                 "--workers", "-1"])
    assert r.exit_code == 2 and "--workers must be at least 1, got -1" in r.output


# ---------------------------------------------------------------- unit tests


def test_pair_graph():
    p = sfm_pairs(30, window=3, long_gaps=(5, 10, 15, 20), max_gap=20)
    gaps = set((p[:, 1] - p[:, 0]).tolist())
    assert gaps == {1, 2, 3, 5, 10, 15, 20}
    assert len(p) == sum(30 - g for g in gaps)
    assert set(sfm_pairs(30, 3, (5, 10, 15, 20), 10)[:, 1] - sfm_pairs(30, 3, (5, 10, 15, 20), 10)[:, 0]) == {
        1, 2, 3, 5, 10}
    lp = label_pairs(np.array([0, 2, 3, 30]), max_gap=20)
    assert lp.tolist() == [[0, 1], [0, 2], [1, 2]] and lp.dtype == np.int32


def test_cell_ids_are_integer_grid_cells():
    xy = np.array([[-0.5, -0.5], [0.4, 0.4], [1.6, 0.0], [9.4, 9.4]], np.float32)
    ids = cell_ids(xy, 10, 10, 2.0)
    assert ids.dtype == np.int64
    assert ids.tolist() == [0, 0, 1, 4 * 5 + 4]


def test_unique_one_to_one_keeps_best_on_each_side():
    k0 = np.array([0, 0, 1, 2, 2])
    k1 = np.array([5, 6, 5, 7, 7])
    s = np.array([0.9, 0.5, 0.95, 0.3, 0.4])
    keep = unique_one_to_one(k0, k1, s)
    pairs = sorted(zip(k0[keep].tolist(), k1[keep].tolist(), strict=True))
    # k1=5 is claimed by (1,5) at 0.95 over (0,5) at 0.9; (0,5) was k0=0's best so k0=0 gets nothing more
    assert pairs == [(1, 5), (2, 7)]


def test_merge_dense_matches_forms_shared_keypoints():
    # Image 1 appears in two pairs with coordinates 0.3 px apart: one keypoint, so a 3-view track forms.
    r01 = MatchResult(np.array([[10.0, 10.0], [30.0, 30.0]], np.float32),
                      np.array([[12.1, 10.2], [33.0, 31.0]], np.float32), np.array([0.9, 0.8], np.float32))
    r12 = MatchResult(np.array([[12.4, 10.0], [33.2, 31.1]], np.float32),
                      np.array([[15.0, 11.0], [36.0, 32.0]], np.float32), np.array([0.7, 0.6], np.float32))
    g = merge_dense_matches(3, 64, 64, np.array([[0, 1], [1, 2]]), [r01, r12], cell_px=2.0)
    assert len(g.keypoints[1]) == 2  # four coordinates, two cells
    k_a = g.matches[0][g.matches[0][:, 0] == 0][0, 1]
    k_b = g.matches[1][:, 0]
    assert k_a in k_b
    kp = g.keypoints[1][k_a]
    expected = (0.9 * np.array([12.1, 10.2]) + 0.7 * np.array([12.4, 10.0])) / 1.6
    np.testing.assert_allclose(kp, expected, atol=1e-5)
    # many-to-one inside one pair collapses
    r = MatchResult(np.array([[10.0, 10], [10.5, 10.2], [40, 40]], np.float32),
                    np.array([[20.0, 20], [50, 50], [20.3, 20.4]], np.float32),
                    np.array([0.5, 0.9, 0.7], np.float32))
    g2 = merge_dense_matches(2, 64, 64, np.array([[0, 1]]), [r], cell_px=2.0)
    m = g2.matches[0]
    assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)
    # rows 0 and 1 share a source cell, rows 0 and 2 a target cell: the 0.5 match loses on both sides
    assert len(m) == 2 and sorted(g2.scores[0].tolist()) == pytest.approx([0.7, 0.9])


def _two_plane_scene():
    """Far plane z=10 (x in [-4,4]) and a near plane z=5 covering x in [-2,0] (half of the image's left)."""
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 63.5], [0, 0, 1]])
    g = np.linspace(-4, 4, 41)
    far = np.array([[x, y, 10.0] for x in g for y in g])
    gn = np.linspace(-2, 0, 21)
    near = np.array([[x, y, 5.0] for x in gn for y in np.linspace(-2, 2, 41)])
    return K, far, near


def test_occlusion_test_on_two_planes():
    K, far, near = _two_plane_scene()
    xy_f, z_f = project_with_distortion(far, K, "PINHOLE", np.zeros(0))
    xy_n, z_n = project_with_distortion(near, K, "PINHOLE", np.zeros(0))
    buf_xy, buf_z = np.concatenate([xy_f, xy_n]), np.concatenate([z_f, z_n])
    occ_f = occluded(xy_f, z_f, buf_xy, buf_z, radius_px=4.0, margin=0.05, min_count=2)
    occ_n = occluded(xy_n, z_n, buf_xy, buf_z, radius_px=4.0, margin=0.05, min_count=2)
    # far points behind the near plane (projected inside its image footprint) are occluded
    behind = (xy_f[:, 0] > xy_n[:, 0].min() + 2) & (xy_f[:, 0] < xy_n[:, 0].max() - 2) & \
             (xy_f[:, 1] > xy_n[:, 1].min() + 2) & (xy_f[:, 1] < xy_n[:, 1].max() - 2)
    assert behind.sum() > 50
    assert occ_f[behind].all()
    clear = (xy_f[:, 0] > xy_n[:, 0].max() + 5) | (xy_f[:, 0] < xy_n[:, 0].min() - 5) | \
            (xy_f[:, 1] > xy_n[:, 1].max() + 5) | (xy_f[:, 1] < xy_n[:, 1].min() - 5)
    assert not occ_f[clear].any()
    assert not occ_n.any()
    # one stray point in front is not enough to occlude (robustness), two are
    one = occluded(xy_f[:1], z_f[:1], xy_f[:1] + 0.5, z_f[:1] * 0.5, 4.0, 0.05, 2)
    two = occluded(xy_f[:1], z_f[:1], np.repeat(xy_f[:1], 2, 0) + 0.5, np.repeat(z_f[:1] * 0.5, 2),
                   4.0, 0.05, 2)
    assert not one[0] and two[0]
    # depth noise within the margin never occludes
    assert not occluded(xy_f, z_f, xy_f + 0.3, z_f * 0.97, 4.0, 0.05, 1).any()


def test_affine_check_flags_points_with_a_wrong_depth():
    # Forward motion over a plane: x_t = c + 1.2 (x_s - c), a smooth (affine) flow. Ten points get a
    # wrong depth, i.e. slide along their epipolar line (radial here) by 3 px: RANSAC on F would keep
    # them; the leave-one-out affine check must flag exactly those. (They are kept >= 40 px apart: two
    # outliers among each other's 10 neighbours can mask one another, a limit of a single pass.)
    rng = np.random.default_rng(0)
    xs = rng.uniform(20, 236, (400, 2))
    c = np.array([127.5, 127.5])
    xt = c + 1.2 * (xs - c) + rng.normal(0, 0.1, xs.shape)
    bad: list[int] = []
    for i in rng.permutation(400):
        if len(bad) < 10 and all(np.linalg.norm(xs[i] - xs[j]) > 40 for j in bad):
            bad.append(int(i))
    bad = np.array(bad)
    radial = (xs[bad] - c) / np.linalg.norm(xs[bad] - c, axis=1, keepdims=True)
    xt[bad] += 3.0 * radial
    flagged = affine_outliers(xs, xt, k=10, px=2.0)
    assert len(bad) == 10 and set(np.flatnonzero(flagged)) == set(bad.tolist())
    assert not affine_outliers(xs[:8], xt[:8], k=10, px=2.0).any()  # too few labels to judge
    # the closed-form constant term equals a least-squares fit per label (np.linalg.lstsq)
    from scipy.spatial import cKDTree

    warped = xt + rng.normal(0, 0.8, xt.shape)
    _, nn = cKDTree(xs).query(xs, k=11)
    pred = np.array([np.linalg.lstsq(np.c_[xs[nn[i, 1:]] - xs[i], np.ones(10)], warped[nn[i, 1:]], rcond=None)[0][2]
                     for i in range(len(xs))])
    err = np.linalg.norm(warped - pred, axis=1)
    sure = np.abs(err - 1.5) > 1e-6  # labels on the threshold itself may go either way
    np.testing.assert_array_equal(affine_outliers(xs, warped, k=10, px=1.5)[sure], (err > 1.5)[sure])
    with pytest.raises(InputError):
        override(SfmConfig(), {"labels.affine_check_k": 2}).validate()


def test_visibility_rule_uses_neighbouring_frames():
    track_point = np.array([0, 0, 1])
    track_frames = np.array([5, 6, 20])
    assert observed_near(track_point, track_frames, 3, 2, 3).tolist() == [True, False, False]
    assert observed_near(track_point, track_frames, 3, 9, 3).tolist() == [True, False, False]
    assert observed_near(track_point, track_frames, 3, 10, 3).tolist() == [False, False, False]
    assert observed_near(track_point, track_frames, 3, 18, 3).tolist() == [False, True, False]


def test_distortion_projection_matches_opencv():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(2, 4, 50)]
    K = np.array([[200.0, 0, 100], [0, 210.0, 90], [0, 0, 1]])
    for model, dist, cvd in (("SIMPLE_RADIAL", [-0.2], [-0.2, 0, 0, 0]),
                             ("OPENCV", [-0.1, 0.02, 0.001, -0.002], [-0.1, 0.02, 0.001, -0.002])):
        xy, z = project_with_distortion(pts, K, model, np.array(dist))
        ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(cvd, np.float64))
        np.testing.assert_allclose(xy, ref[:, 0], atol=1e-6)
        np.testing.assert_allclose(z, pts[:, 2])


def test_fisheye_projection_matches_opencv_and_round_trips():
    """Any COLMAP model projects through pycolmap: OPENCV_FISHEYE agrees with cv2.fisheye, and
    unproject inverts project (integer pixel centres on both sides)."""
    from endomix.labels.sfm.colmap import project, unproject

    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(1, 3, 50)]
    K = np.array([[120.0, 0, 95.5], [0, 118.0, 90.0], [0, 0, 1]])
    dist = np.array([0.05, -0.01, 0.002, -0.001])
    xy, z = project(pts, "OPENCV_FISHEYE", K, dist)
    ref, _ = cv2.fisheye.projectPoints(pts[:, None], np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(xy, ref[:, 0], atol=1e-6)
    np.testing.assert_allclose(z, pts[:, 2])
    np.testing.assert_allclose(unproject(xy, "OPENCV_FISHEYE", K, dist), pts[:, :2] / pts[:, 2:], atol=1e-8)


def test_doctor_reports_each_check_as_json():
    from typer.testing import CliRunner

    from endomix.cli import app

    r = CliRunner().invoke(app, ["doctor", "--json", "--weights", "/nonexistent/loftr.ckpt"])
    assert r.exit_code == 1, r.output  # the default matcher's weights are not there either
    rows = {c["check"]: c for c in json.loads(r.output)["checks"]}
    assert {"torch", "cuda", "pycolmap", "kornia", "ray", "loftr weights", "free disk (cwd)"} <= set(rows)
    assert rows["pycolmap"]["ok"] and rows["pycolmap"]["value"].startswith("4.")
    w = rows["loftr weights"]
    assert not w["ok"] and "/nonexistent/loftr.ckpt" in w["value"] and "--matcher sift" in w["advice"]
    # which stages a GPU would take (none here without CUDA)
    import torch

    gpu = rows["stages on the GPU"]["value"]
    assert ("track refinement and completion alignment" in gpu) == torch.cuda.is_available(), gpu


def test_endomatcher_is_registered_by_the_cli():
    """endomix.features never names matcher/: the CLI layer registers ``endomatcher`` at start-up."""
    import endomix.cli  # noqa: F401 - start-up registers the seed matchers
    from endomix.errors import InputError
    from endomix.features.matchers import make_matcher

    with pytest.raises(InputError, match="--checkpoint"):
        make_matcher(MatchingConfig(matcher="endomatcher"))


def test_labels_package_does_not_import_matcher():
    """Data flows labels -> matcher: importing the seed-matcher registry must not import matcher/."""
    import os
    import subprocess
    import sys

    code = ("import sys, endomix.features.matchers, endomix.labels.sfm.build\n"
            "from endomix.errors import InputError\n"
            "from endomix.features.matchers import make_matcher\n"
            "from endomix.features.config import MatchingConfig\n"
            "try:\n    make_matcher(MatchingConfig(matcher='endomatcher', weights='x.pt'))\n"
            "except InputError as e:\n    assert 'endomix.cli' in str(e), e\n"
            "else:\n    raise SystemExit('endomatcher built without the CLI registering it')\n"
            "print(sorted(m for m in sys.modules if m == 'matcher' or m.startswith('matcher.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
