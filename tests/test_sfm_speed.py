"""The fast build-sfm paths (docs/sfm.md, "Speed"): keyframe pair graph, batched SIFT matching,
global mapping and tuned BA, each checked against the original path or the simulator's truth."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from endomix.config import override
from endomix.errors import InputError
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.pairs import sfm_pairs
from endomix.labels.sfm.seed import seed_pairs


def test_keyframe_pair_graph_keeps_the_window_and_thins_long_gaps():
    dense = sfm_pairs(40, 3, (5, 10, 15, 20), 20)
    assert np.array_equal(sfm_pairs(40, 3, (5, 10, 15, 20), 20, long_step=1), dense)
    sparse = sfm_pairs(40, 3, (5, 10, 15, 20), 20, long_step=4)
    gap = sparse[:, 1] - sparse[:, 0]
    # every short pair is there, long ones start only at keyframes
    assert {tuple(p) for p in dense[dense[:, 1] - dense[:, 0] <= 3]} <= {tuple(p) for p in sparse}
    assert set(sparse[gap > 3, 0] % 4) == {0}
    assert set(gap[gap > 3]) == {5, 10, 15, 20}
    assert len(sparse) == 3 * 40 - 6 + sum(len(range(0, 40 - g, 4)) for g in (5, 10, 15, 20))
    assert np.all(np.diff(sparse[:, 0] * 100 + sparse[:, 1]) > 0)  # sorted, unique
    with pytest.raises(InputError, match="pairs.long_gap_step"):
        override(SfmConfig(), {"pairs.long_gap_step": 0}).validate()


def test_batched_sift_matching_equals_opencv_bfmatcher(bladder_frames):
    """Same matches and scores as the two BFMatcher passes, on real cystoscopy frames."""
    from endomix.features.sift import SiftMatcher

    imgs = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in bladder_frames[:3]]
    mask = np.ones(imgs[0].shape[:2], bool)
    sm = SiftMatcher(max_keypoints=1500)
    feats = [sm.detect(im, mask) for im in imgs]
    # the exactness argument: OpenCV SIFT descriptors are integers 0..255
    assert all(np.array_equal(d, np.round(d)) and d.max() <= 255 for _, d in feats)
    for a, b in ((0, 1), (0, 2), (1, 2)):
        m0, s0 = sm.match_descriptors(feats[a][1], feats[b][1])
        m1, s1 = sm.match_descriptors_batched(feats[a][1], feats[b][1])
        assert len(m0) > 100
        np.testing.assert_array_equal(m0, m1)
        np.testing.assert_allclose(s0, s1, atol=1e-6)
    none = np.zeros((1, 128), np.float32)
    assert len(sm.match_descriptors_batched(none, feats[0][1])[0]) == 0
    # the whole keypoint graph, threaded, equals the original per-pair path
    pairs = np.array([[0, 1], [0, 2], [1, 2]], np.int32)
    g0 = SiftMatcher(max_keypoints=1500, matching="opencv").keypoint_graph(imgs, [mask] * 3, pairs)
    g1 = SiftMatcher(max_keypoints=1500, threads=2).keypoint_graph(imgs, [mask] * 3, pairs)
    for k0, k1 in zip(g0.keypoints, g1.keypoints, strict=True):
        np.testing.assert_array_equal(k0, k1)
    for m0, m1 in zip(g0.matches, g1.matches, strict=True):
        np.testing.assert_array_equal(m0, m1)


def test_batched_sift_matching_breaks_ties_like_bfmatcher():
    """Repeated source descriptors tie for their target: the mutual check keeps the first, as OpenCV."""
    from endomix.features.sift import SiftMatcher

    rng = np.random.default_rng(0)
    sm = SiftMatcher()
    d1 = rng.integers(0, 256, (300, 128)).astype(np.float32)
    d0 = np.clip(d1[rng.permutation(300)[:200]] + rng.integers(-3, 4, (200, 128)), 0, 255)
    d0 = np.concatenate([d0, d0[:40]])[rng.permutation(240)].astype(np.float32)
    m0, s0 = sm.match_descriptors(d0, d1)
    m1, s1 = sm.match_descriptors_batched(d0, d1)
    assert len(m0) == 200  # every target once, each duplicate pair resolved to one source
    np.testing.assert_array_equal(m0, m1)
    np.testing.assert_allclose(s0, s1, atol=1e-6)


@pytest.fixture(scope="module")
def sim_graph(sim24):
    """The shared 24-frame 160 px simulated clip, its keyframe pair graph matched with batched SIFT."""
    from endomix.features.matchers import make_matcher, match_clip

    sim, frames, mask = sim24
    cfg = override(SfmConfig(), {"matching.matcher": "sift", "labels.max_gap": 20, "pairs.long_gap_step": 3,
                                 "mapping.init_focal_factor": 0.35})
    graph = match_clip(make_matcher(cfg.matching, "cpu"), frames, [mask] * len(frames), seed_pairs(cfg, len(frames)),
                       cfg.matching.cell_px, cfg.mask_erode_px)
    return sim, frames, mask, cfg, graph


def _label_errors(sim, model, mask, cfg) -> tuple[np.ndarray, int]:
    from endomix.geometry import backproject, bilinear_sample, erode_mask, project, relative_pose, transform
    from endomix.labels.sfm.labels import label_model

    lab = label_model(model, erode_mask(mask, cfg.mask_erode_px), cfg.labels, seed=0)
    K = np.loadtxt(sim / "K.txt")
    depth = np.load(sim / "depth.npy")
    T = np.load(sim / "cam_from_world.npy")
    fid = model.frame_ids
    errs = []
    for (a, b), c in zip(lab.pairs, lab.correspondences, strict=True):
        s, t = fid[a], fid[b]
        z = bilinear_sample(depth[s], c[:, :2].astype(np.float64))
        xy, _ = project(transform(relative_pose(T[s], T[t]), backproject(c[:, :2], z, K)), K)
        errs.append(np.linalg.norm(xy - c[:, 2:], axis=1))
    e = np.concatenate(errs)
    return e[np.isfinite(e)], len(lab.pairs)


@pytest.mark.parametrize("mapping", [{"mapper": "global"},
                                     {"ba_global_frames_ratio": 3.0, "ba_global_points_ratio": 3.0},
                                     {"verify_model": "shared_focal"}])
def test_fast_mapping_registers_and_labels_accurately(sim_graph, mapping):
    from endomix.labels.sfm.colmap import parse_camera, reconstruct

    sim, frames, mask, cfg, graph = sim_graph
    cfg = replace(cfg, mapping=replace(cfg.mapping, **mapping))
    cfg.validate()
    model = reconstruct(graph, np.arange(len(frames)), 160, 160, parse_camera("SIMPLE_RADIAL", 160, 160),
                        cfg.mapping, 0)
    assert len(model.frame_ids) >= 22, len(model.frame_ids)
    assert model.mean_reprojection_error < 1.0
    e, n_pairs = _label_errors(sim, model, mask, cfg)
    assert n_pairs >= 150 and len(e) > 3000, (n_pairs, len(e))
    assert np.median(e) < 0.6, np.median(e)
    assert np.percentile(e, 90) < 3.0, np.percentile(e, 90)


def test_threaded_verification_and_labelling_give_the_same_bytes(sim_graph):
    from endomix.geometry import erode_mask
    from endomix.labels.sfm.colmap import parse_camera, reconstruct
    from endomix.labels.sfm.labels import label_model

    sim, frames, mask, cfg, graph = sim_graph
    cam = parse_camera("SIMPLE_RADIAL", 160, 160)
    one = reconstruct(graph, np.arange(len(frames)), 160, 160, cam, replace(cfg.mapping, verify_threads=1), 0)
    two = reconstruct(graph, np.arange(len(frames)), 160, 160, cam, replace(cfg.mapping, verify_threads=2), 0)
    np.testing.assert_array_equal(one.frame_ids, two.frame_ids)
    np.testing.assert_array_equal(one.cam_from_world, two.cam_from_world)
    np.testing.assert_array_equal(one.points3D, two.points3D)
    m = erode_mask(mask, cfg.mask_erode_px)
    a = label_model(one, m, replace(cfg.labels, threads=1), seed=3)
    b = label_model(one, m, replace(cfg.labels, threads=2), seed=3)
    assert len(a.pairs) > 100 and a.stats == b.stats
    np.testing.assert_array_equal(a.pairs, b.pairs)
    for ca, cb, qa, qb in zip(a.correspondences, b.correspondences, a.quality, b.quality, strict=True):
        np.testing.assert_array_equal(ca, cb)
        for k in qa:
            np.testing.assert_array_equal(qa[k], qb[k])


def test_per_frame_neighbours_give_the_labels_of_a_kd_tree_per_pair(sim_graph, monkeypatch):
    # label_model finds each source frame's nearest points once for all its pairs' affine checks;
    # with a KD-tree of every pair's own labels (source_neighbours off) the labels are the same bytes
    from endomix.geometry import erode_mask
    from endomix.labels.sfm import labels as L
    from endomix.labels.sfm.colmap import parse_camera, reconstruct

    sim, frames, mask, cfg, graph = sim_graph
    model = reconstruct(graph, np.arange(len(frames)), 160, 160, parse_camera("SIMPLE_RADIAL", 160, 160),
                        cfg.mapping, 0)
    m = erode_mask(mask, cfg.mask_erode_px)
    a = L.label_model(model, m, cfg.labels, seed=3)
    monkeypatch.setattr(L, "source_neighbours", lambda view, k: None)
    b = L.label_model(model, m, cfg.labels, seed=3)
    assert len(a.pairs) > 100 and a.stats == b.stats and a.stats["affine_drop_ratio"] > 0
    np.testing.assert_array_equal(a.pairs, b.pairs)
    for ca, cb, qa, qb in zip(a.correspondences, b.correspondences, a.quality, b.quality, strict=True):
        np.testing.assert_array_equal(ca, cb)
        for k in qa:
            np.testing.assert_array_equal(qa[k], qb[k])


def test_pair_neighbours_equal_a_kd_tree_of_the_pair():
    # subsets from dense to sparse: the sparse ones leave rows with fewer than k + 1 members among a
    # point's frame neighbours, which fall back to the pair's own KD-tree
    from scipy.spatial import cKDTree

    from endomix.labels.sfm.labels import FrameView, pair_neighbours, source_neighbours

    rng = np.random.default_rng(4)
    n, k = 3000, 10
    xy = rng.uniform(0, 384, (n, 2))
    usable = rng.random(n) < 0.9
    view = FrameView(xy, xy, np.ones(n), usable, np.ones(n, bool))
    src = source_neighbours(view, 2 * k + 4)
    np.testing.assert_array_equal(src.ids, np.flatnonzero(usable))
    fallbacks = []
    for keep in (0.95, 0.6, 0.3, 0.05):
        ids = np.flatnonzero(usable & (rng.random(n) < keep))
        got = pair_neighbours(src, ids, xy[ids], k)
        _, want = cKDTree(xy[ids]).query(xy[ids], k=k + 1)
        np.testing.assert_array_equal(got, want[:, 1:])
        members = (np.isin(src.ids[src.nn[np.searchsorted(src.ids, ids)]], ids)).sum(1)
        fallbacks.append(float(np.mean(members < k + 1)))
    assert fallbacks[0] < 0.01 and fallbacks[-1] == 1.0, fallbacks  # both paths were taken
