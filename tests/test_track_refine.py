"""Track refinement (refine.py; docs/sfm.md "Long gaps"): patch alignment recovers known warps, and on
the simulator the refined tracks mark the same surface point and give more accurate labels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from endomix.config import override
from endomix.errors import InputError
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.refine import RefineSettings, align_patch


def _texture(seed: int, size: int = 96) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (size, size)).astype(np.float32), (0, 0), 2.0)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


def test_align_patch_recovers_a_known_affine_warp_and_lighting_change():
    img = _texture(0)
    # the second view: zoomed by 1.3, rotated 10 deg, sheared, darker with an offset (the light moves)
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    A = 1.3 * np.array([[c, -s], [s, c]]) @ np.array([[1.0, 0.1], [0.0, 1.0]])
    x_ref = np.array([47.3, 45.8])
    x_true = np.array([50.6, 44.1])
    M = np.concatenate([A, (x_true - A @ x_ref)[:, None]], axis=1)  # ref -> other
    # warpAffine samples dst(x) = src(M^-1 x) when given the forward map M
    other = 0.6 * cv2.warpAffine(img, M, img.shape[::-1], flags=cv2.INTER_CUBIC) + 20.0
    s_ = RefineSettings()
    tpl = cv2.getRectSubPix(img, (s_.patch_px, s_.patch_px), (float(x_ref[0]), float(x_ref[1])))
    # started 1.2 px off, from a rough guess of the linear map
    got = align_patch(tpl, other.astype(np.float32), A * 0.95, x_true + [0.9, -0.8], s_)
    assert got is not None
    xy, cc = got
    assert cc > 0.99, cc
    assert np.hypot(*(xy - x_true)) < 0.05, xy - x_true
    # a patch of another place does not align well
    tpl2 = cv2.getRectSubPix(_texture(1), (s_.patch_px, s_.patch_px), (47.0, 47.0))
    bad = align_patch(tpl2, other.astype(np.float32), A, x_true, s_)
    assert bad is None or bad[1] < 0.8 or np.hypot(*(bad[0] - x_true)) > 1.0


def test_refine_settings_are_validated():
    with pytest.raises(InputError, match="refine.patch_px"):
        override(SfmConfig(), {"refine.patch_px": 16}).validate()
    with pytest.raises(InputError, match="refine.min_ncc"):
        override(SfmConfig(), {"refine.min_ncc": 2.0}).validate()
    for eps in (0.0, 1.0):
        with pytest.raises(InputError, match=r"^refine.ecc_eps must be in \(0, 1\)"):
            override(SfmConfig(), {"refine.ecc_eps": eps}).validate()
    SfmConfig(refine_tracks=True).validate()
    assert SfmConfig().refine.patch_px % 2 == 1
    from endomix.labels.sfm.refine import scaled_patch

    assert scaled_patch(17, 384) == 17 and scaled_patch(17, 160) == 11 and scaled_patch(17, 768) == 35


def _transfer_errors(sim, model, xy, gap: int) -> np.ndarray:
    """|observation in f + gap - ground-truth transfer of the track's observation in f|, px."""
    from endomix.geometry import backproject, bilinear_sample, project, relative_pose, transform

    K = np.loadtxt(sim / "K.txt")
    depth = np.load(sim / "depth.npy")
    T = np.load(sim / "cam_from_world.npy")
    o = model.track_offsets
    out = []
    for p in range(len(model.points3D)):
        fr = model.track_frames[o[p]:o[p + 1]]
        pts = xy[o[p]:o[p + 1]].astype(np.float64)
        for i in range(len(fr)):
            j = np.flatnonzero(fr == fr[i] + gap)
            if len(j) == 0:
                continue
            z = bilinear_sample(depth[fr[i]], pts[i:i + 1])
            if not np.isfinite(z).all() or z[0] <= 0:
                continue
            t, _ = project(transform(relative_pose(T[fr[i]], T[fr[j[0]]]), backproject(pts[i:i + 1], z, K)), K)
            out.append(float(np.hypot(*(t[0] - pts[j[0]]))))
    return np.asarray(out)


