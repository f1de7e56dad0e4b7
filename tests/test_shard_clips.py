"""endomix.shards.clips: a clip's metadata and arrays read back by name, exactly as they were written."""

import h5py
import numpy as np
import pytest

from endomix.errors import InputError
from endomix.shards.clips import (
    clip_ids,
    iter_clip_meta,
    read_clip_meta,
    read_corr,
    read_corr_quality,
    read_fov_masks,
    read_frame,
    read_frames,
)
from endomix.shards.format import QUALITY_FIELDS, ClipRecord
from endomix.shards.reader import open_shard
from endomix.shards.writer import ShardWriter


def _record(clip_id: str, with_camera: bool) -> ClipRecord:
    rng = np.random.default_rng(3)
    n, h, w = 4, 12, 16
    frames = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]
    masks = [np.arange(h * w).reshape(h, w) % (i + 2) == 0 for i in range(n)]
    pairs = np.array([[0, 1], [1, 3], [2, 3]])
    corr = [rng.uniform(0, 11, (k, 4)).astype(np.float32) for k in (3, 0, 5)]
    rec = ClipRecord(clip_id, "bladder", "sfm" if with_camera else "synthetic", frames, masks, pairs, corr,
                     frame_ids=np.array([2, 5, 6, 9]), source="videos/a.mp4",
                     provenance={"source_frame_numbers": [12, 15, 16, 19]}, quality={"intrinsics": {"status": "ok"}})
    if with_camera:
        rec.K = np.stack([np.array([[20.0 + i, 0, 7.5], [0, 20.0 + i, 5.5], [0, 0, 1]]) for i in range(n)])
        rec.camera_model, rec.distortion = "SIMPLE_RADIAL", np.array([-0.1])
        rec.cam_from_world = np.stack([np.eye(4)] * n)
        rec.cam_from_world[:, 0, 3] = np.arange(n)
        rec.corr_quality = [{k: np.full(len(c), j + 2, dt) for k, dt in QUALITY_FIELDS.items()}
                            for j, c in enumerate(corr)]
    else:
        rec.homographies = np.stack([np.eye(3)] * len(pairs))
    return rec


@pytest.mark.parametrize("encoding", ["png", "raw"])
def test_clip_meta_and_arrays_read_back_as_written(tmp_path, encoding):
    sfm, syn = _record("c_sfm", True), _record("c_syn", False)
    path = tmp_path / "s.h5"
    with ShardWriter(path, encoding=encoding) as w:
        w.add_clip(sfm)
        w.add_clip(syn)
    metas = {m.clip_id: m for m in iter_clip_meta(path)}
    assert sorted(metas) == ["c_sfm", "c_syn"]
    m = metas["c_sfm"]
    assert (m.shard, m.domain, m.label_type, m.source, m.frame_encoding) == (path, "bladder", "sfm", "videos/a.mp4",
                                                                           encoding)
    assert (m.width, m.height, m.n_frames, m.n_pairs, m.camera_model) == (16, 12, 4, 3, "SIMPLE_RADIAL")
    assert m.frame_ids.tolist() == [2, 5, 6, 9] and m.pairs.tolist() == [[0, 1], [1, 3], [2, 3]]
    assert m.corr_offsets.tolist() == [0, 3, 3, 8] and m.corr_per_pair.tolist() == [3, 0, 5]
    np.testing.assert_array_equal(m.K, sfm.K)
    np.testing.assert_array_equal(m.distortion, [[-0.1]] * 4)
    np.testing.assert_array_equal(m.cam_from_world, sfm.cam_from_world)
    assert m.homographies is None and m.has_corr_quality
    assert m.provenance == {"source_frame_numbers": [12, 15, 16, 19]} and m.quality == {"intrinsics": {"status": "ok"}}
    s = metas["c_syn"]
    assert s.K is None and s.cam_from_world is None and s.distortion is None and s.camera_model == ""
    assert s.homographies.shape == (3, 3, 3) and not s.has_corr_quality
    with open_shard(path) as f:
        assert clip_ids(f) == ["c_sfm", "c_syn"]
        np.testing.assert_array_equal(read_corr(f, "c_sfm"), np.concatenate(sfm.correspondences))
        q = read_corr_quality(f, "c_sfm")
        assert sorted(q) == sorted(QUALITY_FIELDS) and q["track_length"].tolist() == [2, 2, 2, 4, 4, 4, 4, 4]
        assert read_corr_quality(f, "c_syn") is None
        np.testing.assert_array_equal(read_fov_masks(f, "c_sfm"), np.stack(sfm.fov_masks))
        np.testing.assert_array_equal(read_fov_masks(f, "c_sfm", 2), sfm.fov_masks[2])
        np.testing.assert_array_equal(read_frame(f, "c_syn", 3), syn.frames[3])  # PNG and raw are lossless
        assert all(np.array_equal(a, b) for a, b in zip(read_frames(f, "c_sfm"), sfm.frames, strict=True))
        assert read_clip_meta(f, "c_syn").n_pairs == 3
        with pytest.raises(InputError, match="holds no clip 'nope'"):
            read_clip_meta(f, "nope")


def test_a_provenance_that_is_not_a_json_object_is_an_input_error(tmp_path):
    path = tmp_path / "s.h5"
    with ShardWriter(path) as w:
        w.add_clip(_record("c", False))
    with h5py.File(path, "r+") as f:
        f["clips"]["c"].attrs["provenance"] = "{not json"
    with pytest.raises(InputError, match="clip c's provenance attribute is not a JSON object"):
        list(iter_clip_meta(path))
