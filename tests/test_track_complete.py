"""Track completion (complete.py; docs/sfm.md "Track completion"): on the simulator, the observations it
adds mark the right surface point, and the labels grow at long gaps at no cost in accuracy."""

from __future__ import annotations

import numpy as np
import pytest

from endomix.config import override
from endomix.errors import InputError
from endomix.labels.sfm.config import SfmConfig


def test_complete_settings_are_validated():
    with pytest.raises(InputError, match="complete.window"):
        override(SfmConfig(), {"complete.window": 0}).validate()
    with pytest.raises(InputError, match="complete.min_ncc"):
        override(SfmConfig(), {"complete.min_ncc": 1.5}).validate()
    with pytest.raises(InputError, match="complete.frame_step must be in"):
        override(SfmConfig(), {"complete.frame_step": 11}).validate()
    with pytest.raises(InputError, match="complete.frame_step must be in"):
        override(SfmConfig(), {"complete.frame_step": 0}).validate()
    SfmConfig(complete_tracks=False).validate()


def _gt_target_errors(sim, model, frame_pairs: np.ndarray, xy_t: np.ndarray) -> np.ndarray:
    """|xy_t - ground-truth transfer of the track's reference observation|, for (point, frame) rows."""
    from endomix.geometry import backproject, bilinear_sample, project, relative_pose, transform
    from endomix.labels.sfm.refine import reference_observations

    K = np.loadtxt(sim / "K.txt")
    depth = np.load(sim / "depth.npy")
    T = np.load(sim / "cam_from_world.npy")
    ref = reference_observations(model)
    out = np.full(len(frame_pairs), np.nan)
    for k, (p, f) in enumerate(frame_pairs):
        r = ref[p]
        fr, x = int(model.track_frames[r]), model.track_xy[r:r + 1].astype(np.float64)
        z = bilinear_sample(depth[fr], x)
        if np.isfinite(z).all() and z[0] > 0:
            t, _ = project(transform(relative_pose(T[fr], T[int(f)]), backproject(x, z, K)), K)
            out[k] = np.hypot(*(t[0] - xy_t[k]))
    return out


