"""build-synthetic: exact homography labels on real frames, FOV handling, reproducible resumable builds."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from endomix.cli import app
from endomix.config import load_config
from endomix.geometry import bilinear_sample, project_h
from endomix.labels.sources import collect_sources, load_source, square_crop_resize
from endomix.labels.synthetic import (
    SyntheticConfig,
    build_synthetic,
    failed_pairs,
    make_pair,
)
from endomix.shards.builder import unit_rng
from endomix.shards.reader import ShardDataset, load_manifest
from endomix.shards.verify import verify_dataset

REPO = Path(__file__).resolve().parents[1]
SMALL = {"size": 128, "pairs_per_image": 2, "corr_per_pair": 300, "images_per_shard": 2}


def _cfg(**kw) -> SyntheticConfig:
    return SyntheticConfig(**{**SMALL, **kw})


@pytest.fixture(scope="module")
def sources(bladder_frames) -> list[Path]:
    """Five real cystoscopy frames: three shards of two, two and one source frames."""
    return bladder_frames[:5]


@pytest.fixture(scope="module")
def built(tmp_path_factory, sources) -> Path:
    out = tmp_path_factory.mktemp("syn") / "ds"
    build_synthetic(sources, out, _cfg(seed=3))
    return out


def _shas(ds: Path) -> list[str]:
    return [s["sha256"] for s in load_manifest(ds)["shards"]]


def test_opencv_warp_uses_integer_pixel_centres():
    """warpPerspective(src, H) puts a blob at source point p exactly at H p (our convention)."""
    size = 96
    xs, ys = np.meshgrid(np.arange(size), np.arange(size))
    p = np.array([40.3, 37.6])
    blob = np.exp(-((xs - p[0]) ** 2 + (ys - p[1]) ** 2) / (2 * 2.0 ** 2))
    # A magnification of 1.5 about the origin: a +0.5 centre convention would put the blob 0.25 px off.
    H = np.array([[1.5, 0.0, 0.0], [0.0, 1.5, 0.0], [0.0, 0.0, 1.0]])
    out = cv2.warpPerspective(blob.astype(np.float64), H, (size * 2, size * 2), flags=cv2.INTER_LINEAR)
    X, Y = np.meshgrid(np.arange(size * 2), np.arange(size * 2))
    cen = np.array([(out * X).sum() / out.sum(), (out * Y).sum() / out.sum()])
    np.testing.assert_allclose(cen, project_h(H, p[None])[0], atol=0.03)



def test_drawn_homography_takes_the_image_corners_to_the_moved_corners():
    """sample_homography's H (cv2.getPerspectiveTransform, float32 corners) sends the image corners to
    the corners it drew, to float32 rounding; the draws are repeated here from the same seed."""
    import math

    from endomix.labels.synthetic import image_corners, sample_homography

    cfg, size = SyntheticConfig(), 384
    for seed in range(5):
        H = sample_homography(np.random.default_rng(seed), size, cfg)
        rng = np.random.default_rng(seed)
        ang = math.radians(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg))
        ls = math.log(cfg.scale)
        k = math.exp(rng.uniform(-ls, ls))
        t = rng.uniform(-cfg.translation, cfg.translation, 2) * size
        pert = rng.uniform(-cfg.corner_perturb, cfg.corner_perturb, (4, 2)) * size
        R = k * np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
        c = (size - 1) / 2.0
        dst = (image_corners(size) - c) @ R.T + c + t + pert
        assert H[2, 2] == 1.0
        err = np.abs(project_h(H, image_corners(size)) - dst).max()
        assert err < 1e-4, err

def test_build_is_sound_and_labels_are_exact(built, sources):
    assert verify_dataset(built) == []
    man = load_manifest(built)
    assert man["totals"]["clips"] == 5 and man["totals"]["frames"] == 15 and man["totals"]["pairs"] == 10
    assert man["label_types"] == ["synthetic"] and man["domains"] == ["synthetic"]
    assert failed_pairs(man) == 0 and man["failures"] == []
    ds = ShardDataset(built)
    assert len(ds) == 10
    for i in range(len(ds)):
        p = ds[i]
        assert p.image_s.shape == p.image_t.shape == (128, 128, 3)
        assert p.frames == (0, 1 + i % 2)
        assert p.corr.dtype == np.float32 and len(p.corr) == 300
        c = p.corr.astype(np.float64)
        err = np.linalg.norm(project_h(p.homography, c[:, :2]) - c[:, 2:], axis=1)
        assert err.max() < 0.01
        # Sub-pixel jitter: coordinates are not on the integer grid.
        assert np.mean(c[:, 2] != np.round(c[:, 2])) > 0.95
        # No correspondence outside either FOV mask (nearest pixel).
        for m, xy in ((p.mask_s, c[:, :2]), (p.mask_t, c[:, 2:])):
            xi, yi = np.rint(xy[:, 0]).astype(int), np.rint(xy[:, 1]).astype(int)
            assert m[yi, xi].all()
        # The pixels agree where the labels say they should (PNG is lossless; bilinear warp).
        g_s = cv2.cvtColor(p.image_s, cv2.COLOR_RGB2GRAY).astype(np.float64)
        g_t = cv2.cvtColor(p.image_t, cv2.COLOR_RGB2GRAY).astype(np.float64)
        diff = np.abs(bilinear_sample(g_s, c[:, :2]) - bilinear_sample(g_t, c[:, 2:]))
        shifted = np.abs(bilinear_sample(g_s, c[:, :2] + 3.0) - bilinear_sample(g_t, c[:, 2:]))
        assert np.nanmedian(diff) < 2.0 < np.nanmedian(shifted)
        # The target mask lies inside the camera FOV (same endoscope) and outside it the image is black.
        assert not (p.mask_t & ~p.mask_s).any() and (p.image_t[~p.mask_t] == 0).all()


def test_same_seed_same_bytes_other_seed_differs(built, sources, tmp_path):
    build_synthetic(sources, tmp_path / "again", _cfg(seed=3))
    assert _shas(tmp_path / "again") == _shas(built)
    build_synthetic(sources, tmp_path / "other", _cfg(seed=4))
    assert all(a != b for a, b in zip(_shas(tmp_path / "other"), _shas(built), strict=True))


def test_resume_after_killed_build_gives_same_bytes(built, sources, tmp_path):
    out = tmp_path / "resume"
    shutil.copytree(built, out)
    (out / "shard-00001.h5").unlink()
    (out / "manifest.json").unlink()
    (out / "shard-00001.h5.tmp").write_bytes(b"half-written")
    build_synthetic(sources, out, _cfg(seed=3))
    assert _shas(out) == _shas(built)
    assert not (out / "shard-00001.h5.tmp").exists()
    assert verify_dataset(out) == []


def test_two_workers_write_the_same_bytes(built, sources, tmp_path):
    man = build_synthetic(sources, tmp_path / "w2", _cfg(seed=3, workers=2))
    assert _shas(tmp_path / "w2") == _shas(built)
    assert "workers" not in man["config"]


def test_elastic_labels_are_exact(sources, tmp_path):
    """Stored elastic correspondences equal H^-1 B(y) computed independently from the replayed field."""
    cfg = _cfg(seed=5, elastic=True, elastic_alpha=3.0, elastic_sigma=16.0, pairs_per_image=2)
    out = tmp_path / "el"
    build_synthetic(sources[:2], out, cfg)
    assert verify_dataset(out) == []
    ds = ShardDataset(out)
    units = collect_sources(sources[:2])
    checked = 0
    for u_i, unit in enumerate(units):
        img, mask, _ = load_source(unit)
        src, smask = square_crop_resize(img, mask, cfg.size)
        rng = unit_rng(cfg.seed, u_i)
        replay = [make_pair(src, smask, rng, cfg)[0] for _ in range(cfg.pairs_per_image)]
        for j, pair in enumerate(replay):
            p = ds[u_i * cfg.pairs_per_image + j]
            np.testing.assert_array_equal(p.image_t, pair.image)
            c = p.corr.astype(np.float64)
            y = c[:, 2:]
            disp = np.stack([bilinear_sample(pair.field[k], y) for k in range(2)], axis=1)
            expect = project_h(np.linalg.inv(p.homography), y + disp)
            assert np.abs(expect - c[:, :2]).max() < 0.01
            # The field really moves the points: plain H^-1 would be off by up to alpha px.
            plain = project_h(np.linalg.inv(p.homography), y)
            assert np.linalg.norm(plain - c[:, :2], axis=1).max() > 0.5
            g_s = cv2.cvtColor(p.image_s, cv2.COLOR_RGB2GRAY).astype(np.float64)
            g_t = cv2.cvtColor(p.image_t, cv2.COLOR_RGB2GRAY).astype(np.float64)
            assert np.nanmedian(np.abs(bilinear_sample(g_s, c[:, :2]) - bilinear_sample(g_t, y))) < 2.0
            checked += 1
    assert checked == 4


def test_impossible_overlap_is_bounded_and_reported(sources, tmp_path):
    cfg = _cfg(min_overlap=1.0, max_retries=3)
    man = build_synthetic(sources[:3], tmp_path / "never", cfg)
    assert man["totals"]["pairs"] == 0
    assert len(man["failures"]) == 3 and failed_pairs(man) == 6
    assert "no acceptable warp" in man["failures"][0]["reason"]
    res = CliRunner().invoke(app, ["build-synthetic", str(sources[0]), "--out", str(tmp_path / "never_cli"),
                                   "--size", "64", "--min-overlap", "1.0", "--max-retries", "2", "-q"])
    assert res.exit_code == 2
    assert "no pairs were produced" in res.stderr and "Traceback" not in res.output
    assert verify_dataset(tmp_path / "never_cli")  # the empty dataset it leaves never verifies
    res = CliRunner().invoke(app, ["build-synthetic", str(sources[0]), "--out", str(tmp_path / "o2"),
                                   "--min-overlap", "2"])
    assert res.exit_code == 2 and "must be in [0, 1], got 2.0" in res.output


def test_cli_build_and_bad_source(sources, tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli"
    res = runner.invoke(app, ["build-synthetic", str(sources[0]), str(sources[1]), "--out", str(out),
                              "--size", "64", "--pairs-per-image", "3", "--corr-per-pair", "50",
                              "--seed", "1", "--encoding", "jpeg", "--json", "-q"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["pairs"] == 6 and summary["correspondences"] == 300 and summary["failed_pairs"] == 0
    man = load_manifest(out)
    assert man["encoding"] == "jpeg" and man["config"]["size"] == 64 and man["seed"] == 1
    res = runner.invoke(app, ["build-synthetic", str(tmp_path / "missing"), "--out", str(tmp_path / "x")])
    assert res.exit_code != 0
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "does not exist" in lines[0]
    assert "Traceback" not in res.output
    # One bad source among good ones: the others are built, the bad one is listed, the exit is non-zero.
    res = runner.invoke(app, ["build-synthetic", str(sources[0]), str(tmp_path / "missing"), "--out",
                              str(tmp_path / "some"), "--size", "64", "--pairs-per-image", "1", "-q"])
    assert res.exit_code == 2, res.output
    assert f"failed input {tmp_path / 'missing'}: source" in res.output
    assert "error: 1 input(s) failed (listed above)" in res.output
    assert load_manifest(tmp_path / "some")["totals"]["pairs"] == 1 and verify_dataset(tmp_path / "some") == []


def test_recipe_holds_every_key_with_its_default():
    import tomllib

    raw = tomllib.loads((REPO / "pipelines" / "synthetic.toml").read_text())["build_synthetic"]
    import dataclasses

    assert set(raw) == {f.name for f in dataclasses.fields(SyntheticConfig)}
    assert load_config(SyntheticConfig, REPO / "pipelines" / "synthetic.toml", section="build_synthetic") == \
        SyntheticConfig()


def test_video_source_every_kth_frame(shared_data, tmp_path):
    video = shared_data / "surgery-video" / "short_source.mp4"
    units = collect_sources([video], video_stride=10)
    assert [u["index"] for u in units] == [0, 10]
    man = build_synthetic([video], tmp_path / "vid", _cfg(size=64, video_stride=10, pairs_per_image=1,
                                                          corr_per_pair=50))
    assert man["totals"]["pairs"] == 2 and verify_dataset(tmp_path / "vid") == []
    assert sorted(ShardDataset(tmp_path / "vid").clips[i].name for i in range(2)) == \
        ["000000_short_source_f000000", "000001_short_source_f000010"]


def test_clip_folder_source(bladder_frames, tmp_path):
    clips = pytest.importorskip("endomix.ingest.clips")
    root = tmp_path / "clips"
    clip_dir = root / "bladder_c0000"
    (clip_dir / "frames").mkdir(parents=True)
    frames = [cv2.imread(str(p)) for p in bladder_frames[:3]]
    for i, f in enumerate(frames):
        cv2.imwrite(str(clip_dir / "frames" / f"{i:06d}.png"), f)
    h, w = frames[0].shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    fov = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2 < (0.45 * w) ** 2)
    cv2.imwrite(str(clip_dir / "fov_mask.png"), fov.astype(np.uint8) * 255)
    meta = {"schema": "endomix.clip", "schema_version": 1, "clip_id": "bladder_c0000", "source": "x",
            "source_kind": "images", "start_s": 0.0, "end_s": 0.3, "fps": 10.0, "n_frames": 3,
            "original_size": [w, h], "size": [w, h], "timestamps_s": [0.0, 0.1, 0.2],
            "source_frame_indices": [0, 7, 13], "fov": {"method": "test"}}
    (clip_dir / "clip.json").write_text(json.dumps(meta))
    index = {"schema": "endomix.clips", "schema_version": 1, "command": "", "config": {},
             "clips": ["bladder_c0000"], "failures": []}
    (root / "clips.json").write_text(json.dumps(index))
    assert len(clips.find_clips([root])) == 1
    units = collect_sources([root], video_stride=1)
    assert [(u["kind"], u["index"]) for u in units] == [("clip", 0), ("clip", 1), ("clip", 2)]
    assert [u["index"] for u in collect_sources([root], video_stride=2)] == [0, 2]
    out = tmp_path / "from_clips"
    man = build_synthetic([root], out, _cfg(pairs_per_image=1, video_stride=1))
    assert man["totals"]["pairs"] == 3 and verify_dataset(out) == []
    ds = ShardDataset(out)
    for i in range(3):
        p = ds[i]
        c = p.corr.astype(np.float64)
        assert np.linalg.norm(project_h(p.homography, c[:, :2]) - c[:, 2:], axis=1).max() < 0.01
        xi, yi = np.rint(c[:, 0]).astype(int), np.rint(c[:, 1]).astype(int)
        assert p.mask_s[yi, xi].all()