def test_refined_tracks_mark_one_surface_point_and_labels_improve(sim24, tmp_path):
    """24-frame 160 px simulated colon: after refinement the observations of a track agree with the
    ground truth's transfer far better, and the labels' error against the ground truth drops."""
    from endomix.features.matchers import make_matcher, match_clip
    from endomix.geometry import erode_mask
    from endomix.labels.sfm.colmap import load_model, parse_camera, reconstruct
    from endomix.labels.sfm.refine import refine_model
    from endomix.labels.sfm.seed import seed_pairs
    from tests.test_sfm_speed import _label_errors

    sim, frames, mask = sim24
    # the default patch (17 px at 384 px) is 11 px on this 160 px clip (scaled_patch)
    cfg = override(SfmConfig(refine_tracks=True), {"matching.matcher": "sift", "labels.max_gap": 20,
                                                   "pairs.long_gap_step": 3, "mapping.init_focal_factor": 0.35})
    graph = match_clip(make_matcher(cfg.matching, "cpu"), frames, [mask] * len(frames), seed_pairs(cfg, len(frames)),
                       cfg.matching.cell_px, cfg.mask_erode_px)
    model = reconstruct(graph, np.arange(len(frames)), 160, 160, parse_camera("SIMPLE_RADIAL", 160, 160),
                        cfg.mapping, 0)
    refined, stats = refine_model(model, frames, erode_mask(mask, cfg.mask_erode_px), cfg.refine, False, tmp_path)
    # alignments run in labels.threads (2) threads: one thread gives the same observations
    from endomix.labels.sfm.refine import RefineSettings, refine_tracks, scaled_patch

    one = refine_tracks(model, {int(f): frames[int(f)] for f in model.frame_ids}, erode_mask(mask, cfg.mask_erode_px),
                        RefineSettings(patch_px=scaled_patch(cfg.refine.patch_px, 160), eps=cfg.refine.ecc_eps,
                                       threads=1))
    two = refine_tracks(model, {int(f): frames[int(f)] for f in model.frame_ids}, erode_mask(mask, cfg.mask_erode_px),
                        RefineSettings(patch_px=scaled_patch(cfg.refine.patch_px, 160), eps=cfg.refine.ecc_eps,
                                       threads=2))
    assert np.array_equal(one.xy, two.xy) and np.array_equal(one.aligned, two.aligned)
    assert one.stats["refined"] == stats["refined"]
    # the export is the adjusted model (what re-labelling from DATASET/colmap/<clip> reads)
    back = load_model(tmp_path, 160, 160)
    np.testing.assert_allclose(back.points3D, refined.points3D)
    np.testing.assert_allclose(back.track_xy, refined.track_xy, atol=1e-4)
    assert stats["refined"] > 0.7 * (stats["observations"] - stats["references"]), stats
    assert len(refined.frame_ids) == len(model.frame_ids)
    assert refined.mean_reprojection_error < 0.8 * model.mean_reprojection_error, stats
    before = _transfer_errors(sim, model, model.track_xy, 3)
    after = _transfer_errors(sim, refined, refined.track_xy, 3)
    assert len(before) > 1000 and len(after) > 0.8 * len(before), (len(before), len(after))
    # measured: 0.242 -> 0.164 px (gap 3), labels 0.280 -> 0.179 px at the same share within 3 px
    assert np.median(after) < 0.75 * np.median(before), (np.median(before), np.median(after))
    e0, _ = _label_errors(sim, model, mask, cfg)
    e1, n1 = _label_errors(sim, refined, mask, cfg)
    assert n1 >= 240, n1  # 249 with the batched aligner
    assert np.median(e1) < 0.75 * np.median(e0), (np.median(e0), np.median(e1))
    assert np.mean(e1 <= 3) > np.mean(e0 <= 3) - 0.002, (np.mean(e0 <= 3), np.mean(e1 <= 3))
    assert np.sum(e1 <= 3) > np.sum(e0 <= 3), (np.sum(e0 <= 3), np.sum(e1 <= 3))


def test_refinement_and_completion_align_with_the_configured_stopping_rule(monkeypatch):
    """refine.ecc_eps reaches both stages' aligners (OpenCV's 1e-4 is only the settings' default)."""
    from types import SimpleNamespace

    from endomix.labels.sfm import complete, refine

    seen = {}

    def stop(name):
        def f(*args):
            seen[name] = args[-1]
            raise RuntimeError("stop here")
        return f

    monkeypatch.setattr(refine, "refine_tracks", stop("refine"))
    monkeypatch.setattr(complete, "complete_tracks", stop("complete"))
    model = SimpleNamespace(width=384, height=384, frame_ids=np.array([0]))
    cfg = override(SfmConfig(), {"refine.ecc_eps": 2e-3})
    with pytest.raises(RuntimeError, match="stop here"):
        refine.refine_model(model, [np.zeros((384, 384, 3), np.uint8)], np.ones((384, 384), np.uint8), cfg.refine,
                            False)
    with pytest.raises(RuntimeError, match="stop here"):
        complete.complete_model(model, [np.zeros((384, 384, 3), np.uint8)], np.ones((384, 384), np.uint8),
                                cfg.complete, cfg.refine, cfg.labels, False)
    assert seen["refine"].eps == 2e-3 and seen["complete"].align.eps == 2e-3
    assert SfmConfig().refine.ecc_eps == 1e-3 and refine.align_settings(seen["refine"]).eps == 2e-3