def test_completion_adds_true_observations_and_long_gap_labels(sim24):
    """24-frame 160 px simulated colon, mapped and refined: completion adds observations that agree
    with the ground truth, the same ones in 1 and 2 threads, and with the stricter label checks it
    allows, the labels at gaps >= 10 are as many and more accurate."""
    from endomix.features.matchers import make_matcher, match_clip
    from endomix.geometry import erode_mask
    from endomix.labels.sfm.colmap import parse_camera, reconstruct
    from endomix.labels.sfm.complete import CompleteSettings, complete_model, complete_tracks
    from endomix.labels.sfm.refine import RefineSettings, refine_model, scaled_patch
    from endomix.labels.sfm.seed import seed_pairs
    from tests.test_sfm_speed import _label_errors

    sim, frames, mask = sim24
    cfg = override(SfmConfig(), {"matching.matcher": "sift", "labels.max_gap": 20, "pairs.long_gap_step": 3,
                                 "mapping.init_focal_factor": 0.35})
    graph = match_clip(make_matcher(cfg.matching, "cpu"), frames, [mask] * len(frames), seed_pairs(cfg, len(frames)),
                       cfg.matching.cell_px, cfg.mask_erode_px)
    model = reconstruct(graph, np.arange(len(frames)), 160, 160, parse_camera("SIMPLE_RADIAL", 160, 160),
                        cfg.mapping, 0)
    eroded = erode_mask(mask, cfg.mask_erode_px)
    refined, _ = refine_model(model, frames, eroded, cfg.refine, False)
    by_frame = {int(f): frames[int(f)] for f in refined.frame_ids}
    c = cfg.complete
    runs = [complete_tracks(refined, by_frame, eroded, cfg.labels, CompleteSettings(
        window=c.window, frame_step=1, align=RefineSettings(patch_px=scaled_patch(cfg.refine.patch_px, 160),
                                              max_shift_px=c.max_shift_px, min_ncc=c.min_ncc, eps=cfg.refine.ecc_eps,
                                              threads=t)))
            for t in (1, 2)]
    one, two = runs
    assert np.array_equal(one.model.track_xy, two.model.track_xy)
    assert np.array_equal(one.model.track_frames, two.model.track_frames)
    # every other frame (the default frame_step): exactly the observations of every frame that fall
    # on even frames, at the same positions, since each alignment depends on its candidate alone
    half = complete_tracks(refined, by_frame, eroded, cfg.labels, CompleteSettings(
        window=c.window, frame_step=2, align=RefineSettings(patch_px=scaled_patch(cfg.refine.patch_px, 160),
                                                            max_shift_px=c.max_shift_px, min_ncc=c.min_ncc,
                                                            eps=cfg.refine.ecc_eps)))
    rows = lambda mm: {(int(p), int(f)): tuple(xy) for p, f, xy in  # noqa: E731
                       zip(mm.track_point, mm.track_frames, mm.track_xy, strict=True)}
    orig, full, even = rows(refined), rows(one.model), rows(half.model)
    added_full = {k: v for k, v in full.items() if k not in orig}
    added_even = {k: v for k, v in even.items() if k not in orig}
    assert added_even == {k: v for k, v in added_full.items() if k[1] % 2 == 0}
    assert 0.3 * len(added_full) < len(added_even) < 0.7 * len(added_full), (len(added_even), len(added_full))
    st = one.stats
    assert st["added"] > 0.2 * st["observations_before"], st
    assert st["observations_after"] == st["observations_before"] + st["added"]
    # tracks stay sorted by frame and keep every original observation
    m = one.model
    assert np.all(np.diff(m.track_offsets) >= np.diff(refined.track_offsets))
    tp = m.track_point
    assert np.all((np.diff(m.track_frames) >= 0) | (np.diff(tp) != 0))
    dup = lambda mm: int(np.sum((np.diff(mm.track_frames) == 0) & (np.diff(mm.track_point) == 0)))  # noqa: E731
    assert dup(m) == dup(refined), (dup(m), dup(refined))  # nothing added where the point was observed
    # the added observations: where the original ones were not, against the ground truth
    new = np.ones(len(m.track_frames), bool)
    key = tp.astype(np.int64) * 1000 + m.track_frames
    new[np.isin(key, refined.track_point.astype(np.int64) * 1000 + refined.track_frames)] = False
    e_new = _gt_target_errors(sim, refined, np.stack([tp[new], m.track_frames[new]], 1), m.track_xy[new])
    e_new = e_new[np.isfinite(e_new)]
    assert len(e_new) > 500, len(e_new)
    # measured: median 0.32 px, 98.5% within 3 px
    assert np.median(e_new) < 0.5 and np.mean(e_new <= 3) > 0.97, (np.median(e_new), np.mean(e_new <= 3))
    completed, stats = complete_model(refined, frames, eroded, cfg.complete, cfg.refine, cfg.labels, False)
    assert stats["observations_kept"] > stats["observations_before"], stats
    assert len(completed.frame_ids) == len(refined.frame_ids)
    # before: refinement alone with the label checks it had (sfm_fast.toml); after: the defaults
    before = override(cfg, {"labels.affine_check_px": 1.5, "labels.occlusion.min_count": 2})
    e0, _ = _label_errors(sim, refined, mask, before)
    e1, _ = _label_errors(sim, completed, mask, cfg)
    long0, long1 = _long_gap_labels(refined, eroded, before), _long_gap_labels(completed, eroded, cfg)
    # measured on this 24-frame 160 px clip: labels at gaps >= 10 18320 -> 18882, within 3 px
    # 99.22% -> 99.46% (the 150-frame 384 px clips of docs/sfm.md gain 1.6x at gaps 11-20)
    assert long1 > 0.97 * long0, (long0, long1)
    assert np.mean(e1 <= 3) > np.mean(e0 <= 3) + 0.001, (np.mean(e0 <= 3), np.mean(e1 <= 3))


def _long_gap_labels(model, eroded, cfg, min_gap: int = 10) -> int:
    from endomix.labels.sfm.labels import label_model

    lab = label_model(model, eroded, cfg.labels, seed=0)
    gaps = model.frame_ids[lab.pairs[:, 1]] - model.frame_ids[lab.pairs[:, 0]]
    return int(sum(len(c) for c, g in zip(lab.correspondences, gaps, strict=True) if g >= min_gap))
