"""The shard layer: atomic writes, byte-identical resumable builds, random access, verify."""

import json
import multiprocessing as mp

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from endomix.errors import InputError
from endomix.executors import ExecutorConfig
from endomix.shards.builder import BuildSpec, build_dataset
from endomix.shards.format import ClipRecord
from endomix.shards.reader import ShardDataset, load_manifest
from endomix.shards.verify import verify_dataset
from endomix.shards.writer import ShardWriter


def produce(unit, rng, config):
    """A stand-in producer: random frames and labels drawn only from the unit's generator."""
    if unit["id"].startswith("bad"):
        raise InputError(f"{unit['id']} cannot be read")
    n = 3
    frames = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(n)]
    pairs = np.array([[0, 1], [0, 2], [1, 2]])
    corr = [np.column_stack([rng.uniform(0, 31, (k, 1)), rng.uniform(0, 23, (k, 1)),
                             rng.uniform(0, 31, (k, 1)), rng.uniform(0, 23, (k, 1))]).astype(np.float32)
            for k in (5, 0, 7)]
    K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    poses = np.stack([np.eye(4)] * n)
    return [ClipRecord(unit["id"], config["domain"], "depth", frames, [np.ones((24, 32), bool)] * n, pairs,
                       corr, K=K, cam_from_world=poses, source=unit["id"], provenance={"u": unit["id"]})]


UNITS = [{"id": f"clip{i}"} for i in range(7)] + [{"id": "bad0"}]


def _build(out, seed=0, workers=1, encoding="png"):
    spec = BuildSpec("test", {"domain": "dom"}, seed, units_per_shard=3, encoding=encoding)
    return build_dataset(out, UNITS, produce, {"domain": "dom"}, spec, ExecutorConfig(workers=workers))


def test_build_read_back_and_failures(tmp_path):
    man = _build(tmp_path / "d")
    assert man["totals"] == {"clips": 7, "frames": 21, "pairs": 21, "correspondences": 7 * 12}
    assert [f["unit"] for f in man["failures"]] == ["bad0"]
    assert "cannot be read" in man["failures"][0]["reason"]
    assert len(man["shards"]) == 3
    ds = ShardDataset(tmp_path / "d")
    assert len(ds) == 21
    assert ds.pair_num_corr.tolist() == [5, 0, 7] * 7
    p = ds[2]
    assert p.image_s.shape == (24, 32, 3) and p.image_s.dtype == np.uint8
    assert p.corr.dtype == np.float32 and p.corr.shape == (7, 4)
    assert p.frames == (1, 2) and p.domain == "dom" and p.label_type == "depth"
    np.testing.assert_allclose(p.K_s[0, 2], 15.5)
    # Exactly what the producer made for unit 0 (its own generator), read back losslessly (PNG).
    from endomix.shards.builder import unit_rng

    ref = produce(UNITS[0], unit_rng(0, 0), {"domain": "dom"})[0]
    np.testing.assert_array_equal(p.image_t, ref.frames[2])
    np.testing.assert_array_equal(p.corr, ref.correspondences[2])
    assert verify_dataset(tmp_path / "d") == []


def test_same_seed_same_bytes_and_resume_after_kill(tmp_path):
    a = _build(tmp_path / "a")
    b = _build(tmp_path / "b", workers=2)
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]
    c = _build(tmp_path / "c", seed=1)
    assert [s["sha256"] for s in a["shards"]] != [s["sha256"] for s in c["shards"]]
    # A killed build: one shard finished, one half-written temp file, no manifest.
    d = tmp_path / "d"
    _build(d)
    (d / "manifest.json").unlink()
    (d / "shard-00001.h5").rename(d / "shard-00001.h5.tmp")
    (d / "shard-00002.h5").unlink()
    with pytest.raises(InputError, match="not an EndoMix dataset"):
        ShardDataset(d)
    resumed = _build(d)
    assert [s["sha256"] for s in resumed["shards"]] == [s["sha256"] for s in a["shards"]]


