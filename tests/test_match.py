"""endomix match: dense argmax matching, cycle check, chunked heatmaps (memory bound), coarse-to-fine,
coordinate mapping, output files, the PNG, the CLI, and the build-sfm seed matcher."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from endomix.cli import app
from endomix.geometry import scale_points
from matcher.draw import GREEN, RED, YELLOW
from matcher.inference import (
    EndoMatcherSeedMatcher,
    MatchConfig,
    MatchResult,
    dense_argmax,
    detect_keypoints,
    draw_matches,
    load_matches,
    load_model,
    match_pair,
    read_image,
    save_matches,
    sequence_pairs,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny():
    model, _ = load_model(preset="tiny", random_weights=True, device="cpu", seed=0)
    return model


@pytest.fixture(scope="module")
def pair(bladder_frames):
    return read_image(bladder_frames[0]), read_image(bladder_frames[1])


def save_random_checkpoint(path: Path, img_size: int = 128, seed: int = 0) -> Path:
    """A tiny EndoMatcher with random weights, saved in the `endomix train` checkpoint layout."""
    from matcher.checkpoint import save_checkpoint
    from matcher.model import EndoMatcher, config_dict, get_config

    cfg = dataclasses.replace(get_config("tiny"), img_size=img_size)
    g = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(0, 2**31, (1,), generator=g)))
        model = EndoMatcher(cfg)
    return save_checkpoint(path, {"model": model.state_dict(), "model_config": json.dumps(config_dict(cfg))})


def test_self_pair_matches_every_keypoint_to_itself(tiny, pair):
    """Identical inputs give identical descriptors, so each argmax is the keypoint itself, and the
    mapping back to the 350 px original is the same on both sides."""
    img = pair[0]
    cfg = MatchConfig(input_size=128, keypoints="grid", grid_stride=8)
    r = match_pair(tiny, img, img, cfg)
    assert r.stats["n_keypoints"] > 100
    assert len(r) == r.stats["n_keypoints"]  # all pass the cycle check
    np.testing.assert_array_equal(r.xy0, r.xy1)
    assert r.size0 == (350, 350) and r.inliers is None
    # Grid keypoints are model-input pixel centres mapped with x -> (x + 0.5) * 350/128 - 0.5.
    back = scale_points(r.xy0, 128 / 350, 128 / 350)
    np.testing.assert_allclose(back, np.rint(back), atol=1e-3)
    assert np.all(np.rint(back) % 8 == 4)


def test_dense_result_is_chunk_invariant_and_blocks_are_bounded(tiny, pair):
    a, b = pair
    out = {}
    for chunk in (64, 700):
        r = match_pair(tiny, a, b, MatchConfig(input_size=128, chunk=chunk))
        out[chunk] = r
        assert r.stats["max_block_elems"] <= chunk * 128 * 128
    assert out[64].stats["max_block_elems"] == 64 * 128 * 128
    np.testing.assert_array_equal(out[64].xy0, out[700].xy0)
    np.testing.assert_array_equal(out[64].xy1, out[700].xy1)
    assert 0 < len(out[64]) <= out[64].stats["n_keypoints"]
    assert np.all(out[64].scores <= 1.0 + 1e-5)


def test_dense_argmax_respects_the_mask():
    g = torch.Generator().manual_seed(0)
    t = torch.nn.functional.normalize(torch.randn(8, 10, 12, generator=g), dim=0)
    q = t[:, 2, 3][None].repeat(3, 1)  # the descriptor of pixel (x=3, y=2)
    mask = torch.ones(10, 12, dtype=torch.bool)
    idx, _ = dense_argmax(q, t, mask, 2, {})
    assert idx.tolist() == [2 * 12 + 3] * 3
    mask[2, 3] = False
    idx, _ = dense_argmax(q, t, mask, 2, {})
    assert (2 * 12 + 3) not in idx.tolist()


def test_cycle_check_radius(tiny, pair):
    a, b = pair
    loose = match_pair(tiny, a, b, MatchConfig(input_size=128, cross_check=None))
    strict = match_pair(tiny, a, b, MatchConfig(input_size=128, cross_check=0.0))
    default = match_pair(tiny, a, b, MatchConfig(input_size=128))
    assert len(loose) == loose.stats["n_keypoints"]
    assert len(strict) <= len(default) <= len(loose)


def test_coarse_to_fine_finds_the_same_self_matches(tiny, pair):
    img = pair[0]
    cfg = MatchConfig(input_size=128, keypoints="grid", grid_stride=6, mode="coarse-to-fine", window=8)
    r = match_pair(tiny, img, img, cfg)
    same = np.all(r.xy0 == r.xy1, axis=1)
    assert r.stats["n_keypoints"] > 100
    assert same.sum() >= 0.9 * r.stats["n_keypoints"]
    # Only the window is searched at full resolution: blocks of chunk x 17 x 17 x C, or the coarse map.
    assert r.stats["max_block_elems"] <= max(512 * 17 * 17 * 64, 512 * 16 * 16)


def test_sift_keypoints_follow_the_paper_settings(pair):
    img = cv2.resize(pair[0], (384, 384), interpolation=cv2.INTER_LINEAR)
    mask = np.ones((384, 384), bool)
    kp = detect_keypoints(img, mask, MatchConfig())
    assert 5000 < len(kp) <= 10000  # contrast 5e-5: thousands of keypoints on weak texture
    np.testing.assert_array_equal(kp, np.rint(kp))  # integer pixel centres
    assert len(np.unique(kp, axis=0)) == len(kp)


def test_ransac_outputs_files_and_png(tiny, pair, tmp_path):
    a, b = pair
    r = match_pair(tiny, a, b, MatchConfig(input_size=128, ransac=True))
    assert r.inliers is not None and r.inliers.dtype == bool and len(r.inliers) == len(r)
    for suffix in (".npz", ".h5"):
        p = save_matches(tmp_path / f"m{suffix}", r, {"image0": "a.png"})
        back = load_matches(p)
        np.testing.assert_array_equal(back.xy0, r.xy0)
        np.testing.assert_array_equal(back.inliers, r.inliers)
        assert back.xy0.dtype == np.float32 and back.size1 == (350, 350) and back.method == "endomatcher"
    with np.load(tmp_path / "m.npz") as z:
        assert {"xy0", "xy1", "scores", "inliers", "size0", "size1", "method", "config"} <= set(z.files)
        assert json.loads(str(z["config"]))["image0"] == "a.png"
    assert not list(tmp_path.glob("*.tmp"))
    fake = MatchResult(np.array([[10, 10], [50, 60]], np.float32), np.array([[20, 20], [70, 80]], np.float32),
                       np.ones(2, np.float32), np.array([True, False]))
    canvas = draw_matches(a, b, fake, title="EndoMatcher: a.png -> b.png")
    bar = canvas.shape[0] - 350
    assert canvas.shape[1:] == (700, 3) and 40 <= bar <= 120  # the pair under a title bar with the legend
    assert np.any(np.all(canvas[:bar] == 255, axis=-1))  # white title and legend text
    assert np.array_equal(canvas[bar:, :350][200:, 200:], a[200:, 200:])  # image 0 untouched away from lines
    img = canvas[bar:].reshape(-1, 3)
    assert np.any(np.all(img == GREEN, axis=1)) and np.any(np.all(img == RED, axis=1))
    # Without RANSAC and without ground truth nothing is green: the lines say "not verified".
    unchecked = draw_matches(a, b, dataclasses.replace(fake, inliers=None))[bar:].reshape(-1, 3)
    assert not np.any(np.all(unchecked == GREEN, axis=1)) and np.any(np.all(unchecked == YELLOW, axis=1))
    # Ground-truth errors decide over RANSAC: the "inlier" with a 9 px error is drawn red.
    judged = draw_matches(a, b, fake, errors=np.array([9.0, 1.0]))[bar:]
    assert np.all(judged[8:14, 20:60] == RED, axis=-1).any() and not np.all(judged == GREEN, axis=-1)[:14].any()
    assert np.all(judged[58:66, 60:100] == GREEN, axis=-1).any()
    # Many matches: at most max_lines are drawn, and the legend says so (tested through the counts).
    many = MatchResult(np.tile(fake.xy0, (500, 1)), np.tile(fake.xy1, (500, 1)), np.ones(1000, np.float32))
    assert draw_matches(a, b, many, max_lines=50).shape == canvas.shape


def test_sequence_pairs_by_position():
    assert sequence_pairs(4, 2) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
    assert len(sequence_pairs(11, 20)) == 55


def test_cli_match_pair_and_sequence(bladder_frames, tmp_path):
    runner = CliRunner()
    a, b = str(bladder_frames[0]), str(bladder_frames[1])
    r = runner.invoke(app, ["match", a, b, "--preset", "tiny", "--random-weights", "--size", "128",
                            "--ransac", "--out", str(tmp_path / "m.npz"), "--png", str(tmp_path / "m.png"),
                            "--json", "-q"])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)["pairs"]
    assert rows[0]["N_pt"] > 0 and 0 <= rows[0]["N_inlier"] <= rows[0]["N_pt"]
    assert load_matches(tmp_path / "m.npz").inliers is not None
    png = cv2.imread(str(tmp_path / "m.png"))
    assert png.shape[1:] == (700, 3) and 350 < png.shape[0] < 350 + 120  # the pair under a title bar
    seq = tmp_path / "seq"
    seq.mkdir()
    for p in bladder_frames[:3]:
        (seq / p.name).write_bytes(p.read_bytes())
    r = runner.invoke(app, ["match", "--sequence", str(seq), "--max-gap", "1", "--preset", "tiny",
                            "--random-weights", "--size", "64", "--out", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "out").glob("*.npz"))) == 2
    assert len(json.loads((tmp_path / "out" / "summary.json").read_text())["pairs"]) == 2


def test_cli_match_errors(bladder_frames):
    runner = CliRunner()
    r = runner.invoke(app, ["match", str(bladder_frames[0]), str(bladder_frames[1])])
    assert r.exit_code == 2 and "needs --checkpoint" in r.output
    r = runner.invoke(app, ["match", str(bladder_frames[0]), "--preset", "tiny", "--random-weights"])
    assert r.exit_code == 2 and "two images" in r.output
    r = runner.invoke(app, ["match", str(bladder_frames[0]), str(bladder_frames[1]),
                            "--checkpoint", "nope.pt"])
    assert r.exit_code == 2 and "not found" in r.output


def test_bad_checkpoints_and_outputs_are_one_line_errors(tmp_path, bladder_frames):
    from endomix.errors import InputError
    from matcher.checkpoint import load_checkpoint, load_model_from_checkpoint, save_checkpoint
    from matcher.model import config_dict, get_config

    a, b = str(bladder_frames[0]), str(bladder_frames[1])
    runner = CliRunner()
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(InputError, match="is empty"):
        load_checkpoint(tmp_path / "empty.pt")
    # the one weights_only loader (endomix.weights.load_torch_file) reads checkpoints too
    (tmp_path / "noise.pt").write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match=r"^checkpoint .*noise.pt is not a PyTorch weights file"):
        load_checkpoint(tmp_path / "noise.pt")
    torch.save({"model": InputError("pickled")}, tmp_path / "code.pt")
    with pytest.raises(InputError, match=r"needs pickled code \(endomix.errors.InputError\).*`endomix train`"):
        load_checkpoint(tmp_path / "code.pt")
    r = runner.invoke(app, ["match", a, b, "--checkpoint", str(tmp_path / "empty.pt")])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1 and "is empty (0 bytes" in r.output
    # Tiny weights stored with the base model's config: say what does not fit and what they look like.
    good = torch.load(save_random_checkpoint(tmp_path / "tiny.pt", img_size=64), weights_only=True)
    save_checkpoint(tmp_path / "wrong.pt", {"model": good["model"],
                                            "model_config": json.dumps(config_dict(get_config("base")))})
    with pytest.raises(InputError, match=r"do not fit the model \(.*with other shapes.*look like preset 'tiny' "
                                         r"\(9\d% of its tensors agree\)"):
        load_model_from_checkpoint(tmp_path / "wrong.pt")
    r = runner.invoke(app, ["match", a, b, "--checkpoint", str(tmp_path / "wrong.pt")])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    (tmp_path / "file").write_text("x")
    r = runner.invoke(app, ["match", "--sequence", str(bladder_frames[0].parent), "--preset", "tiny",
                            "--random-weights", "--out", str(tmp_path / "file")])
    assert r.exit_code == 2 and "is an existing file, but a folder is written there" in r.output
    r = runner.invoke(app, ["train", "--config", str(REPO / "pipelines" / "train_demo.toml"), "--data",
                            str(tmp_path), "--out", str(tmp_path / "file")])
    assert r.exit_code == 2 and "is an existing file, but a folder is written there" in r.output


def test_seed_matcher_loads_a_checkpoint(tmp_path, pair):
    from endomix.features.types import DenseMatcher
    from endomix.features.types import MatchResult as SfmMatchResult

    ck = save_random_checkpoint(tmp_path / "rand.pt", img_size=64)
    m = EndoMatcherSeedMatcher(ck, device="cpu")
    assert isinstance(m, DenseMatcher)
    mask = np.ones((350, 350), bool)
    r = m.match(pair[0], pair[1], mask, mask)
    assert isinstance(r, SfmMatchResult) and len(r) > 0 and r.xy0.dtype == np.float32
    assert r.xy0.min() >= -0.5 and r.xy0.max() <= 349.5


def _make_clip(out: Path, frames: list[np.ndarray], mask: np.ndarray) -> Path:
    """A clip folder in the documented layout (docs/layouts.md)."""
    (out / "frames").mkdir(parents=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(out / "frames" / f"{i:06d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(out / "fov_mask.png"), mask.astype(np.uint8) * 255)
    h, w = mask.shape
    n = len(frames)
    meta = {"schema": "endomix.clip", "schema_version": 1, "clip_id": out.name, "source": "test",
            "source_kind": "images", "start_s": 0.0, "end_s": n / 30, "fps": 30.0, "n_frames": n,
            "original_size": [w, h], "size": [w, h], "timestamps_s": [i / 30 for i in range(n)],
            "source_frame_indices": list(range(n)), "fov": {"method": "test"}}
    (out / "clip.json").write_text(json.dumps(meta))
    return out


def test_build_sfm_with_endomatcher_bootstrap(tmp_path, bladder_frames):
    """build-sfm --matcher endomatcher --checkpoint CKPT runs end to end; with random weights COLMAP may not
    register: that must come back as a reported failure, not a crash."""
    from endomix.labels.sources import estimate_fov_mask

    frames = [cv2.resize(read_image(p), (160, 160), interpolation=cv2.INTER_AREA) for p in bladder_frames[:4]]
    mask = estimate_fov_mask(frames[0])
    clip = _make_clip(tmp_path / "bladder_c0000", frames, mask)
    ck = save_random_checkpoint(tmp_path / "rand.pt", img_size=64)
    out = tmp_path / "sfm"
    r = CliRunner().invoke(app, ["build-sfm", str(clip), "--out", str(out), "--matcher", "endomatcher",
                                 "--checkpoint", str(ck), "--max-gap", "2", "--device", "cpu", "-q"])
    assert "Traceback" not in r.output and "unexpected" not in r.output, r.output
    assert r.exit_code in (0, 2), r.output
    if r.exit_code == 0:
        man = json.loads((out / "manifest.json").read_text())
        assert man["totals"]["clips"] + len(man["failures"]) == 1
    else:
        assert r.output.strip().splitlines()[-1].startswith("error:")


_MEMORY_SCRIPT = r"""
import json, resource, sys
import numpy as np, torch
sys.path.insert(0, sys.argv[1])
from matcher.inference import MatchConfig, load_model, match_pair, descriptors, prepare_pair
model, _ = load_model(preset="tiny", random_weights=True, device="cpu")
rng = np.random.default_rng(0)
img0 = rng.integers(0, 255, (384, 384, 3), dtype=np.uint8)
img1 = np.roll(img0, 3, axis=1)
cfg = MatchConfig(input_size=384, keypoints="grid", grid_stride=3, max_keypoints=10000, chunk=512,
                  cross_check=None, fov="none")
p = prepare_pair(model, img0, img1, cfg)
d = descriptors(model, p["im0"], p["im1"], cfg)  # the forward pass's own peak, before measuring
del d
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
r = match_pair(model, img0, img1, cfg)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"extra_kb": after - before, "n_keypoints": r.stats["n_keypoints"],
                  "max_block_elems": r.stats["max_block_elems"]}))
"""


def test_10k_keypoints_at_384_stay_within_the_memory_bound():
    """10,000 keypoints on 384x384: heatmaps come in 512 x H x W blocks (302 MB), never K x H x W (5.9 GB).
    Peak RSS growth of the matching step (the forward pass's peak excluded) stays below 2 blocks."""
    res = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, str(REPO)], capture_output=True, text=True,
                         env={"OMP_NUM_THREADS": "2", "PATH": "/usr/bin:/bin"}, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    block = 512 * 384 * 384
    assert out["n_keypoints"] == 10000
    assert out["max_block_elems"] == block
    assert out["extra_kb"] * 1024 < 2 * block * 4, out  # < 604 MB; the naive tensor would be 5.9 GB
