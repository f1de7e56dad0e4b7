"""Intrinsics you can trust: the focal prior, range checks, re-mapping or flagging, known cameras, masks."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from endomix.config import override
from endomix.errors import InputError
from endomix.ingest.fov import read_mask
from endomix.labels.sfm.colmap import colmap_params, parse_camera
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.intrinsics import (
    FocalPrior,
    IntrinsicsLimits,
    check_intrinsics,
    focal_prior,
    parse_fov_range,
)


def _K(f: float, cx: float, cy: float, fy: float | None = None) -> np.ndarray:
    return np.array([[f, 0, cx], [0, fy or f, cy], [0, 0, 1.0]])


def test_focal_prior_from_field_of_view():
    mask = np.zeros((100, 200), bool)
    mask[:, 20:180] = True  # 160 px wide view
    p = focal_prior(mask, (60.0, 170.0))
    assert p.extent_px == 160
    assert abs(p.f_max - 80 / np.tan(np.radians(30))) < 1e-9  # the narrowest view: longest focal
    assert abs(p.f_min - 80 / np.tan(np.radians(85))) < 1e-9
    assert abs(p.fov_of(p.f_centre) - 115.0) < 1e-9
    assert focal_prior(np.zeros((10, 30), bool), (60, 170)).extent_px == 30  # empty mask: full width
    assert parse_fov_range("70:140") == (70.0, 140.0)
    for bad in ("70", "a:b", "140:70", "0:90", "60:180"):
        with pytest.raises(InputError, match="MIN"):
            parse_fov_range(bad)
    with pytest.raises(InputError, match="field-of-view"):
        override(SfmConfig(), {"intrinsics.fov_deg": (90.0, 80.0)}).validate()


def test_check_intrinsics_names_each_reason():
    prior = FocalPrior(160.0, (60.0, 170.0))  # f in 7.0 .. 138.6 px
    lim = IntrinsicsLimits()
    assert check_intrinsics(_K(54, 79.5, 79.5), "SIMPLE_RADIAL", np.array([-0.02]), 160, 160, prior, lim) == []
    # the sinus failure of issue 9: a focal 8x too large at a normal reprojection error
    (r,) = check_intrinsics(_K(432, 79.5, 79.5), "SIMPLE_RADIAL", np.array([0.0]), 160, 160, prior, lim)
    assert r.startswith("focal 432.0 px") and "7.0-138.6 px" in r
    (r,) = check_intrinsics(_K(54, 79.5, 79.5, fy=65), "PINHOLE", np.zeros(0), 160, 160, prior, lim)
    assert r.startswith("aspect")
    (r,) = check_intrinsics(_K(54, 120, 79.5), "PINHOLE", np.zeros(0), 160, 160, prior, lim)
    assert r.startswith("principal point")
    # k = 0.5 at the rim radius 80/54 = 1.48 moves it by 0.5 * 1.48^2 = 110% of its radius
    (r,) = check_intrinsics(_K(54, 79.5, 79.5), "SIMPLE_RADIAL", np.array([0.5]), 160, 160, prior, lim)
    assert r.startswith("distortion") and "110%" in r
    ok = check_intrinsics(_K(54, 79.5, 79.5), "OPENCV", np.array([0.01, 0.0, 0.0, 0.0]), 160, 160, prior, lim)
    assert ok == []


def test_known_camera_json_with_distortion_and_colmap_half_pixel(tmp_path):
    K = _K(100.0, 63.5, 47.5, fy=101.0)
    p = tmp_path / "camera.json"
    p.write_text(json.dumps({"model": "OPENCV", "K": K.tolist(), "dist": [-0.1, 0.01, 0.001, 0.0]}))
    cam = parse_camera(str(p), 128, 96)
    assert cam.fixed and cam.model == "OPENCV" and cam.dist.tolist() == [-0.1, 0.01, 0.001, 0.0]
    # COLMAP's parameter vector carries the principal point at +0.5 (its pixel-centre convention)
    assert colmap_params(cam.model, cam.K, cam.dist) == [100.0, 101.0, 64.0, 48.0, -0.1, 0.01, 0.001, 0.0]
    assert colmap_params("SIMPLE_RADIAL", _K(90, 10, 20), np.array([0.2])) == [90.0, 10.5, 20.5, 0.2]
    p.write_text(json.dumps({"model": "SIMPLE_RADIAL", "K": K.tolist(), "dist": [0.1]}))
    with pytest.raises(InputError, match="fx != fy"):
        parse_camera(str(p), 128, 96)
    p.write_text(json.dumps({"model": "OPENCV", "K": K.tolist(), "dist": [0.1]}))
    with pytest.raises(InputError, match="OPENCV"):
        parse_camera(str(p), 128, 96)
    p.write_text("{}")
    with pytest.raises(InputError, match="3x3"):
        parse_camera(str(p), 128, 96)


def test_read_mask_resizes_same_aspect_and_refuses_others(tmp_path):
    m = np.zeros((200, 300), np.uint8)
    m[50:150, 100:200] = 255
    cv2.imwrite(str(tmp_path / "mask.png"), m)
    small = read_mask(str(tmp_path / "mask.png"), 150, 100)
    assert small.shape == (100, 150) and small.sum() == 50 * 50
    with pytest.raises(InputError, match="aspect"):
        read_mask(str(tmp_path / "mask.png"), 100, 100)
    cv2.imwrite(str(tmp_path / "black.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(InputError, match="all black"):
        read_mask(str(tmp_path / "black.png"), 10, 10)
    with pytest.raises(InputError, match="cannot read"):
        read_mask(str(tmp_path / "none.png"), 10, 10)


def test_read_mask_without_resize_refuses_another_size(tmp_path):
    """The dataset readers' use (resize=False): a mask must have the frames' size exactly."""
    m = np.zeros((20, 30), np.uint8)
    m[5:15, 10:20] = 255
    cv2.imwrite(str(tmp_path / "fov_mask.png"), m)
    with pytest.raises(InputError, match=r"^FOV mask .*fov_mask.png is 30x20 but the frames are 15x10; pass a mask"):
        read_mask(tmp_path / "fov_mask.png", 15, 10, resize=False, what="FOV mask")
    same = read_mask(tmp_path / "fov_mask.png", 30, 20, resize=False)
    assert same.shape == (20, 30) and same.sum() == 100
    # no size given (``endomix match --mask0``): the mask as stored
    assert np.array_equal(read_mask(tmp_path / "fov_mask.png"), same)


@pytest.fixture(scope="module")
def sim_graph(sim24):
    """The shared 24-frame 160 px simulated clip (true f = 54 px, FOV 110 deg), SIFT-matched once."""
    from endomix.features.matchers import make_matcher, match_clip
    from endomix.labels.sfm.seed import seed_pairs

    sim, frames, mask = sim24
    cfg = override(SfmConfig(), {"matching.matcher": "sift", "labels.max_gap": 20})
    graph = match_clip(make_matcher(cfg.matching, "cpu"), frames, [mask] * len(frames),
                       seed_pairs(cfg, len(frames)), cfg.matching.cell_px, cfg.mask_erode_px)
    return sim, frames, mask, graph, cfg


def test_out_of_range_focal_is_remapped_fixed_or_flagged(sim_graph):
    from endomix.labels.sfm.colmap import reconstruct
    from endomix.labels.sfm.intrinsics import trust_intrinsics

    sim, frames, mask, graph, cfg = sim_graph
    f_true = float(np.loadtxt(sim / "K.txt")[0, 0])
    cam = parse_camera("SIMPLE_RADIAL", 160, 160)
    model = reconstruct(graph, np.arange(len(frames)), 160, 160, cam, cfg.mapping, seed=0)
    icfg, mcfg = cfg.intrinsics, cfg.mapping
    # SIMPLE_RADIAL trades focal against distortion on this pinhole camera: f 32% too long, k 0.42
    assert model.K[0, 0] / f_true - 1 > 0.2 and model.dist[0] > 0.3, (model.K[0, 0], model.dist)
    # the default prior sees the rim pushed outwards (pincushion) and re-maps with SIMPLE_PINHOLE
    fixed, info = trust_intrinsics(model, graph, cam, focal_prior(mask, icfg.fov_deg), icfg, mcfg, 0, 12, None)
    assert info["status"] == "remapped_pinhole" and not info["suspect"], info
    assert info["reasons"][0].startswith("distortion") and "outwards" in info["reasons"][0]
    # 56.6 px against 54.3 (4%), where SIMPLE_RADIAL was 32% off
    assert abs(fixed.K[0, 0] / f_true - 1) < 0.05 and fixed.camera_model == "SIMPLE_PINHOLE", fixed.K
    assert info["self_calibrated"]["K"][0][0] == model.K[0, 0] and info["focal"] == fixed.K[0, 0]
    # a prior of 100-105 deg (f 61.4-67.1 px) rejects f ~ 72 and the PINHOLE f ~ 53 too:
    # re-mapped with f fixed at 102.5 deg
    prior = focal_prior(mask, (100.0, 105.0))
    fixed, info = trust_intrinsics(model, graph, cam, prior, icfg, mcfg, 0, 12, None)
    assert info["status"] == "fixed_at_prior" and not info["suspect"], info
    assert info["reasons"][0].startswith("focal") and info["reasons"][-1].startswith("remapped_pinhole: focal")
    assert abs(fixed.K[0, 0] - prior.f_centre) < 1e-9 and fixed.camera_model == "PINHOLE"
    assert abs(fixed.K[0, 2] - 79.5) < 1e-9  # the image centre in our convention, not COLMAP's 80
    assert len(fixed.frame_ids) >= 12
    # "flag" keeps the self-calibrated model and says why it is not trusted
    kept, info = trust_intrinsics(model, graph, cam, prior, override(icfg, {"policy": "flag"}), mcfg, 0, 12, None)
    assert kept is model and info["status"] == "suspect" and info["suspect"]
    # known intrinsics are not second-guessed
    given = parse_camera(str(sim / "K.txt"), 160, 160)
    _, info = trust_intrinsics(model, graph, given, prior, icfg, mcfg, 0, 12, None)
    assert info["status"] == "given"


def test_build_records_suspect_cameras_in_the_manifest_and_honours_mask(sim_graph, tmp_path):
    from test_build_sfm import make_clip

    from endomix.labels.sfm.build import build_sfm

    sim, frames, mask, graph, cfg = sim_graph
    clip = make_clip(tmp_path / "clips" / "sim_c0000", frames, np.ones_like(mask), "sim_c0000")
    cv2.imwrite(str(tmp_path / "mask.png"), mask.astype(np.uint8) * 255)
    cfg = override(cfg, {"intrinsics.fov_deg": (100.0, 105.0), "intrinsics.policy": "flag",
                         "mask": str(tmp_path / "mask.png")})
    man = build_sfm([clip], tmp_path / "ds", cfg)
    assert man["suspect_clips"] == ["sim_c0000"]
    cam = man["intrinsics"]["sim_c0000"]
    assert cam["status"] == "suspect" and cam["reasons"][0].startswith("focal")
    on_disk = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert on_disk["suspect_clips"] == ["sim_c0000"]
    # the given mask, not the clip's all-true fov_mask.png, is what the labels respect and store
    import h5py

    with h5py.File(tmp_path / "ds" / "shard-00000.h5") as f:
        g = f["clips"]["sim_c0000"]
        np.testing.assert_array_equal(g["fov_masks"][0].astype(bool), mask)
        prov = json.loads(g.attrs["provenance"])
        g_frame_ids, g_K = g["frame_ids"][()], g["K"][0]
    assert prov["camera"]["mask"] == str(tmp_path / "mask.png")
    # the exported COLMAP model reads back as the labelled one (re-labelling without re-mapping)
    from endomix.labels.sfm.colmap import load_model

    m = load_model(tmp_path / "ds" / "colmap" / "sim_c0000", 160, 160)
    np.testing.assert_array_equal(m.frame_ids, g_frame_ids)
    np.testing.assert_allclose(m.K, g_K, atol=1e-9)
    with pytest.raises(InputError, match="no COLMAP model"):
        load_model(tmp_path, 160, 160)


def test_cli_fov_deg_and_mask_errors_are_one_line(tmp_path):
    from typer.testing import CliRunner

    from endomix.cli import app

    r = CliRunner().invoke(app, ["build-sfm", str(tmp_path), "--out", str(tmp_path / "o"), "--fov-deg", "120"])
    assert r.exit_code == 2 and "--fov-deg must be MIN:MAX" in r.output and len(r.output.strip().splitlines()) == 1