def test_incomplete_shard_is_never_read_as_valid(tmp_path):
    path = tmp_path / "s.h5"
    rec = produce({"id": "c"}, np.random.default_rng(0), {"domain": "d"})[0]
    with pytest.raises(RuntimeError):
        with ShardWriter(path) as w:
            w.add_clip(rec)
            raise RuntimeError("crash mid-write")
    assert not path.exists() and not path.with_name("s.h5.tmp").exists()


def test_refuses_to_mix_builds(tmp_path):
    _build(tmp_path / "d")
    with pytest.raises(InputError, match="different inputs or settings"):
        _build(tmp_path / "d", seed=5)


def test_verify_detects_corruption_and_bad_dtypes(tmp_path):
    _build(tmp_path / "d")
    shard = tmp_path / "d" / "shard-00000.h5"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    probs = verify_dataset(tmp_path / "d")
    assert any("checksum" in p for p in probs)
    assert verify_dataset(tmp_path / "nope") and "not an EndoMix dataset" in verify_dataset(tmp_path / "nope")[0]


def test_verify_flags_out_of_image_labels(tmp_path):
    _build(tmp_path / "d")
    shard = tmp_path / "d" / "shard-00001.h5"
    with h5py.File(shard, "r+") as f:
        g = f["clips"][list(f["clips"])[0]]
        c = g["corr"][()]
        c[0, 0] = 1000.0
        g["corr"][...] = c
    _reseal(tmp_path / "d", shard)
    assert any("outside the image" in p for p in verify_dataset(tmp_path / "d"))


def _reseal(ds, shard):
    """Record an edited shard's new checksum in the manifest, as a careless tool would."""
    from endomix.shards.builder import sha256_file

    man = load_manifest(ds)
    for s in man["shards"]:
        if s["file"] == shard.name:
            s["sha256"], s["bytes"] = sha256_file(shard), shard.stat().st_size
    (ds / "manifest.json").write_text(json.dumps(man))


def _flip_label_byte(shard):
    """Change one stored coordinate in place (the shard still opens and reads)."""
    with h5py.File(shard, "r+") as f:
        g = f["clips"][list(f["clips"])[0]]
        c = g["corr"][()]
        c[0, 1] += 3.85
        g["corr"][...] = c


def test_rerun_rebuilds_a_corrupted_shard_instead_of_laundering_it(tmp_path):
    man = _build(tmp_path / "d")
    good = [s["sha256"] for s in man["shards"]]
    shard = tmp_path / "d" / "shard-00001.h5"
    _flip_label_byte(shard)
    assert verify_dataset(tmp_path / "d")  # caught by the checksum
    man2 = _build(tmp_path / "d")  # the same command again
    assert [s["sha256"] for s in man2["shards"]] == good
    assert verify_dataset(tmp_path / "d") == []
    # A killed build (no manifest yet) trusts a kept shard only by the checksum recorded when it was written.
    (tmp_path / "d" / "manifest.json").unlink()
    _flip_label_byte(shard)
    man3 = _build(tmp_path / "d")
    assert [s["sha256"] for s in man3["shards"]] == good


def test_deep_verify_decodes_frames_and_checks_label_arrays(tmp_path):
    _build(tmp_path / "d")
    shard = tmp_path / "d" / "shard-00000.h5"
    with h5py.File(shard, "r+") as f:
        g = f["clips"]["clip1"]
        buf = g["frames"][1].copy()
        buf[40:] = 7  # keeps the PNG signature, breaks the image data
        g["frames"][1] = buf
        T = g["cam_from_world"][()]
        T[2, 0, 0] = 3.0
        g["cam_from_world"][...] = T
    _reseal(tmp_path / "d", shard)
    assert verify_dataset(tmp_path / "d") == []  # the fast default trusts a consistent manifest
    probs = verify_dataset(tmp_path / "d", decode=True)
    assert "shard-00000.h5:clip1: frame 1 does not decode" in probs
    assert "shard-00000.h5:clip1: cam_from_world is not a rigid transform" in probs
    from typer.testing import CliRunner

    from endomix.cli import app

    res = CliRunner().invoke(app, ["verify", str(tmp_path / "d"), "--deep"])
    assert res.exit_code == 2 and "frame 1 does not decode" in res.output


