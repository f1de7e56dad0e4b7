"""Training data: resizing, correspondence sampling and padding, augmentations, elastic inversion,
the source-sequence split and the domain-balanced sampler."""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from endomix.errors import InputError
from endomix.executors import ExecutorConfig
from endomix.geometry import bilinear_sample, project_h, scale_points
from endomix.labels.synthetic import SyntheticConfig, build_synthetic
from endomix.shards import ShardDataset
from endomix.shards.builder import BuildSpec, build_dataset
from endomix.shards.format import ClipRecord
from matcher.train.augment import (
    AugmentConfig,
    apply_elastic,
    apply_warp,
    elastic_field,
    invert_backward_map,
    photometric,
    random_similarity,
)
from matcher.train.dataset import PairDataset, split_by_source
from matcher.train.samplers import DomainBalancedBatchSampler, ShardedSequentialSampler

NO_AUG = AugmentConfig(p_brightness=0, p_contrast=0, p_motion_blur=0, p_noise=0, p_elastic=0)


@pytest.fixture(scope="module")
def synth(tmp_path_factory, bladder_frames) -> Path:
    """Synthetic pairs from 3 real bladder frames, stored at 160 px (so the dataset resizes them)."""
    out = tmp_path_factory.mktemp("synth") / "ds"
    build_synthetic(bladder_frames[:3], out, SyntheticConfig(size=160, pairs_per_image=2, corr_per_pair=200))
    return out


def _produce(unit, rng, config):
    """Clips with few correspondences, one clip per (domain, source) unit."""
    h, w = 40, 48
    frames = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(2)]
    corr = np.array(
        [[5.0, 6.0, 7.0, 8.0], [10.0, 12.0, 11.0, 13.0], [20.0, 30.0, 21.0, 31.0], [47.4, 2.0, 3.0, 3.0]],
        np.float32,
    )[: unit["n"]]
    return [
        ClipRecord(
            unit["id"],
            unit["domain"],
            "depth",
            frames,
            [np.ones((h, w), bool)] * 2,
            np.array([[0, 1]]),
            [corr],
            source=unit["source"],
        )
    ]


def _few(tmp_path, units) -> Path:
    out = tmp_path / "few"
    build_dataset(out, units, _produce, {}, BuildSpec("test", {}, 0, units_per_shard=4), ExecutorConfig())
    return out


