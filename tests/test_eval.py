"""endomix eval: metric definitions on constructed inputs (KR, HEA, PCK, MDPA), the three methods on the
real bladder sequence and on homography pairs built from it, and a tiny model trained here."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from endomix.cli import app
from matcher.eval import (
    EndoMatcherMethod,
    EvalConfig,
    build_methods,
    evaluate,
    homography_accuracy,
    keep_ratio,
    load_motion_labels,
    predict_direction,
    project_h,
)
from matcher.inference import MatchConfig, MatchResult, load_model, read_image

SIZE = 64  # training and evaluation size of the trained-model test: about 80 steps fit in ~30 s


def save_random_checkpoint(path: Path, img_size: int = 128, seed: int = 0) -> Path:
    """A tiny EndoMatcher with random weights, saved in the `endomix train` checkpoint layout."""
    from matcher.checkpoint import save_checkpoint
    from matcher.model import EndoMatcher, config_dict, get_config

    cfg = dataclasses.replace(get_config("tiny"), img_size=img_size)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = EndoMatcher(cfg)
    return save_checkpoint(path, {"model": model.state_dict(), "model_config": json.dumps(config_dict(cfg))})


@pytest.fixture(scope="session")
def hom_sets(tmp_path_factory, bladder_frames) -> dict[str, Path]:
    """Homography-labelled shards from the bladder frames: 9 training sources, 2 held out."""
    from endomix.labels.synthetic import SyntheticConfig, build_synthetic

    root = tmp_path_factory.mktemp("hom")
    out = {}
    for name, frames, size, n, seed in (("train", bladder_frames[:9], SIZE, 8, 0),
                                        ("held", bladder_frames[9:], SIZE, 2, 1),
                                        ("held128", bladder_frames[9:], 128, 1, 1)):
        build_synthetic([str(p) for p in frames], root / name,
                        SyntheticConfig(size=size, pairs_per_image=n, corr_per_pair=400, seed=seed))
        out[name] = root / name
    return out


@pytest.fixture(scope="session")
def trained_ckpt(tmp_path_factory, hom_sets) -> Path:
    """The tiny model trained for 80 steps on the training homography pairs (matcher.train's API)."""
    from matcher.train import DataConfig, ModelSection, RunOptions, StageConfig, TrainConfig, train

    cfg = TrainConfig(
        stages=(StageConfig(name="syn", epochs=10, label_types=("synthetic",), batch_size=4, lr=1e-3,
                            mgda=False, val_fraction=0.0),),
        model=ModelSection(preset="tiny", img_size=SIZE), data=DataConfig(size=SIZE, corr_per_pair=10),
        seed=0, tensorboard=False, log_every=1000)
    res = train(cfg, [hom_sets["train"]], tmp_path_factory.mktemp("run"),
                RunOptions(device="cpu", max_steps=80))
    return Path(res.checkpoints["last"])


@pytest.fixture(scope="session")
def motion_labels(tmp_path_factory, bladder_frames) -> Path:
    """Hand-made motion-direction labels: a bladder frame and six known warps of it (camera moves)."""
    root = tmp_path_factory.mktemp("motion")
    clip = root / "clip_a"
    clip.mkdir()
    base = cv2.resize(read_image(bladder_frames[3]), (160, 160), interpolation=cv2.INTER_AREA)
    c = 79.5
    warps = {  # camera direction -> affine warp of the image content
        "forward": [[1.2, 0, -0.2 * c], [0, 1.2, -0.2 * c]],
        "backward": [[0.83, 0, 0.17 * c], [0, 0.83, 0.17 * c]],
        "left": [[1, 0, 12], [0, 1, 0]],  # content moves right
        "right": [[1, 0, -12], [0, 1, 0]],
        "up": [[1, 0, 0], [0, 1, 12]],  # content moves down
        "down": [[1, 0, 0], [0, 1, -12]],
    }
    cv2.imwrite(str(clip / "000.png"), cv2.cvtColor(base, cv2.COLOR_RGB2BGR))
    items = []
    for k, (d, m) in enumerate(warps.items(), start=1):
        img = cv2.warpAffine(base, np.array(m, np.float64), (160, 160), flags=cv2.INTER_LINEAR)
        cv2.imwrite(str(clip / f"{k:03d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        items.append({"clip": "clip_a", "frame_a": 0, "frame_b": k, "direction": d})
    path = root / "labels.json"
    path.write_text(json.dumps({"schema": "endomix.motion", "schema_version": 1, "items": items}))
    (root / "labels.csv").write_text("clip,frame_a,frame_b,direction\n"
                                     + "".join(f"clip_a,000.png,{k:03d}.png,{it['direction']}\n"
                                               for k, it in enumerate(items, start=1)))
    return path


# ---------------------------------------------------------------- definitions on constructed inputs


def test_keep_ratio():
    assert keep_ratio(3, 4) == 75.0
    assert keep_ratio(0, 0) == 0.0


def test_hea_known_values():
    mask = np.zeros((50, 60), bool)
    mask[10:40, 10:50] = True
    H = np.array([[1.02, 0.01, 3.0], [-0.01, 0.98, -2.0], [1e-5, 0, 1.0]])
    assert homography_accuracy(H, H, mask) == {"HEA@3": 100.0, "HEA@5": 100.0}
    shifted = np.array([[1, 0, 4.0], [0, 1, 0], [0, 0, 1]]) @ H  # every pixel off by exactly 4 px
    assert homography_accuracy(shifted, H, mask) == {"HEA@3": 0.0, "HEA@5": 100.0}
    assert homography_accuracy(None, H, mask)["HEA@5"] == 0.0
    np.testing.assert_allclose(project_h(np.eye(3), np.array([[2.0, 3.0]])), [[2.0, 3.0]])


def test_direction_from_constructed_flows():
    rng = np.random.default_rng(0)
    xy0 = rng.uniform(20, 140, (200, 2))
    c = np.array([79.5, 79.5])
    size = (160, 160)
    assert predict_direction(xy0, c + 1.15 * (xy0 - c), size) == "forward"
    assert predict_direction(xy0, c + 0.87 * (xy0 - c), size) == "backward"
    assert predict_direction(xy0, xy0 + [10, 1], size) == "left"
    assert predict_direction(xy0, xy0 + [-10, 2], size) == "right"
    assert predict_direction(xy0, xy0 + [1, 10], size) == "up"
    assert predict_direction(xy0, xy0 + [0, -10], size) == "down"
    assert predict_direction(xy0[:5], xy0[:5], size) is None  # too few matches


def test_motion_label_formats_agree(motion_labels):
    a = load_motion_labels(motion_labels)
    b = load_motion_labels(motion_labels.with_suffix(".csv"))
    assert [(x.frame_b.name, x.direction) for x in a] == [(x.frame_b.name, x.direction) for x in b]
    assert len(a) == 6 and a[0].frame_a.name == "000.png"
    bad = motion_labels.with_name("bad.json")
    bad.write_text(json.dumps({"schema": "endomix.motion", "items": [
        {"clip": "clip_a", "frame_a": 0, "frame_b": 1, "direction": "sideways"}]}))
    from endomix.errors import InputError

    with pytest.raises(InputError, match="sideways"):
        load_motion_labels(bad)


class Oracle:
    """A dense 'method' that returns the true correspondences: PCK and HEA must be 100%."""

    name = "oracle"
    dense = True
    input_size = SIZE

    def __init__(self, dataset: Path):
        from endomix.shards import ShardDataset

        ds = ShardDataset(dataset)
        self.truth = {self._key(s.image_s, s.image_t): s.homography for s in (ds[i] for i in range(len(ds)))}
        ds.close()

    @staticmethod
    def _key(a: np.ndarray, b: np.ndarray) -> bytes:
        return a.tobytes()[:4096] + b.tobytes()[-4096:]

    def match(self, img0, img1, mask0, mask1) -> MatchResult:
        ys, xs = np.nonzero(mask0[::4, ::4])
        xy0 = np.stack([xs * 4, ys * 4], 1).astype(np.float32)
        return MatchResult(xy0, project_h(self.truth[self._key(img0, img1)], xy0).astype(np.float32),
                           np.ones(len(xy0), np.float32))

    def predict(self, img0, img1, mask0, mask1, xy0):
        return project_h(self.truth[self._key(img0, img1)], xy0).astype(np.float32)


def test_exact_predictions_score_100(hom_sets):
    rep = evaluate([Oracle(hom_sets["held"])], EvalConfig(input_size=SIZE, warmup=False),
                   datasets=[hom_sets["held"]])
    row = rep.rows[0]
    assert rep.columns == ["method", "pairs", "N_pt", "N_inlier", "KR", "P@1", "P@3", "P@5", "correct@3",
                           "coverage", "unscored", "PCK@5", "PCK@10", "PCK@20", "HEA@3", "HEA@5", "FPS", "FPS/1K"]
    assert row["PCK@5"] == pytest.approx(100.0)
    assert row["HEA@3"] == pytest.approx(100.0, abs=0.5)
    assert row["P@1"] == pytest.approx(100.0) and 0.0 < row["unscored"] < 60.0  # some warp out of view
    assert row["correct@3"] > 50 and row["coverage"] > 90.0
    assert rep.data["datasets"][str(hom_sets["held"])] == {"pairs": 4, "labelled": 4, "homography": 4, "pose": 0}
    assert [b["gap"] for b in rep.buckets] == ["synthetic"] and rep.buckets[0]["gt_pairs"] == 4


def test_rescoring_an_export_does_not_match_again(hom_sets, tmp_path):
    """Export then score: scoring the exported matches again with other thresholds calls no matcher."""
    from endomix.errors import InputError
    from matcher.eval import score
    from matcher.eval.baselines import SiftFlannMatcher

    class Counting(SiftFlannMatcher):
        calls = 0

        def match(self, *args):
            Counting.calls += 1
            return super().match(*args)

    cfg = EvalConfig(input_size=SIZE, warmup=False, device="cpu")
    rep = evaluate([Counting(SIZE, contrast=0.01)], cfg, datasets=[hom_sets["held"]], export=tmp_path / "export")
    assert Counting.calls == 4 and sorted(p.name for p in (tmp_path / "export").iterdir()) == ["index.json",
                                                                                                "method0.npz"]
    strict = dataclasses.replace(cfg, ransac_threshold=0.5, precision_thresholds=(0.5, 3.0), correct_threshold=0.5)
    again, other = score(tmp_path / "export", cfg), score(tmp_path / "export", strict)
    assert Counting.calls == 4  # nothing matched again
    assert again.rows == rep.rows and again.details == rep.details
    row, o = rep.rows[0], other.rows[0]
    assert o["N_pt"] == row["N_pt"] and o["P@3"] == row["P@3"] and o["FPS"] == row["FPS"]
    assert o["N_inlier"] <= row["N_inlier"] and o["P@0.5"] <= row["P@1"] and o["correct@0.5"] <= row["correct@3"]
    with pytest.raises(InputError, match="other pairing settings"):
        score(tmp_path / "export", dataclasses.replace(cfg, max_pairs=1))


# ---------------------------------------------------------------- the three methods on real data


def test_eval_cli_three_methods_on_bladder(tmp_path, shared_data, hom_sets, motion_labels):
    """One command, one table: EndoMatcher (random-init checkpoint), SIFT + FLANN and LoFTR (random)
    on the real 11-frame sequence, on homography pairs built from it, and on the motion labels."""
    ck = save_random_checkpoint(tmp_path / "random-tiny.pt", img_size=128)
    cfg = tmp_path / "eval.toml"
    cfg.write_text("[eval]\nwarmup = false\n")
    out = tmp_path / "report.json"
    r = CliRunner().invoke(app, [
        "eval", "--checkpoint", str(ck), "--sift", "--loftr", "--loftr-random",
        "--sequence", str(shared_data / "bladder-cystoscopy"), "--max-gap", "2", "--max-pairs", "3",
        "--data", str(hom_sets["held128"]), "--motion", str(motion_labels), "--size", "128",
        "--config", str(cfg), "--device", "cpu", "--out", str(out), "--png", str(tmp_path / "png"), "-q"])
    assert r.exit_code == 0, r.output
    pngs = sorted((tmp_path / "png").glob("*.png"))  # the first ground-truth pairs, one per method
    assert len(pngs) == 4 * 2 and any(p.name.startswith("identity__") for p in pngs)
    assert cv2.imread(str(pngs[0])).shape[0] > 128  # the pair under its title and legend
    lines = r.stdout.strip().splitlines()
    assert lines[0].split()[:5] == ["method", "pairs", "N_pt", "N_inlier", "KR"]
    assert len(lines[:lines.index("")]) == 2 + 4  # header, rule, 3 methods and the identity row
    assert "without ground truth" in lines[-1] and "N_inlier" in lines[-1]
    rep = json.loads(out.read_text())
    rows = {row["method"]: row for row in rep["rows"]}
    assert set(rows) == {"EndoMatcher (random-tiny)", "SIFT+FLANN", "LoFTR (random)", "identity"}
    n_hom = rep["data"]["datasets"][str(hom_sets["held128"])]["homography"]
    for name, row in rows.items():
        assert row["pairs"] == 3 + n_hom  # the sequence pairs and the homography pairs
        assert 0 <= row["N_inlier"] <= row["N_pt"]
        assert 0.0 <= row["KR"] <= 100.0
        assert 0.0 <= row["HEA@3"] <= row["HEA@5"] <= 100.0
        assert 0.0 <= row["MDPA"] <= 100.0
        assert 0.0 <= row["P@1"] <= row["P@3"] <= row["P@5"] <= 100.0
        assert row["FPS"] > 0 and row["FPS/1K"] >= 0
        seq = rep["details"][name]["sequences"][str(shared_data / "bladder-cystoscopy")]
        assert seq["pairs"] == 3 and 0.0 <= seq["KR"] <= 100.0
        if name != "LoFTR (random)":  # random LoFTR may have no scorable match: n/a
            assert 0.0 <= row["PCK@5"] <= row["PCK@10"] <= row["PCK@20"] <= 100.0  # every method has PCK
    em = rows["EndoMatcher (random-tiny)"]
    assert em["N_pt"] > 100  # dense: hundreds of cycle-consistent matches even with random weights
    assert rep["details"]["SIFT+FLANN"]["pck_at"] == "own matches"
    assert rep["details"]["EndoMatcher (random-tiny)"]["pck_at"] == "labelled points"
    assert rows["identity"]["KR"] == pytest.approx(100.0)  # x_t = x_s is perfectly "consistent"
    for name, row in rows.items():  # MDPA = share of labelled pairs whose predicted direction is right
        items = rep["details"][name]["motion"]
        assert len(items) == 3
        assert row["MDPA"] == pytest.approx(100.0 * np.mean([i["predicted"] == i["label"] for i in items]))


def test_mdpa_recovers_known_camera_motions(motion_labels):
    """Matches of a low-threshold SIFT on exact warps of one frame give every direction right. (The
    paper's default-threshold SIFT finds fewer than 8 matches on these frames: no prediction, as the
    paper's 1.1% MDPA for SIFT suggests.)"""
    from matcher.eval.baselines import SiftFlannMatcher

    cfg = EvalConfig(input_size=128, warmup=False)
    rep = evaluate([SiftFlannMatcher(128, contrast=0.01), SiftFlannMatcher(128)], cfg, motion=[motion_labels])
    assert rep.columns == ["method", "MDPA", "FPS", "FPS/1K"]
    assert rep.rows[0]["MDPA"] == 100.0
    assert rep.rows[1]["MDPA"] < 100.0


def test_eval_needs_a_method_and_data(shared_data):
    r = CliRunner().invoke(app, ["eval", "--sequence", str(shared_data / "bladder-cystoscopy")])
    assert r.exit_code == 2 and "no method" in r.output
    r = CliRunner().invoke(app, ["eval", "--sift"])
    assert r.exit_code == 2 and "nothing to evaluate" in r.output


# ---------------------------------------------------------------- a model trained here


def test_trained_tiny_model_hea_and_pck_on_held_out_pairs(trained_ckpt, hom_sets):
    """80 steps on 72 homography pairs of 9 frames; held-out pairs of the 2 other frames, at 64 px.
    Measured (seed 0, 1 thread): HEA@5 80.6, PCK@10 94.3 trained; HEA@5 22.6, PCK@10 62.1 random."""
    cfg = EvalConfig(input_size=SIZE, warmup=False)
    trained, _ = load_model(trained_ckpt, device="cpu")
    rand, _ = load_model(preset="tiny", random_weights=True, device="cpu")
    mcfg = cfg.match_config()
    assert isinstance(mcfg, MatchConfig) and mcfg.input_size == SIZE
    methods = [EndoMatcherMethod(trained, mcfg, "trained"), EndoMatcherMethod(rand, mcfg, "random")]
    rep = evaluate(methods, cfg, datasets=[hom_sets["held"]])
    t, r = rep.rows
    assert t["HEA@5"] >= 50.0, t
    assert t["PCK@10"] >= 75.0, t
    assert t["PCK@10"] > r["PCK@10"] and t["HEA@5"] > r["HEA@5"]


def test_build_methods_names_rows(tmp_path):
    a = save_random_checkpoint(tmp_path / "a" / "best.pt", img_size=64)
    b = save_random_checkpoint(tmp_path / "b" / "best.pt", img_size=64)
    ms = build_methods(EvalConfig(input_size=64, device="cpu"), [a, b], sift=True)
    assert [m.name for m in ms] == ["EndoMatcher (best)", "EndoMatcher (b/best)", "SIFT+FLANN", "identity"]


# ---------------------------------------------------------------- ground truth tells good from bad

GT_SIZE = 192  # bladder SfM labels and evaluation; the simulator clip is 128 px


@pytest.fixture(scope="session")
def bladder_sfm(tmp_path_factory, bladder_frames) -> Path:
    """SfM labels (poses, intrinsics, correspondences) of the 11 real bladder frames at 192 px."""
    from test_build_sfm import SIFT, _bladder, make_clip  # the clip layout written by hand, as there

    from endomix.executors import ExecutorConfig
    from endomix.labels.sfm.build import build_sfm

    root = tmp_path_factory.mktemp("bladder_sfm")
    frames, mask = _bladder(bladder_frames, GT_SIZE)
    clip = make_clip(root / "clips" / "bladder_c0000", frames, mask, "bladder_c0000")
    build_sfm([clip], root / "sfm", SIFT, ExecutorConfig())
    return root / "sfm"


@pytest.fixture(scope="session")
def sim_clip(tmp_path_factory) -> Path:
    """A simulated colon clip with exact depth and poses: 40 frames at 128 px (seed 1)."""
    from endomix.simulate.api import simulate
    from endomix.simulate.config import SimulateConfig

    out = tmp_path_factory.mktemp("sim") / "colon1"
    simulate(out, SimulateConfig(frames=40, size=128, seed=1, video=False), threads=1)
    return out


def _gt_methods(cfg: EvalConfig, trained_ckpt: Path) -> list:
    from matcher.eval.baselines import IdentityMatcher, SiftFlannMatcher

    mcfg = dataclasses.replace(cfg.match_config(), max_keypoints=500)
    trained, _ = load_model(trained_ckpt, device="cpu")
    rand, _ = load_model(preset="tiny", random_weights=True, device="cpu")
    # SIFT with a lower contrast threshold than the paper's 0.04, which finds ~6 matches a pair on
    # these 192 px bladder frames (too few for any pose): the reference must be a working matcher.
    sift = SiftFlannMatcher(cfg.input_size, contrast=0.01)
    return [EndoMatcherMethod(rand, mcfg, "random"), EndoMatcherMethod(trained, mcfg, "barely trained"), sift,
            IdentityMatcher(cfg.input_size)]


@pytest.mark.slow
def test_ground_truth_ranks_random_and_barely_trained_models_far_below_sift(bladder_sfm, sim_clip, trained_ckpt):
    """The paper's metrics rank a random EndoMatcher above SIFT (more RANSAC inliers); the ground truth
    does not. Real bladder pairs (SfM labels at 192 px, 20 of the 55 pairs, gaps 1-2 and 3-10 frames)
    and simulator pairs (exact depth, 128 px, gaps 1-4 and 12-24), 500 EndoMatcher keypoints.
    Measured (seed 0, 1 thread; random / barely trained / SIFT contrast 0.01 / identity):
    bladder P@3 26.6 / 35.7 / 84.4 / 8.3, correct@3 17.6 / 31.5 / 54.1 / 20.4, AUC@20 17.0 / 37.6 / 35.6 / 0.0
    (pose AUC not asked there, see below), N_inlier 140 / 155 / 70 / 460;
    simulator P@3 18.2 / 21.6 / 72.8 / 30.9, AUC@20 0.0 / 0.0 / 20.8 / 0.0,
    N_inlier 57 / 69 / 53 / 176 (docs/evaluation.md)."""
    results = {}
    for name, kw, buckets in (("bladder", {"datasets": [bladder_sfm]}, ((1, 2), (3, 10))),
                              ("sim", {"depth": [sim_clip]}, ((1, 4), (12, 24)))):
        cfg = EvalConfig(input_size=GT_SIZE if name == "bladder" else 128, device="cpu", warmup=False,
                         max_pairs=20, depth_pairs_per_bucket=4, gap_buckets=buckets, pck_max_points=100)
        rep = evaluate(_gt_methods(cfg, trained_ckpt), cfg, **kw)
        rows = {r["method"]: r for r in rep.rows}
        results[name] = rows
        print(name, {m: {k: round(r[k], 1) for k in ("N_inlier", "KR", "P@3", "correct@3", "AUC@20", "PCK@5")}
                     for m, r in rows.items()})
        sift = rows["SIFT+FLANN"]
        assert sift["P@3"] >= 60.0 and sift["AUC@20"] >= 3.0, sift
        for m in ("random", "barely trained"):
            assert rows[m]["P@3"] <= 0.6 * sift["P@3"], (name, m, rows[m])
            assert rows[m]["correct@3"] <= 0.7 * sift["correct@3"], (name, m, rows[m])
            # Pose AUC is judged where the poses are exact (simulator). The bladder's reference poses come
            # from an 11-frame SfM of a near-planar wall whose self-calibrated focal is implausible, so the
            # camera is re-mapped at the FOV prior's focal (docs/sfm.md, "Intrinsics"): against those
            # poses every method that returns roughly consistent matches scores alike (measured AUC@20:
            # random 17.0, barely trained 37.6, SIFT 35.6), so they cannot rank matchers and are not asked.
            if name == "sim":
                assert rows[m]["AUC@20"] <= 0.5 * sift["AUC@20"], (name, m, rows[m])
        assert rows["random"]["N_inlier"] > sift["N_inlier"]  # what the paper's metrics would have rewarded
        assert rows["identity"]["KR"] == pytest.approx(100.0)
        large = next(b for b in rep.buckets if b["method"] == "identity" and b["gap"] == f"{buckets[1][0]}-"
                     f"{buckets[1][1]}")
        assert large["AUC@20"] <= 1.0 and large["P@3"] <= 10.0, large  # nothing moved: wrong at large gaps
    assert results["bladder"]["SIFT+FLANN"]["unscored"] < 60.0  # the label field scores most SIFT matches