@pytest.mark.parametrize("encoding", ["jpeg", "raw"])
def test_reader_gives_what_h5py_slicing_and_the_bgr_decode_gave(tmp_path, encoding):
    import cv2

    from endomix.shards.reader import decode_frame

    _build(tmp_path / "d", encoding=encoding)
    ds = ShardDataset(tmp_path / "d")
    with h5py.File(tmp_path / "d" / "shard-00000.h5", "r") as f:
        g = f["clips"]["clip1"]
        for i, (s, t) in enumerate(g["pairs"][()]):
            p = ds[3 + i]  # clip1's pairs follow clip0's three
            assert p.clip_id == "clip1" and p.frames == (s, t)
            for img, k in ((p.image_s, s), (p.image_t, t)):
                ref = g["frames"][k]
                if encoding == "jpeg":  # the path before: BGR decode, then BGR->RGB
                    ref = cv2.cvtColor(cv2.imdecode(ref, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                assert img.dtype == np.uint8 and img.flags.writeable
                np.testing.assert_array_equal(img, ref)
            np.testing.assert_array_equal(p.mask_t, g["fov_masks"][t].astype(bool))
            assert p.mask_t.dtype == bool
        buf = g["frames"][0]
    if encoding == "jpeg":
        with pytest.raises(InputError, match="could not be decoded; run `endomix verify --deep`"):
            decode_frame(buf[: len(buf) // 3])  # truncated JPEG


def test_readers_refuse_a_shard_that_differs_from_its_manifest(tmp_path):
    from typer.testing import CliRunner

    from endomix.cli import app
    from endomix.report.stats import dataset_stats

    _build(tmp_path / "d")
    assert len(ShardDataset(tmp_path / "d")) == 21
    _flip_label_byte(tmp_path / "d" / "shard-00002.h5")
    with pytest.raises(InputError, match="shard-00002.h5 differs from the SHA-256 in its manifest"):
        ShardDataset(tmp_path / "d")
    with pytest.raises(InputError, match="differs from the SHA-256"):
        dataset_stats([tmp_path / "d"])
    res = CliRunner().invoke(app, ["stats", str(tmp_path / "d")])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
    from pathlib import Path

    recipe = Path(__file__).resolve().parents[1] / "pipelines" / "train_demo.toml"
    for args in (["train", "--config", str(recipe), "--data", str(tmp_path / "d"), "--out", str(tmp_path / "run"),
                  "-q"],
                 ["eval", "--random-preset", "tiny", "--data", str(tmp_path / "d"), "--size", "64", "-q"]):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 2 and "differs from the SHA-256" in res.output, (args[0], res.output)
        assert res.output.strip().splitlines()[-1].startswith("error: ") and "Traceback" not in res.output
    (tmp_path / "d" / "shard-00002.h5").unlink()
    with pytest.raises(InputError, match="listed in the manifest but missing"):
        ShardDataset(tmp_path / "d")


def test_manifest_problems_are_one_line_errors(tmp_path):
    _build(tmp_path / "d")
    path = tmp_path / "d" / "manifest.json"
    text = path.read_bytes()
    path.write_bytes(text[:20] + b"\xff" + text[21:])
    with pytest.raises(InputError, match="not UTF-8"):
        load_manifest(tmp_path / "d")
    path.write_text(json.dumps({"schema": "someone.else", "schema_version": 7}))
    with pytest.raises(InputError, match="not an EndoMix dataset manifest"):
        load_manifest(tmp_path / "d")
    assert "newer" not in verify_dataset(tmp_path / "d")[0]


def test_an_empty_build_never_verifies(tmp_path):
    spec = BuildSpec("test", {"domain": "dom"}, 0, units_per_shard=3)
    man = build_dataset(tmp_path / "e", [{"id": "bad1"}, {"id": "bad2"}], produce, {"domain": "dom"}, spec)
    assert man["totals"]["pairs"] == 0 and len(man["failures"]) == 2
    assert verify_dataset(tmp_path / "e") == [
        "holds no pairs: the build produced nothing (2 input(s) failed; see the manifest's failures) and must "
        "not be used"]


def test_a_second_writer_is_refused_with_one_line(tmp_path):
    from endomix.locking import output_lock

    with output_lock(tmp_path / "d"):
        with pytest.raises(InputError, match=r"being written by another endomix process \(pid \d+\)"):
            _build(tmp_path / "d")
    assert _build(tmp_path / "d")["totals"]["clips"] == 7  # the lock goes with its holder


class _Torchable(torch.utils.data.Dataset):
    def __init__(self, ds):
        self.ds = ds

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        p = self.ds[i]
        return torch.from_numpy(p.image_s.astype(np.int64).sum(axis=(0, 1))), len(p.corr)


def test_reader_is_safe_in_dataloader_workers(tmp_path):
    _build(tmp_path / "d", encoding="jpeg")
    ds = ShardDataset(tmp_path / "d")
    ds[0]  # open handles in the parent first: workers must not reuse them
    serial = [(_Torchable(ds)[i][0], _Torchable(ds)[i][1]) for i in range(len(ds))]
    loader = DataLoader(_Torchable(ds), batch_size=4, num_workers=2,
                        multiprocessing_context=mp.get_context("fork"))
    got_sums = torch.cat([b[0] for b in loader])
    got_n = torch.cat([b[1] for b in loader])
    assert torch.equal(got_sums, torch.stack([s[0] for s in serial]))
    assert got_n.tolist() == [s[1] for s in serial]


def _prepare(marks, j):
    """A prepare stage that leaves a mark; job 3's fails (its job must run anyway)."""
    (marks / f"prep{j}").write_text("")
    if j == 3:
        raise RuntimeError("side stage broke")


def _job(marks, i):
    """The job: its prepare is done; returns the highest prepare started so far."""
    assert (marks / f"prep{i}").exists()
    return i, max(int(p.name[4:]) for p in marks.glob("prep*"))


def test_pipelined_runs_each_job_after_its_prepare_and_at_most_workers_minus_one_ahead(tmp_path):
    from endomix.executors import run_pipelined

    for workers in (2, 3):
        marks = tmp_path / f"w{workers}"
        marks.mkdir()
        got = run_pipelined(_prepare, [(marks, j) for j in range(6)], _job, [(marks, i) for i in range(6)],
                            ExecutorConfig(workers=workers, pipeline=True))
        assert [i for i, _ in got] == list(range(6))  # in order, prepare failure of job 3 tolerated
        assert all(i <= seen <= i + workers - 1 for i, seen in got)  # bounded look-ahead
    with pytest.raises(InputError, match="--pipeline needs --executor local and --workers 2 or more"):
        ExecutorConfig(workers=1, pipeline=True)
    with pytest.raises(InputError, match="--pipeline needs"):
        ExecutorConfig(kind="ray", workers=2, pipeline=True)


def test_domain_filter(tmp_path):
    _build(tmp_path / "d")
    assert len(ShardDataset(tmp_path / "d", domains=["other"])) == 0
    assert ShardDataset(tmp_path / "d").domains == ["dom"]


def test_disk_full_is_one_line_leaves_no_tmp_and_resumes_byte_identical(tmp_path, monkeypatch, capsys):
    import errno

    import typer

    import endomix.shards.writer as W
    from endomix.cli.common import run

    good = [s["sha256"] for s in _build(tmp_path / "ref")["shards"]]
    out = tmp_path / "d"
    # 1) Too little room for the next clip: refused before HDF5 writes anything (run() = the CLI boundary).
    real_usage = W.shutil.disk_usage
    monkeypatch.setattr(W.shutil, "disk_usage", lambda p: real_usage(p)._replace(free=50_000))
    capsys.readouterr()  # what the reference build logged (through handlers earlier CLI tests left) is not ours
    with pytest.raises(typer.Exit) as ex:
        run(lambda: _build(out))
    err = capsys.readouterr().err.strip().splitlines()
    assert ex.value.exit_code == 2 and len(err) == 1
    assert err[0].startswith(f"error: no space left on {W.mount_point(out)} (needed about ")
    assert " MB, 0.0 MB free)" in err[0]
    monkeypatch.undo()
    # 2) The disk fills during a write (ENOSPC from HDF5) in the second shard.
    real_create = W.h5py.Group.create_dataset
    calls = {"corr": 0}

    def create(self, name, *a, **kw):
        if name == "corr":
            calls["corr"] += 1
            if calls["corr"] == 4:
                raise OSError(errno.ENOSPC, "Can't write data (file write failed: errno = 28)")
        return real_create(self, name, *a, **kw)

    monkeypatch.setattr(W.h5py.Group, "create_dataset", create)
    with pytest.raises(W.DiskFullError, match=r"^no space left on .* \(needed about [\d.]+ MB"):
        _build(out)
    assert sorted(p.name for p in out.glob("shard-*")) == ["shard-00000.h5"]  # no .tmp, no half shard
    assert not (out / "manifest.json").exists()
    monkeypatch.undo()
    # 3) Room again: the same command resumes and writes the bytes of an uninterrupted build.
    assert [s["sha256"] for s in _build(out)["shards"]] == good


def test_camera_model_and_distortion_next_to_K_and_version_1_still_reads(tmp_path):
    rec = produce({"id": "cam"}, np.random.default_rng(0), {"domain": "d"})[0]
    rec.camera_model, rec.distortion = "OPENCV", np.array([-0.31, 0.12, 1e-3, -2e-3])
    with ShardWriter(tmp_path / "s.h5") as w:
        w.add_clip(rec)
    with h5py.File(tmp_path / "s.h5") as f:  # what a plain-h5py user sees
        g = f["clips"]["cam"]
        assert f.attrs["schema_version"] == 2 and g.attrs["camera_model"] == "OPENCV"
        assert g["distortion"].shape == (3, 4) and g["distortion"].dtype == np.float64
        np.testing.assert_array_equal(g["distortion"][2], [-0.31, 0.12, 1e-3, -2e-3])
        assert json.loads(g.attrs["provenance"]) == {"u": "cam"}  # JSON-string attributes decode
    # Through a dataset: PairSample carries them; a version 1 shard (no camera datasets) reads as before.
    spec = BuildSpec("test", {"domain": "dom"}, 0, units_per_shard=3)
    build_dataset(tmp_path / "d", UNITS[:3], produce, {"domain": "dom"}, spec)
    shard = tmp_path / "d" / "shard-00000.h5"
    with h5py.File(shard, "r+") as f:
        f.attrs["schema_version"] = 1
    _reseal(tmp_path / "d", shard)
    p = ShardDataset(tmp_path / "d")[0]
    assert p.camera_model == "" and p.dist_s is None and p.K_s is not None
    assert verify_dataset(tmp_path / "d", decode=True) == []
    with h5py.File(shard, "r+") as f:
        f.attrs["schema_version"] = 3
    _reseal(tmp_path / "d", shard)
    with pytest.raises(InputError, match="shard schema version 3; this EndoMix reads versions 1, 2"):
        ShardDataset(tmp_path / "d")
    with pytest.raises(InputError, match="distortion needs its camera_model"):
        ClipRecord("x", "d", "sfm", rec.frames, rec.fov_masks, rec.pairs, rec.correspondences,
                   distortion=np.zeros(1)).validate()
