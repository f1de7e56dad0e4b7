"""Per-label quality of SfM labels: computed from the model, stored in shards, verified, filtered, summarised."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from endomix.labels.sfm.colmap import SparseModel
from endomix.labels.sfm.labels import observed_in, observed_xy, point_quality
from endomix.report.stats import dataset_stats, quality_summary
from endomix.shards.builder import BuildSpec, build_dataset
from endomix.shards.format import OBSERVED_SOURCE, OBSERVED_TARGET, ClipRecord
from endomix.shards.reader import ShardDataset
from endomix.shards.verify import _check_clip, verify_dataset
from matcher.train.dataset import DataConfig, PairDataset, quality_keep


def _pose(centre: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = -centre  # identity rotation: t = -R C
    return T


def _model() -> SparseModel:
    """Three cameras on the x axis (0, 1, 2), looking along z; point 0 at (1, 0, 1/tan(45 deg)) seen
    from cameras 0 and 2 (a 90 degree ray angle), point 1 at (0, 0, 10) seen from frames 0 and 1."""
    cams = np.stack([_pose(np.array([x, 0.0, 0.0])) for x in (0.0, 1.0, 2.0)])
    return SparseModel(
        width=64, height=64, frame_ids=np.array([0, 4, 9]), cam_from_world=cams,
        K=np.array([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]]), camera_model="PINHOLE",
        camera_params=np.zeros(4), dist=np.zeros(0), points3D=np.array([[1.0, 0, 1.0], [0, 0, 10.0]]),
        point_errors=np.array([0.25, 0.5]), track_offsets=np.array([0, 2, 4]),
        track_frames=np.array([0, 9, 0, 4]), track_xy=np.zeros((4, 2), np.float32),
        mean_reprojection_error=0.4,
    )


def test_point_quality_widest_angle_over_tracks_of_several_lengths():
    """Tracks of 1, 2 and 3 observations: the angle is that of the widest pair of rays."""
    m = _model()
    m.points3D = np.array([[1.0, 0, 1.0], [0, 0, 10.0], [0, 0, 5.0], [2.0, 0, 1.0], [1.0, 0, 1.0]])
    m.point_errors = np.zeros(5)
    m.track_offsets = np.array([0, 3, 5, 6, 9, 11])
    m.track_frames = np.array([0, 4, 9, 0, 4, 4, 0, 4, 9, 4, 9])
    m.track_xy = np.zeros((11, 2), np.float32)
    q = point_quality(m)
    assert q["track_length"].tolist() == [3, 2, 1, 3, 2]
    want = [90.0, np.degrees(np.arctan(0.1)), 0.0, np.degrees(np.arctan(2.0)), 45.0]
    np.testing.assert_allclose(q["tri_angle_deg"], want, atol=1e-4)


def test_point_quality_and_observation_flags():
    m = _model()
    q = point_quality(m)
    assert q["track_length"].tolist() == [2, 2]
    assert abs(q["tri_angle_deg"][0] - 90.0) < 1e-4
    assert abs(q["tri_angle_deg"][1] - np.degrees(np.arctan(1 / 10))) < 1e-4
    assert q["point_error_px"].tolist() == [0.25, 0.5]
    assert observed_in(m, np.array([0, 1]), 9).tolist() == [True, False]
    assert observed_in(m, np.array([0, 1]), 4).tolist() == [False, True]
    assert observed_in(m, np.array([1, 1, 0]), 0).tolist() == [True, True, True]
    m.track_xy[:] = np.array([[1, 2], [3, 4], [5, 6], [7, 8]], np.float32)
    kp = observed_xy(m, np.array([1, 0, 1]), 4)
    assert kp[0].tolist() == [7, 8] and np.isnan(kp[1]).all() and kp[2].tolist() == [7, 8]
    assert observed_xy(m, np.array([0]), 9)[0].tolist() == [3, 4]


def _quality(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    obs = rng.integers(0, 4, n).astype(np.uint8)
    res = rng.uniform(0, 1, (2, n)).astype(np.float32)
    res[0, (obs & OBSERVED_SOURCE) == 0] = np.nan
    res[1, (obs & OBSERVED_TARGET) == 0] = np.nan
    return {"track_length": rng.integers(2, 30, n).astype(np.int32),
            "tri_angle_deg": rng.uniform(0, 20, n).astype(np.float32),
            "point_error_px": rng.uniform(0, 2, n).astype(np.float32),
            "observed": obs, "residual_s_px": res[0], "residual_t_px": res[1]}


def _dataset(tmp_path, rng, quality=True):
    frames = [rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(3)]
    corrs = [rng.uniform(2, 29, (n, 4)).astype(np.float32) for n in (40, 60)]
    rec = ClipRecord(clip_id="c0", domain="sim", label_type="sfm", frames=frames,
                     fov_masks=[np.ones((32, 32), bool)] * 3, pairs=np.array([[0, 1], [0, 2]], np.int32),
                     correspondences=corrs, frame_ids=np.arange(3),
                     corr_quality=[_quality(len(c), rng) for c in corrs] if quality else None)
    out = tmp_path / ("q" if quality else "noq")
    build_dataset(out, [{"id": "c0"}], lambda u, r, c: [rec], None, BuildSpec(command="test", config={}, seed=0))
    return out, rec


def test_quality_is_stored_read_back_verified_and_summarised(tmp_path):
    rng = np.random.default_rng(0)
    ds, rec = _dataset(tmp_path, rng)
    assert verify_dataset(ds) == []
    sd = ShardDataset(ds)
    for p in range(2):
        s = sd.pair(p)
        for k, v in rec.corr_quality[p].items():
            np.testing.assert_array_equal(s.quality[k], v)
    sd.close()
    st = dataset_stats(ds)["domains"]["sim"]["label_quality"]
    allq = {k: np.concatenate([q[k] for q in rec.corr_quality]) for k in rec.corr_quality[0]}
    assert st["labels"] == 100 and st["track_length"]["median"] == float(np.median(allq["track_length"]))
    assert abs(st["observed_in_source"] - np.mean(allq["observed"] & OBSERVED_SOURCE > 0)) < 1e-12
    assert abs(st["observed_in_target"] - np.mean(allq["observed"] & OBSERVED_TARGET > 0)) < 1e-12
    r = np.concatenate([allq["residual_s_px"], allq["residual_t_px"]])
    assert abs(st["residual_px"]["median"] - np.nanmedian(r)) < 1e-6
    assert quality_summary([]) is None
    # labels without quality (older shards, other label types) read back as None
    ds0, _ = _dataset(tmp_path, rng, quality=False)
    assert verify_dataset(ds0) == [] and ShardDataset(ds0).pair(0).quality is None
    assert dataset_stats(ds0)["domains"]["sim"]["label_quality"] is None
    # verify's clip check catches impossible values and a wrong row count (the checksum too, first)
    with h5py.File(next(ds.glob("shard-*.h5")), "r+") as f:
        q = f["clips"]["c0"]["corr_quality"]
        q["track_length"][0] = 1
        q["observed"][1] = 7
        q["residual_s_px"][2] = -1.0
        first = " | ".join(_check_clip(f["clips"]["c0"], "c0", True))
        assert "track_length below 2" in first and "bits other than" in first and "residual_s_px" in first
        del q["tri_angle_deg"]
        q.create_dataset("tri_angle_deg", data=np.zeros(99, np.float32))
        problems = " | ".join(_check_clip(f["clips"]["c0"], "c0", True))
    assert verify_dataset(ds)[0].endswith("checksum differs from the manifest (file changed or corrupt)")
    assert "tri_angle_deg has 99 rows for 100" in problems


def test_record_rejects_quality_that_does_not_fit():
    rng = np.random.default_rng(1)
    rec = ClipRecord(clip_id="c", domain="d", label_type="sfm", frames=[np.zeros((8, 8, 3), np.uint8)] * 2,
                     fov_masks=[np.ones((8, 8), bool)] * 2, pairs=np.array([[0, 1]], np.int32),
                     correspondences=[np.ones((5, 4), np.float32)], corr_quality=[_quality(4, rng)])
    from endomix.errors import InputError

    with pytest.raises(InputError, match="one value per correspondence"):
        rec.validate()


def test_trainer_filters_labels_by_quality(tmp_path):
    rng = np.random.default_rng(2)
    ds, rec = _dataset(tmp_path, rng)
    q = rec.corr_quality[1]
    cfg = DataConfig(min_track_length=10, min_tri_angle_deg=5.0, max_point_error_px=1.0)
    keep = quality_keep(q, 60, cfg)
    want = (q["track_length"] >= 10) & (q["tri_angle_deg"] >= 5) & (q["point_error_px"] <= 1)
    np.testing.assert_array_equal(keep, want)
    assert quality_keep(None, 7, cfg).all() and quality_keep(q, 60, DataConfig()).all()
    # the dataset draws only from the labels that pass (points come back unchanged at the same size)
    pd = PairDataset(ShardDataset(ds), size=32, corr_per_pair=60, label_filter=cfg)
    item = pd[1]
    got = item["pts_s"][item["valid"]].numpy()
    allowed = rec.correspondences[1][want][:, :2]
    assert len(got) == int(want.sum())
    assert all(np.min(np.abs(allowed - g).sum(axis=1)) < 1e-4 for g in got)
    with pytest.raises(Exception, match="min_track_length"):
        DataConfig(min_track_length=-1).validate()


def test_self_audit_reads_residuals_camera_and_flags(tmp_path):
    from endomix.report.audit import AuditConfig, audit_dataset

    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(4)]
    corrs = [rng.uniform(2, 29, (n, 4)).astype(np.float32) for n in (50, 70, 30)]
    qual = [_quality(len(c), rng) for c in corrs]
    intr = {"status": "suspect", "suspect": True, "reasons": ["focal 900.0 px is outside 7.0-138.6 px"],
            "prior": {"f_min": 7.0, "f_max": 138.6}}
    rec = ClipRecord(clip_id="c0", domain="sim", label_type="sfm", frames=frames,
                     fov_masks=[np.ones((32, 32), bool)] * 4, pairs=np.array([[0, 1], [1, 2], [0, 3]], np.int32),
                     correspondences=corrs, frame_ids=np.array([0, 1, 2, 4]), K=np.diag([900.0, 900.0, 1.0]),
                     corr_quality=qual, provenance={"clip": {"n_frames": 5}},
                     quality={"intrinsics": intr, "frames_total": 5})
    out = tmp_path / "ds"
    build_dataset(out, [{"id": "c0"}], lambda u, r, c: [rec], None, BuildSpec(command="test", config={}, seed=0))
    res = audit_dataset(out, None, AuditConfig(residual_p95_limit=0.5))
    row = res.summary["clips"][0]
    r = np.concatenate([np.concatenate([q["residual_s_px"], q["residual_t_px"]]) for q in qual])
    assert abs(row["residual_p95"] - np.nanpercentile(r, 95)) < 1e-6
    assert abs(row["residual_median"] - np.nanmedian(r)) < 1e-6
    obs = np.concatenate([q["observed"] for q in qual])
    assert abs(row["observed_both"] - np.mean(obs == 3)) < 1e-12
    assert row["focal"] == 900.0 and row["focal_prior"] == [7.0, 138.6] and row["camera_status"] == "suspect"
    fl = " | ".join(row["flags"])
    assert "camera suspect: focal 900.0" in fl and "registered 4/5 frames" in fl and "residual p95" in fl
    assert res.summary["overall"]["clips_flagged"] == ["c0"]
    # a generous limit and a trusted camera leave only what is really off
    rec.quality = {"intrinsics": {**intr, "status": "self_calibrated", "suspect": False}, "frames_total": 4}
    out2 = tmp_path / "ds2"
    rec.provenance = {"clip": {"n_frames": 4}}
    build_dataset(out2, [{"id": "c0"}], lambda u, r, c: [rec], None, BuildSpec(command="test", config={}, seed=0))
    assert audit_dataset(out2, None, AuditConfig(residual_p95_limit=5.0)).summary["clips"][0]["flags"] == []


def test_self_audit_residual_limit_depends_on_the_image_size(tmp_path):
    from endomix.report.audit import AuditConfig, audit_dataset

    cfg = AuditConfig()
    # builds with track completion (the default; docs/audit.md "Calibration"): one limit at every size
    assert cfg.residual_limit(192, 192) == pytest.approx(0.82) and cfg.residual_limit(384, 384) == pytest.approx(0.82)
    assert cfg.observed_limit(256, 256) == pytest.approx(0.21)
    # builds without it (pipelines/sfm_fast.toml): the earlier table, by size
    old = {"completed": False}
    assert cfg.residual_limit(192, 192, **old) == pytest.approx(0.61)
    assert cfg.residual_limit(96, 96, **old) == pytest.approx(0.61)
    assert cfg.residual_limit(256, 256, **old) == pytest.approx(0.68)
    assert cfg.residual_limit(384, 384, **old) == pytest.approx(0.68)
    assert cfg.residual_limit(1024, 768, **old) == pytest.approx(0.68)  # constant beyond the calibrated sizes
    assert 0.61 < cfg.residual_limit(224, 224, **old) < 0.68
    assert AuditConfig(residual_p95_limit=0.7).residual_limit(256, 256) == 0.7  # a fixed limit replaces the table
    # the observed-in-both share's limit falls with the size (larger clips project more labels)
    assert cfg.observed_limit(192, 192, **old) == pytest.approx(0.138)
    assert cfg.observed_limit(384, 384, **old) == pytest.approx(0.1)
    assert cfg.observed_limit(256, 256, **old) == pytest.approx(0.128)
    assert AuditConfig(min_observed_both=0.2).observed_limit(384, 384) == 0.2

    def clip(size: int, p95: float, name: str, both: float = 1.0, completed: bool = False):
        rng = np.random.default_rng(5)
        n = 400
        # residuals whose 95th percentile is p95: the demo clips at 256 px have 0.64 px (README)
        r = (np.linspace(0, 1, 2 * n) ** 2 * p95 / 0.95 ** 2).astype(np.float32)
        q = {"track_length": np.full(n, 5, np.int32), "tri_angle_deg": np.full(n, 3, np.float32),
             "point_error_px": np.full(n, 0.3, np.float32),
             "observed": np.where(np.arange(n) < both * n, 3, 1).astype(np.uint8),
             "residual_s_px": r[:n], "residual_t_px": r[n:]}
        frames = [rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for _ in range(2)]
        rec = ClipRecord(clip_id=name, domain="sim", label_type="sfm", frames=frames,
                         fov_masks=[np.ones((size, size), bool)] * 2, pairs=np.array([[0, 1]], np.int32),
                         correspondences=[rng.uniform(2, size - 3, (n, 4)).astype(np.float32)],
                         frame_ids=np.arange(2), corr_quality=[q],
                         provenance={"clip": {"n_frames": 2}, "options": {"complete_tracks": completed}},
                         quality={"intrinsics": {"status": "self_calibrated", "suspect": False}, "frames_total": 2})
        out = tmp_path / name
        build_dataset(out, [{"id": name}], lambda u, r, c: [rec], None, BuildSpec(command="test", config={}, seed=0))
        return audit_dataset(out, None, AuditConfig()).summary["clips"][0]

    # with completion: the simulated default clips' worst p95 was 0.75 px, their least share 23.4%
    # (the demo's 256 px clips: 0.77 px, 24.4%)
    done = clip(384, 0.77, "done384", both=0.244, completed=True)
    assert done["flags"] == [] and done["residual_p95_limit"] == pytest.approx(0.82), done
    worse = clip(384, 1.2, "worse384", both=0.15, completed=True)
    assert worse["flags"] == ["residual p95 1.20 px above 0.82 px (the limit at 384x384)",
                              "only 15.0% of labels observed in both frames (below 21.0%, the limit at 384x384)"]
    # without completion, the earlier limits: the sfm_fast demo's 0.64 px and 14% pass at 256 px
    demo = clip(256, 0.644, "demo256")
    assert abs(demo["residual_p95"] - 0.644) < 0.01 and demo["residual_p95_limit"] == pytest.approx(0.68)
    assert demo["flags"] == []
    bad = clip(256, 2.5, "bad256")  # a clip that fits its keypoints far worse than any simulated one
    assert bad["flags"] == ["residual p95 2.50 px above 0.68 px (the limit at 256x256)"]
    small = clip(192, 0.644, "demo192")  # the same residuals at 192 px are above everything measured there
    assert small["flags"] and small["flags"][0].startswith("residual p95 0.64 px above 0.61 px")
    # 14% observed in both frames passes at 256 px; 8% is below every simulated clip
    assert clip(256, 0.5, "both14", both=0.14)["flags"] == []
    few = clip(256, 0.5, "both8", both=0.08)
    assert few["flags"] == ["only 8.0% of labels observed in both frames (below 12.8%, the limit at 256x256)"]
