"""One camera per source video: candidates, ranking, the median camera, and a build where three clips of
one simulated video end with the same intrinsics, recorded in the manifest and the provenance."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest

from endomix.config import override
from endomix.errors import InputError
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.shared_camera import candidates, combine, eligible, group_by_video, rank_key


def _result(clip, ratio, err, pts, f, status="self_calibrated", dist=(0.01,)):
    K = [[f, 0, 79.5], [0, f, 79.5], [0, 0, 1]]
    return {"clip": clip, "status": status, "registered_ratio": ratio, "mean_reprojection_error": err,
            "points3D": pts, "K": K, "dist": list(dist)}


def test_candidates_ranking_and_median_camera():
    ids = tuple(f"v_c{i:04d}" for i in range(10))
    assert candidates(ids, 0) == list(ids) and candidates(ids[:3], 8) == list(ids[:3])
    assert candidates(ids, 4) == ["v_c0000", "v_c0003", "v_c0006", "v_c0009"]  # spread, ends included
    rs = [_result("a", 0.9, 0.2, 900, 60.0), _result("b", 1.0, 0.4, 500, 50.0),
          _result("c", 1.0, 0.3, 400, 58.0), _result("d", 1.0, 0.3, 800, 52.0)]
    # registered share first, then reprojection error, then more points
    assert [r["clip"] for r in sorted(rs, key=rank_key)] == ["d", "c", "b", "a"]
    cam = combine(sorted(rs, key=rank_key)[:3], "SIMPLE_RADIAL")
    assert cam.fixed and cam.model == "SIMPLE_RADIAL" and cam.K[0, 0] == 52.0 == cam.K[1, 1]  # median of 52, 58, 50
    # a remapped SIMPLE_PINHOLE clip counts with zero distortion; two clips: the mean of both
    cam = combine([_result("a", 1, 0.2, 1, 50.0), _result("b", 1, 0.2, 1, 54.0, "remapped_pinhole", ())],
                  "SIMPLE_RADIAL")
    assert cam.K[0, 0] == 52.0 and cam.dist.tolist() == [0.005]
    assert not eligible(_result("x", 1, 0.2, 1, 50.0, "fixed_at_prior"), "SIMPLE_RADIAL")
    assert not eligible(_result("x", 1, 0.2, 1, 50.0, "suspect"), "SIMPLE_RADIAL")
    assert not eligible({"clip": "x", "status": "failed", "registered_ratio": 0.0}, "SIMPLE_RADIAL")

    class C:  # what group_by_video reads of a Clip
        def __init__(self, cid, src, size):
            self.clip_id, self.source, self.size = cid, src, size

    g = group_by_video([C("a0", "a.mp4", (160, 160)), C("b0", "b.mp4", (160, 160)), C("a1", "a.mp4", (160, 160)),
                        C("a2", "a.mp4", (96, 96))])
    assert [(x.video, x.size, x.clip_ids) for x in g] == [
        ("a.mp4", (160, 160), ("a0", "a1")), ("b.mp4", (160, 160), ("b0",)), ("a.mp4", (96, 96), ("a2",))]
    with pytest.raises(InputError, match="intrinsics.shared_camera.clips"):
        override(SfmConfig(), {"intrinsics.shared_camera.clips": 0}).validate()


@pytest.fixture(scope="module")
def three_clips(sim24, tmp_path_factory):
    """Three 12-frame clips of the 24-frame simulated video (true f = 54.3 px), overlapping by half."""
    from test_build_sfm import make_clip

    sim, frames, mask = sim24
    root = tmp_path_factory.mktemp("shared") / "clips"
    return [make_clip(root / f"sim_c{j:04d}", frames[6 * j:6 * j + 12], mask, f"sim_c{j:04d}", source="sim.mp4")
            for j in range(3)], sim


@pytest.fixture(scope="module")
def shared_build(three_clips, tmp_path_factory):
    from endomix.labels.sfm.build import build_sfm

    clips, _ = three_clips
    out = tmp_path_factory.mktemp("shared_ds") / "ds"
    cfg = override(SfmConfig(seed=0), {"matching.matcher": "sift", "labels.max_gap": 10})
    return out, build_sfm(clips, out, cfg, keep_cache=True), cfg


def test_clips_of_one_video_end_with_one_camera(shared_build, three_clips):
    out, man, cfg = shared_build
    _, sim = three_clips
    f_true = float(np.loadtxt(sim / "K.txt")[0, 0])
    (sc,) = man["shared_cameras"]
    assert sc["video"] == "sim.mp4" and sc["clips"] == ["sim_c0000", "sim_c0001", "sim_c0002"]
    assert len(sc["candidates"]) == 3 and 1 <= len(sc["calibration_clips"]) <= 3
    own = {r["clip"]: r for r in sc["candidates"]}
    best = [own[c] for c in sc["calibration_clips"]]
    assert [r["clip"] for r in sorted(best, key=rank_key)] == sc["calibration_clips"]
    # the shared camera is the median of the calibration clips' own cameras
    np.testing.assert_allclose(sc["camera"]["K"], np.median([r["K"] for r in best], axis=0), atol=1e-12)
    assert abs(sc["camera"]["K"][0][0] / f_true - 1) < 0.15, (sc["camera"], f_true)
    K = np.asarray(sc["camera"]["K"])
    assert man["totals"]["clips"] == 3
    for s in man["shards"]:
        with h5py.File(out / s["file"]) as f:
            for cid in f["clips"]:
                g = f["clips"][cid]
                # every clip, the calibration clips too, is labelled with the one camera, held fixed
                np.testing.assert_allclose(g["K"][0], K, atol=1e-9)
                np.testing.assert_allclose(g["distortion"][0], sc["camera"]["dist"], atol=1e-12)
                prov = json.loads(g.attrs["provenance"])["camera"]
                assert prov["source"] == "shared" and prov["fixed"] and prov["video"] == "sim.mp4"
                assert prov["calibration_clips"] == sc["calibration_clips"]
                q = json.loads(g.attrs["quality"])["intrinsics"]
                assert q["status"] == "shared" and q["camera_source"] == "shared"
    for cam in man["intrinsics"].values():
        assert cam["camera_source"] == "shared" and cam["video"] == "sim.mp4"
        assert cam["focal"] == pytest.approx(K[0, 0])
    # the exported COLMAP camera carries COLMAP's +0.5 pixel-centre shift exactly once
    import pycolmap

    for cid in sc["clips"]:
        (cam,) = pycolmap.Reconstruction(str(out / "colmap" / cid)).cameras.values()
        assert cam.principal_point_x == pytest.approx(K[0, 2] + 0.5, abs=1e-9)
        assert cam.principal_point_y == pytest.approx(K[1, 2] + 0.5, abs=1e-9)
        assert cam.focal_length_x == pytest.approx(K[0, 0], abs=1e-9)
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["shared_cameras"][0]["camera"] == sc["camera"]
    assert sorted(p.name for p in (out / "camera").glob("*.json")) == [f"sim_c000{j}.json" for j in range(3)]


def test_resumed_build_reuses_the_calibration_and_refuses_another_camera(shared_build, three_clips, tmp_path,
                                                                        caplog):
    from endomix.labels.sfm.build import build_sfm

    out, man, cfg = shared_build
    clips, _ = three_clips
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "shard-00002.h5").unlink()
    (copy / "manifest.json").unlink()
    with caplog.at_level("INFO", logger="endomix"):
        man2 = build_sfm(clips, copy, cfg, keep_cache=True)
    assert sum("calibration reused" in r.message for r in caplog.records) == 3
    assert [s["sha256"] for s in man2["shards"]] == [s["sha256"] for s in man["shards"]]
    # a calibration that now comes out different gives another shared camera: the half-built
    # dataset is refused, never finished with a second camera
    (copy / "shard-00002.h5").unlink()
    for p in (copy / "camera").glob("*.json"):
        d = json.loads(p.read_text())
        if d["result"]["status"] == "self_calibrated" or d["result"]["status"] == "remapped_pinhole":
            d["result"]["K"][0][0] *= 1.1
        p.write_text(json.dumps(d))
    with pytest.raises(InputError, match="different inputs or settings"):
        build_sfm(clips, copy, cfg, keep_cache=True)


def test_cli_per_clip_camera_keeps_a_camera_per_clip(bladder_frames, tmp_path):
    from test_build_sfm import _bladder, make_clip
    from typer.testing import CliRunner

    from endomix.cli import app

    frames, mask = _bladder(bladder_frames, 192)
    clips = [make_clip(tmp_path / "clips" / f"bladder_c000{j}", frames[5 * j:5 * j + 6], mask, f"bladder_c000{j}",
                       source="bladder") for j in range(2)]
    r = CliRunner().invoke(app, ["build-sfm", *map(str, clips), "--out", str(tmp_path / "d"), "--matcher", "sift",
                                 "--max-gap", "5", "--per-clip-camera", "--json", "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["shared_cameras"] == []
    man = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert man["config"]["intrinsics"]["shared_camera"]["enabled"] is False and man["shared_cameras"] == []
    assert {c["camera_source"] for c in man["intrinsics"].values()} == {"per_clip"}
    assert not (tmp_path / "d" / "camera").exists()  # nothing calibrated for sharing