def test_items_are_resized_and_points_follow_the_homography(synth):
    shards = ShardDataset(synth)
    ds = PairDataset(shards, 128, corr_per_pair=10, augment=None, seed=3)
    item = ds[0]
    assert item["image_s"].shape == (3, 128, 128) and item["image_s"].dtype == torch.float32
    assert item["mask_t"].shape == (128, 128) and item["mask_t"].dtype == torch.bool
    assert item["pts_s"].shape == (10, 2) and item["valid"].all()
    assert item["domain_name"] == "synthetic" and item["domain"] == 0
    raw = shards[item["index"]]
    expect = cv2.resize(raw.image_s, (128, 128), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    np.testing.assert_allclose(item["image_s"].numpy().transpose(1, 2, 0), expect, atol=1e-6)
    # Back to the stored 160 px frame, through H, and down again: the labels are exact.
    s = 160 / 128
    ps = scale_points(item["pts_s"].numpy(), s, s)
    pt = scale_points(project_h(raw.homography, ps), 1 / s, 1 / s)
    np.testing.assert_allclose(pt, item["pts_t"].numpy(), atol=2e-3)
    # Every sampled point is inside both resized masks.
    for key_p, key_m in (("pts_s", "mask_s"), ("pts_t", "mask_t")):
        xy = np.floor(item[key_p].numpy() + 0.5).astype(int)
        assert item[key_m].numpy()[xy[:, 1], xy[:, 0]].all()


def test_items_are_deterministic_per_seed_epoch_and_draw(synth):
    ds = PairDataset(ShardDataset(synth), 128, 10, AugmentConfig(p_elastic=1.0, p_noise=1.0), seed=0)
    a, b = ds[(2, 0)], ds[(2, 0)]
    assert torch.equal(a["image_t"], b["image_t"]) and torch.equal(a["pts_t"], b["pts_t"])
    assert not torch.equal(a["image_t"], ds[(2, 1)]["image_t"])
    ds.set_epoch(1)
    assert not torch.equal(a["pts_s"], ds[(2, 0)]["pts_s"])
    # A DataLoader with worker processes gives the same items as the main process.
    ds.set_epoch(0)
    loader = DataLoader(ds, batch_sampler=[[(2, 0), (3, 0)]], num_workers=2)
    batch = next(iter(loader))
    assert torch.equal(batch["image_t"][0], a["image_t"]) and batch["domain_name"] == ["synthetic"] * 2


def test_target_warp_moves_labels_with_the_image(synth):
    rng = np.random.default_rng(0)
    H = random_similarity(rng, 128, rotation_deg=180.0, scale=1.25, shift=0.15)
    A = H[:2, :2]
    k = float(np.sqrt(np.linalg.det(A)))
    assert 1 / 1.25 - 1e-9 <= k <= 1.25 + 1e-9 and np.allclose(A.T @ A, k * k * np.eye(2))  # a similarity
    centre = np.array([63.5, 63.5])
    assert np.all(np.abs(A @ centre + H[:2, 2] - centre) <= 0.15 * 128 + 1e-9)
    # A smooth image: the warped image at the moved points holds the old image's value at the old points.
    yy, xx = np.mgrid[0:128, 0:128].astype(np.float32)
    img = np.stack([np.sin(xx / 9.0) * np.cos(yy / 7.0)] * 3, -1) * 100 + 128
    pts = rng.uniform(20, 107, (300, 2))
    new_img, new_mask, new_pts = apply_warp(img, np.ones((128, 128), bool), pts, H)
    ok = (new_pts >= 1).all(1) & (new_pts <= 126).all(1)
    assert ok.sum() > 100
    got = bilinear_sample(new_img[..., 0], new_pts[ok])
    want = bilinear_sample(img[..., 0], pts[ok])
    assert np.abs(got - want).max() < 1.0  # bilinear resampling of a smooth field (range 200)
    assert not new_mask[0, 0] or not new_mask[0, -1] or not new_mask[-1, 0] or not new_mask[-1, -1]
    with pytest.raises(InputError, match="warp_scale"):
        AugmentConfig(warp_scale=0.5).validate()
    # In a dataset: the warp moves the target only, from a child stream, so with p_warp = 0 the
    # items are those of a config without it, and the source side never changes.
    base = PairDataset(ShardDataset(synth), 128, 10, NO_AUG, seed=0)
    off = PairDataset(ShardDataset(synth), 128, 10, dataclasses.replace(NO_AUG, p_warp=0.0), seed=0)
    warped = PairDataset(ShardDataset(synth), 128, 10, dataclasses.replace(NO_AUG, p_warp=1.0), seed=0)
    a, b, c = base[(1, 0)], off[(1, 0)], warped[(1, 0)]
    assert all(torch.equal(a[key], b[key]) for key in ("image_t", "pts_s", "pts_t"))
    assert torch.equal(a["image_s"], c["image_s"]) and not torch.equal(a["image_t"], c["image_t"])
    v = c["valid"].numpy()
    # Each kept label still points at the same texture: the source and warped target agree.
    src = bilinear_sample(c["image_s"][1].numpy(), c["pts_s"].numpy()[v])
    tgt = bilinear_sample(c["image_t"][1].numpy(), c["pts_t"].numpy()[v])
    assert np.median(np.abs(src - tgt)) < 0.05


def test_pairs_with_few_correspondences_are_padded(tmp_path):
    units = [
        {"id": "a", "domain": "d", "source": "s", "n": 4},
        {"id": "b", "domain": "d", "source": "s", "n": 0},
    ]
    ds = PairDataset(ShardDataset(_few(tmp_path, units)), 96, corr_per_pair=10, augment=NO_AUG, seed=0)
    item = ds[0]
    # 4 labels, one of them (x = 47.4) outside the 48-px frame: 3 usable, 7 padding slots.
    assert item["valid"].tolist() == [True] * 3 + [False] * 7
    assert torch.all(item["pts_s"][3:] == 0)
    got = {tuple(np.round(p, 3)) for p in item["pts_s"][:3].tolist()}
    want = {tuple(np.round(p, 3)) for p in scale_points(np.array([[5, 6], [10, 12], [20, 30]]), 2.0, 96 / 40)}
    assert got == want
    assert not ds[1]["valid"].any()
    batch = next(iter(DataLoader(ds, batch_size=2)))
    assert batch["valid"].shape == (2, 10) and batch["valid"].sum() == 3


def test_elastic_points_satisfy_the_backward_map():
    rng = np.random.default_rng(0)
    U = elastic_field(rng, 128, 128, alpha=6.0, cells=4)
    assert np.abs(U).max() <= 6.0 * 1.3  # bicubic overshoot stays small
    p = rng.uniform(5, 122, (500, 2))
    y, ok = invert_backward_map(U, p)
    assert ok.mean() > 0.98
    resid = np.linalg.norm(y + bilinear_sample(U.astype(np.float64), y, outside="clamp") - p, axis=1)
    assert resid[ok].max() < 0.05
    # The image content moves with the points: a smooth image sampled at the new positions of the
    # warped image equals the original at the old positions.
    gx, gy = np.meshgrid(np.arange(128.0), np.arange(128.0))
    img = np.stack([np.sin(gx / 9.0) * 100 + 120, np.cos(gy / 7.0) * 100 + 120, (gx + gy) * 0.9], -1)
    img = img.astype(np.float32)
    warped, mask, new, ok2 = apply_elastic(
        img, np.ones((128, 128), bool), p, np.random.default_rng(1), 6.0, 4
    )
    keep = ok2 & (new.min(1) > 2) & (new.max(1) < 125)

    def sample(a, xy):
        return cv2.remap(a, xy[:, :1].astype(np.float32), xy[:, 1:].astype(np.float32), cv2.INTER_LINEAR)[
            :, 0
        ]

    np.testing.assert_allclose(sample(warped, new[keep]), sample(img, p[keep]), atol=1.5)


def test_photometric_ranges():
    img = np.full((16, 16, 3), 0.5, np.float32)
    only_b = AugmentConfig(p_brightness=1, p_contrast=0, p_motion_blur=0, p_noise=0, p_elastic=0)
    vals = [float(photometric(img, np.random.default_rng(i), only_b).mean()) for i in range(50)]
    assert 0.4 - 1e-6 <= min(vals) < 0.45 and 0.55 < max(vals) <= 0.6 + 1e-6
    noisy = AugmentConfig(
        p_brightness=0, p_contrast=0, p_motion_blur=0, p_noise=1, p_elastic=0, noise_std=0.05
    )
    out = photometric(img, np.random.default_rng(0), noisy)
    assert out.std() > 0 and out.min() >= 0 and out.max() <= 1
    blur = AugmentConfig(p_brightness=0, p_contrast=0, p_motion_blur=1, p_noise=0, p_elastic=0)
    edge = np.zeros((21, 21, 3), np.float32)
    edge[:, 10:] = 1
    blurred = photometric(edge, np.random.default_rng(2), blur)
    assert 0 < blurred[10, 9, 0] < 1 or 0 < blurred[10, 10, 0] < 1  # the edge is smeared
    assert np.isclose(blurred.mean(), edge.mean(), atol=0.03)  # a normalised kernel keeps the mean


def test_split_by_source_never_shares_a_source(tmp_path):
    units = [{"id": f"a{i}", "domain": "A", "source": f"videoA{i // 2}", "n": 3} for i in range(8)] + [
        {"id": "b0", "domain": "B", "source": "only", "n": 3},
        {"id": "b1", "domain": "B", "source": "only", "n": 3},
    ]
    shards = ShardDataset(_few(tmp_path, units))
    train, val, summary = split_by_source(shards, 0.25, seed=0)
    assert len(train) + len(val) == len(shards) and not set(train) & set(val)
    clip_src = {
        c.name: u["source"] for c, u in zip(shards.clips, sorted(units, key=lambda u: u["id"]), strict=False)
    }
    src_of = [clip_src[shards.clips[shards.pair_clip[i]].name] for i in range(len(shards))]
    assert not {src_of[i] for i in train} & {src_of[i] for i in val}
    assert summary["val_sources"] == {"A": [src_of[val[0]]]} and len(val) == 2  # 1 of 4 sources
    assert summary["no_val"] == ["B"]  # a single source cannot be split without a leak


def test_balanced_sampler_domains_and_ranks():
    domain_of = np.array([0] * 90 + [1] * 10)
    s = DomainBalancedBatchSampler(domain_of, batch_size=8, num_batches=200, seed=1)
    keys = [k for b in s for k in b]
    counts = Counter(int(domain_of[p]) for p, _ in keys)
    assert abs(counts[0] / len(keys) - 0.5) < 0.05
    # Within a domain, pairs come from a shuffle: the small domain's 10 pairs all appear in turn.
    small = [p for p, _ in keys if domain_of[p] == 1][:10]
    assert sorted(small) == list(range(90, 100))
    assert len({d for _, d in keys}) == len(keys)  # draw numbers are unique in the epoch
    w = DomainBalancedBatchSampler(domain_of, 8, 200, seed=1, weights=[3, 1])
    wc = Counter(int(domain_of[p]) for b in w for p, _ in b)
    assert abs(wc[0] / sum(wc.values()) - 0.75) < 0.05
    prop = DomainBalancedBatchSampler(domain_of, 10, 10, seed=1, mode="proportional")
    assert sorted(p for b in prop for p, _ in b) == list(range(100))
    # Two ranks split every global batch; together they are exactly the single-process batches.
    ranks = [DomainBalancedBatchSampler(domain_of, 8, 5, seed=4, rank=r, world_size=2) for r in range(2)]
    single = list(DomainBalancedBatchSampler(domain_of, 8, 5, seed=4))
    for b, (b0, b1) in enumerate(zip(*ranks, strict=False)):
        assert len(b0) == len(b1) == 4 and b0 + b1 == single[b]
    # Epochs differ; resuming mid-epoch skips exactly the batches already done.
    s.set_epoch(1)
    e1 = list(s)
    assert e1 != list(DomainBalancedBatchSampler(domain_of, 8, 200, seed=1))
    s.set_epoch(1, start_batch=150)
    assert list(s) == e1[150:] and len(s) == 50
    val = ShardedSequentialSampler(7, 2, rank=1, world_size=2)
    assert list(val) == [[1, 3], [5]]


def test_a_single_source_domain_is_split_in_time(tmp_path):
    units = [{"id": f"c{i}", "domain": "C", "source": "one_video", "n": 3} for i in range(6)] + [
        {"id": f"d{i}", "domain": "D", "source": "tiny", "n": 3} for i in range(2)]
    shards = ShardDataset(_few(tmp_path, units))
    train, val, summary = split_by_source(shards, 0.25, seed=0)
    clip_of = [shards.clips[shards.pair_clip[i]].name for i in range(len(shards))]
    assert sorted({clip_of[i] for i in val}) == ["c4", "c5"]  # the last round(0.25 * 6) = 2 clips
    assert sorted({clip_of[i] for i in train}) == ["c0", "c1", "c2", "d0", "d1"]  # c3 is the gap: in neither
    assert summary["temporal"]["C"] == {"val_clips": 2, "left_out_clips": 1, "clips": 6}
    assert summary["no_val"] == ["D"] and "one source sequence in 2 clip(s)" in summary["no_val_reason"]["D"]
