"""Hostile input and full disks (issue 22): decompression bombs, manifest path traversal, write errors,
non-finite numbers, locks, and inputs that used to end in "unexpected X" or in a false success.

Commands run in child processes where memory or the file-size limit is measured, in process
(CliRunner) otherwise.
"""

from __future__ import annotations

import os
import re
import struct
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from endomix.cli import app
from endomix.errors import InputError

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------------


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def bomb_png(path: Path, side: int = 20000) -> Path:
    """A valid all-black ``side x side`` 8-bit gray PNG of a few hundred KB, written without ever holding
    the image: one deflate block of 100 zero rows, repeated (a full flush makes each repeat identical)."""
    rows = 100
    assert side % rows == 0
    co = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = co.compress(bytes((side + 1) * rows)) + co.flush(zlib.Z_FULL_FLUSH)
    n = side * (side + 1)
    adler = (n % 65521) << 16 | 1  # every byte is zero: a = 1, b = n
    body = b"\x78\xda" + block * (side // rows) + b"\x03\x00" + struct.pack(">I", adler)
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", body)
                     + _png_chunk(b"IEND", b""))
    return path


# Sets the file-size limit (with SIGXFSZ ignored, so a write past it fails with EFBIG instead of
# killing the process), changes to the working folder, then runs ``python -m endomix ARGS`` in a
# grandchild forked from this small process and writes its peak RSS (KB) and CPU seconds to argv[3].
# Linux carries a process's peak RSS across exec from the memory it had before: a child spawned by a
# large pytest process would report pytest's size, a grandchild forked here reports its own.
_CHILD = """
import os, resource, signal, sys
fsize, cwd, report = int(sys.argv[1]), sys.argv[2], sys.argv[3]
if fsize >= 0:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
os.chdir(cwd)
pid = os.fork()
if pid == 0:
    os.execv(sys.executable, [sys.executable, "-m", "endomix", *sys.argv[4:]])
_, status, ru = os.wait4(pid, 0)
with open(report, "w") as f:
    f.write(f"{ru.ru_maxrss} {ru.ru_utime + ru.ru_stime}")
code = os.waitstatus_to_exitcode(status)
os._exit(code if code >= 0 else 128 - code)
"""


def run_measured(args: list[str], cwd: Path, fsize: int = -1, timeout: float = 120) -> tuple[int, str, float, float]:
    """``python -m endomix ARGS`` in a child: (rc, output, its peak RSS in MB, its CPU seconds).

    ``fsize`` >= 0 limits every file the child writes to that many bytes (RLIMIT_FSIZE).
    """
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    out_path = cwd.parent / f".out-{cwd.name}-{time.monotonic_ns()}"
    with open(out_path, "wb") as fo:
        report = cwd.parent / f".rusage-{cwd.name}-{time.monotonic_ns()}"
        pid = os.posix_spawn(sys.executable, [sys.executable, "-c", _CHILD, str(fsize), str(cwd), str(report),
                                              *args], env,
                             file_actions=[(os.POSIX_SPAWN_DUP2, fo.fileno(), 1),
                                           (os.POSIX_SPAWN_DUP2, fo.fileno(), 2)])
    t0 = time.monotonic()
    # wait4 on this child alone: RUSAGE_CHILDREN would mix in every earlier child of the test process.
    while True:
        wpid, status, ru = os.wait4(pid, os.WNOHANG)
        if wpid:
            break
        if time.monotonic() - t0 > timeout:
            os.kill(pid, 9)
            os.wait4(pid, 0)
            raise AssertionError(f"endomix {args[0]} ran over {timeout} s: {out_path.read_text(errors='replace')}")
        time.sleep(0.02)
    out = out_path.read_text(errors="replace")
    out_path.unlink()
    maxrss_kb, cpu = (float(x) for x in report.read_text().split())
    report.unlink()
    return os.waitstatus_to_exitcode(status), out, maxrss_kb / 1024, cpu


def error_lines(output: str) -> list[str]:
    return [ln for ln in output.splitlines() if ln.startswith("error:")]


# --------------------------------------------------------------------------------------------------
# 1. Decompression bombs
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bombs(tmp_path_factory, shared_data):
    """A folder with a bomb beside a good frame, a folder of three bombs, and a generic depth layout of bombs."""
    root = tmp_path_factory.mktemp("bombs")
    good = sorted((shared_data / "bladder-cystoscopy").glob("*.png"))[0]
    mixed = root / "mixed"
    mixed.mkdir()
    bomb = bomb_png(mixed / "bomb.png")
    (mixed / "good.png").write_bytes(good.read_bytes())
    three = root / "three"
    three.mkdir()
    for i in range(3):
        (three / f"{i:04d}.png").write_bytes(bomb.read_bytes())
    gen = root / "generic"
    (gen / "frames").mkdir(parents=True)
    for i in range(2):
        (gen / "frames" / f"{i:06d}.png").write_bytes(bomb.read_bytes())
    np.save(gen / "depth.npy", np.ones((2, 4, 4), np.float32))
    np.save(gen / "cam_from_world.npy", np.tile(np.eye(4), (2, 1, 1)))
    (gen / "K.txt").write_text("100 0 2 0 100 2 0 0 1\n")
    return {"root": root, "bomb": bomb, "good": mixed / "good.png", "mixed": mixed, "three": three, "generic": gen}


def test_bomb_png_is_a_real_bomb(tmp_path):
    """The generator writes a valid PNG: a small one decodes to the black image it claims."""
    small = bomb_png(tmp_path / "small.png", side=300)
    img = cv2.imread(str(small), cv2.IMREAD_UNCHANGED)
    assert img.shape == (300, 300) and img.max() == 0
    big = bomb_png(tmp_path / "big.png")
    assert big.stat().st_size < 2_000_000


def test_header_sizes_without_decoding(tmp_path):
    from endomix.imagefiles import header_size

    img = np.zeros((30, 40, 3), np.uint8)
    for ext in (".png", ".jpg", ".bmp", ".tif"):
        ok, buf = cv2.imencode(ext, img)
        assert ok and header_size(buf) == (40, 30), ext
    assert header_size(bomb_png(tmp_path / "b.png").read_bytes()) == (20000, 20000)
    assert header_size(b"not an image") is None


def test_pixel_budget_and_its_flag(tmp_path, monkeypatch):
    from endomix.imagefiles import MAX_MPX_ENV, imread

    p = tmp_path / "f.png"
    cv2.imwrite(str(p), np.zeros((1000, 1200), np.uint8))
    assert imread(p).shape == (1000, 1200)
    monkeypatch.setenv(MAX_MPX_ENV, "1")
    with pytest.raises(InputError, match=r"^frame .*f.png is 1200x1000 \(1 Mpx\); the limit is 1 Mpx \(--max-pixels\)"):
        imread(p)
    monkeypatch.delenv(MAX_MPX_ENV)
    bomb = bomb_png(tmp_path / "bomb.png")
    t0 = time.monotonic()
    with pytest.raises(InputError, match=r"is 20000x20000 \(400 Mpx\); the limit is 40 Mpx"):
        imread(bomb)
    assert time.monotonic() - t0 < 2
    # The root flag raises the budget for the command (and its workers, through the environment).
    res = CliRunner().invoke(app, ["--max-pixels", "0.5", "match", str(p), str(p)])
    assert res.exit_code == 2 and "the limit is 0.5 Mpx" in res.output
    os.environ.pop(MAX_MPX_ENV, None)


@pytest.mark.parametrize("case", ["build-synthetic", "match", "match-sequence", "clip", "build-sfm",
                                  "build-depth"])
def test_bomb_is_refused_fast_and_small(bombs, case, tmp_path):
    """In every command that reads images: one line naming the frame, rc 2, under 200 MB and a few CPU s."""
    b = bombs
    args = {
        "build-synthetic": ["build-synthetic", str(b["mixed"]), "--out", str(tmp_path / "x"), "--size", "128"],
        "match": ["match", str(b["bomb"]), str(b["good"]), "--out", str(tmp_path / "m.npz")],
        "match-sequence": ["match", "--sequence", str(b["mixed"]), "--out", str(tmp_path / "mm")],
        "clip": ["clip", str(b["three"]), "--out", str(tmp_path / "c")],
        "build-sfm": ["build-sfm", str(b["three"]), "--out", str(tmp_path / "s")],
        "build-depth": ["build-depth", str(b["generic"]), "--format", "generic", "--out", str(tmp_path / "d")],
    }[case]
    rc, out, rss, cpu = run_measured(args, tmp_path)
    assert rc == 2, out
    errs = error_lines(out)
    assert len(errs) == 1 and "is 20000x20000 (400 Mpx); the limit is 40 Mpx (--max-pixels)" in errs[0], out
    assert "Traceback" not in out
    assert rss < 200, f"{case}: {rss:.0f} MB"
    # CPU time, not wall time: the machine may be shared; the child's imports are most of it.
    assert cpu < 4, f"{case}: {cpu:.1f} CPU s"


def test_fov_of_a_large_frame_is_found_on_a_small_copy(monkeypatch):
    """A frame over 2048 px is analysed at 1024 px; the mask comes back at full size and agrees."""
    from endomix.labels import sources

    h, w = 2400, 3200
    yy, xx = np.mgrid[0:h, 0:w]
    disk = (xx - w / 2) ** 2 + (yy - h / 2) ** 2 < (0.45 * h) ** 2
    rng = np.random.default_rng(0)
    img = np.zeros((h, w, 3), np.uint8)
    img[disk] = rng.integers(80, 200, (int(disk.sum()), 3), dtype=np.uint8)
    seen = []
    real = sources.detect_fov
    monkeypatch.setattr(sources, "detect_fov", lambda f, *a, **k: seen.append(f.shape) or real(f, *a, **k))
    mask = sources.estimate_fov_mask(img)
    assert seen == [(1, 768, 1024, 3)]
    assert mask.shape == (h, w) and (mask != disk).mean() < 0.002


# --------------------------------------------------------------------------------------------------
# 5 (build-synthetic and match). False successes on bad frames
# --------------------------------------------------------------------------------------------------


def test_build_synthetic_unreadable_image_given_explicitly_is_a_failure(bladder_frames, tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    res = CliRunner().invoke(app, ["build-synthetic", str(bladder_frames[0]), str(bad), "--out",
                                   str(tmp_path / "o"), "--size", "64", "--pairs-per-image", "1", "-q"])
    assert res.exit_code == 2, res.output
    errs = error_lines(res.output)
    assert len(errs) == 1 and "1 source frame(s) failed" in errs[0] and "cannot read image" in errs[0]


def test_build_synthetic_refuses_black_1x1_frames(tmp_path):
    src = tmp_path / "tiny"
    src.mkdir()
    for i in range(3):
        cv2.imwrite(str(src / f"{i}.png"), np.zeros((1, 1, 3), np.uint8))
    res = CliRunner().invoke(app, ["build-synthetic", str(src), "--out", str(tmp_path / "o"), "--size", "64",
                                   "-q"])
    assert res.exit_code == 2, res.output
    assert "no pairs were produced" in res.output and "needs at least 16 px a side" in res.output
    flat = tmp_path / "flat"
    flat.mkdir()
    cv2.imwrite(str(flat / "0.png"), np.full((64, 64, 3), 90, np.uint8))
    res = CliRunner().invoke(app, ["build-synthetic", str(flat), "--out", str(tmp_path / "o2"), "--size", "64",
                                   "-q"])
    assert res.exit_code == 2 and "blank" in res.output, res.output


def test_match_sequence_refuses_a_symlink_loop(bladder_frames, tmp_path):
    from matcher.inference.images import sequence_images

    seq = tmp_path / "seq"
    seq.mkdir()
    for i, p in enumerate(bladder_frames[:3]):
        (seq / f"{i:04d}.png").write_bytes(p.read_bytes())
    loop = seq / "0001a.png"
    loop.symlink_to(loop)
    with pytest.raises(InputError, match="0001a.png in --sequence is not a readable file"):
        sequence_images(seq)
    loop.unlink()
    assert len(sequence_images(seq)) == 3


# --------------------------------------------------------------------------------------------------
# 2. Manifest path traversal
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    from tests.test_shards import _build

    root = tmp_path_factory.mktemp("ds")
    _build(root / "d")
    return root / "d"


def _hostile_copy(src: Path, dst: Path, how: str) -> Path:
    """A copy of a dataset whose shards[0] points outside it: an outside file, by '..', absolute or symlink."""
    import json
    import shutil

    shutil.copytree(src, dst)
    evil = dst.parent / "evil.h5"
    shutil.copy(dst / "shard-00000.h5", evil)  # a valid shard, so only the path can give it away
    man = json.loads((dst / "manifest.json").read_text())
    if how == "traversal":
        man["shards"][0]["file"] = "../evil.h5"
    elif how == "deep-traversal":
        (dst / "sub").mkdir()
        man["shards"][0]["file"] = "sub/../../evil.h5"
    elif how == "absolute":
        man["shards"][0]["file"] = str(evil)
    else:
        (dst / "shard-00000.h5").unlink()
        (dst / "shard-00000.h5").symlink_to(evil)
    (dst / "manifest.json").write_text(json.dumps(man))
    return dst


@pytest.mark.parametrize("how", ["traversal", "deep-traversal", "absolute", "symlink-out"])
def test_manifest_entries_must_stay_inside_the_dataset(small_dataset, tmp_path, how):
    from endomix.report.audit import iter_clips
    from endomix.report.stats import dataset_stats
    from endomix.shards.reader import ShardDataset, check_checksums, load_manifest
    from endomix.shards.verify import verify_dataset

    d = _hostile_copy(small_dataset, tmp_path / "d", how)
    msg = r"shards\[0\].* (is not a plain file name inside the dataset folder|is a symlink that leaves)"
    for reader in (load_manifest, check_checksums, ShardDataset, lambda p: dataset_stats([p]),
                   lambda p: list(iter_clips(p))):
        with pytest.raises(InputError, match=msg):
            reader(d)
    problems = verify_dataset(d)
    assert len(problems) == 1 and "shards[0]" in problems[0]
    runner = CliRunner()
    for args in (["verify", str(d)], ["stats", str(d)]):
        res = runner.invoke(app, args)
        assert res.exit_code != 0 and "shards[0]" in res.output and "Traceback" not in res.output, (args, res.output)


def test_train_refuses_a_manifest_that_leaves_its_folder(small_dataset, tmp_path):
    d = _hostile_copy(small_dataset, tmp_path / "d", "traversal")
    recipe = REPO / "pipelines" / "train_demo.toml"
    res = CliRunner().invoke(app, ["train", "--config", str(recipe), "--data", str(d), "--out",
                                   str(tmp_path / "run"), "-q"])
    assert res.exit_code == 2 and "is not a plain file name inside the dataset folder" in res.output, res.output
    assert not (tmp_path / "run" / "last.pt").exists()


def test_a_symlink_inside_the_folder_is_fine(small_dataset, tmp_path):
    import shutil

    from endomix.shards.reader import ShardDataset

    d = tmp_path / "d"
    shutil.copytree(small_dataset, d)
    (d / "real.bin").write_bytes((d / "shard-00000.h5").read_bytes())
    (d / "shard-00000.h5").unlink()
    (d / "shard-00000.h5").symlink_to("real.bin")
    assert len(ShardDataset(d)) == 21


# --------------------------------------------------------------------------------------------------
# 4. Non-finite numbers and unknown tables
# --------------------------------------------------------------------------------------------------


def _train_recipe(tmp_path: Path, line: str) -> Path:
    import re

    text = (REPO / "pipelines" / "train_demo.toml").read_text()
    key = line.split("=")[0].strip()
    p = tmp_path / "t.toml"
    head, sep, stages = text.partition("[[stages]]")
    if re.search(rf"^{key}\s*=", stages, flags=re.M):
        stages = re.sub(rf"^{key}\s*=.*$", line, stages, count=1, flags=re.M)
    else:
        stages = "\n" + line + stages
    p.write_text(head + sep + stages)
    return p


@pytest.mark.parametrize("line, msg", [
    ("weight_decay = inf", "'stages.weight_decay' must be a finite number, got inf"),
    ("lr = nan", "'stages.lr' must be a finite number, got nan"),
    ("lr = 1e300", "lr must be in (0, 1]"),
    ("grad_clip = -1.0", "grad_clip must be >= 0"),
])
def test_train_recipe_numbers_must_be_finite_and_in_range(tmp_path, line, msg):
    from matcher.train.config import load_train_config

    recipe = _train_recipe(tmp_path, line)
    with pytest.raises(InputError) as exc:
        load_train_config(recipe)
    assert msg in str(exc.value)


@pytest.mark.parametrize("line, msg", [
    ("labels.affine_check_px = nan", "'labels.affine_check_px' must be a finite number, got nan"),
    ("labels.occlusion.min_count = -2", "labels.occlusion.min_count must be >= 1, got -2"),
    ("labels.ransac_confidence = inf", "must be a finite number, got inf"),
    ("matching.sift.ratio = 0.0", "matching.sift.ratio must be > 0 and <= 1"),
    ("sift_ratio = 0.5", "sfm config: 'sift_ratio' moved to [build_sfm.matching.sift] ratio"),
])
def test_sfm_recipe_numbers_must_be_finite_and_in_range(tmp_path, line, msg):
    from endomix.config import load_config
    from endomix.labels.sfm.config import SfmConfig

    p = tmp_path / "s.toml"
    p.write_text(f"[build_sfm]\n{line}\n")
    with pytest.raises(InputError) as exc:
        load_config(SfmConfig, p, section="build_sfm")
    assert msg in str(exc.value)


def test_misspelled_table_and_non_utf8_recipe_are_refused(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[build_sfm.labels]\nmax_gap = 10\n[build_sfmm]\nmax_gap = 5\n")
    res = CliRunner().invoke(app, ["build-sfm", str(tmp_path / "nothing"), "--out", str(tmp_path / "o"),
                                   "--config", str(p)])
    assert res.exit_code == 2 and error_lines(res.output) == [
        f"error: config file {p} has an unknown table or key [build_sfmm]; known tables: build_depth, build_sfm, "
        "build_synthetic, clip, eval, match, mix, simulate, sources (a misspelling?)"], res.output
    p.write_bytes(b"[build_synthetic]\ndomain = \"caf\xe9\"\n")
    res = CliRunner().invoke(app, ["build-synthetic", str(tmp_path), "--out", str(tmp_path / "o"), "--config", str(p)])
    assert res.exit_code == 2 and "is not UTF-8 text (bad byte at offset" in res.output, res.output
    assert "unexpected" not in res.output


@pytest.mark.parametrize("flag, value", [("--rotation", "nan"), ("--translation", "inf"), ("--scale", "-inf")])
def test_non_finite_flags_are_refused_before_any_output(bladder_frames, tmp_path, flag, value):
    out = tmp_path / "o"
    res = CliRunner().invoke(app, ["build-synthetic", str(bladder_frames[0]), "--out", str(out), "--size", "64",
                                   flag, value])
    assert res.exit_code == 2, res.output
    assert len(error_lines(res.output)) == 1 and "must be a finite number" in res.output
    assert not out.exists()


def test_inf_is_allowed_only_where_a_field_says_so():
    import dataclasses

    from endomix.config import from_dict

    @dataclasses.dataclass(frozen=True)
    class C:
        a: float = 1.0
        b: float = dataclasses.field(default=1.0, metadata={"allow_inf": True})
        c: tuple[float, ...] = ()

    assert from_dict(C, {"b": float("inf")}).b == float("inf")
    for bad in ({"a": float("inf")}, {"b": float("nan")}, {"c": [1.0, float("nan")]}, {"a": 10**400}):
        with pytest.raises(InputError):
            from_dict(C, bad)


# --------------------------------------------------------------------------------------------------
# 3. Write errors: a file-size limit (RLIMIT_FSIZE) in a child process
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim6(tmp_path_factory):
    """A 6-frame 64 px simulated clip (generic layout), written without any limit."""
    root = tmp_path_factory.mktemp("sim6")
    rc, out, _, _ = run_measured(["simulate", "--out", str(root / "sim"), "--frames", "6", "--size", "64",
                                  "--no-video", "-q"], root)
    assert rc == 0, out
    return root / "sim"


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if ".tmp" in p.name or ".old-" in p.name)


@pytest.mark.parametrize("case", ["simulate", "build-synthetic", "build-depth", "clip", "build-sfm"])
def test_write_error_is_one_line_and_leaves_no_temporary_file(sim6, tmp_path, case):
    out = tmp_path / "out"
    args = {
        "simulate": ["simulate", "--out", str(out), "--frames", "6", "--size", "64", "--no-video"],
        "build-synthetic": ["build-synthetic", str(sim6 / "frames"), "--out", str(out), "--size", "64",
                            "--images-per-shard", "2"],
        "build-depth": ["build-depth", str(sim6), "--format", "generic", "--out", str(out)],
        "clip": ["clip", str(sim6 / "frames"), "--out", str(out), "--seconds", "0.1", "--source-fps", "30"],
        "build-sfm": ["build-sfm", str(sim6 / "frames"), "--out", str(out), "--matcher", "sift"],
    }[case]
    # Over the first small files (locks, recipes), under the first frame or shard.
    rc, text, _, _ = run_measured([*args, "-q"], tmp_path, fsize=2_000 if case == "clip" else 20_000)
    assert rc == 2, text
    errs = error_lines(text)
    assert len(errs) == 1 and "Traceback" not in text and "errno" not in text, text
    assert re.search(r"(cannot write in .*: a file grew past the file-size limit|no space left on).*MB free",
                     errs[0]), errs[0]
    assert _leftovers(tmp_path) == []


# --------------------------------------------------------------------------------------------------
# 5. Locks and leftovers (simulate)
# --------------------------------------------------------------------------------------------------


def test_simulate_is_locked_and_overwrite_through_a_link_leaves_nothing(tmp_path):
    from endomix.locking import output_lock
    from endomix.simulate.api import simulate
    from endomix.simulate.config import SimulateConfig

    cfg = SimulateConfig(frames=6, size=64, seed=1, video=False)
    out = tmp_path / "s"
    with output_lock(tmp_path, name=".s.lock"):  # as a running simulate holds it
        with pytest.raises(InputError, match="is being written by another endomix process"):
            simulate(out, cfg, threads=1)
    assert not out.exists()
    real = tmp_path / "real"
    simulate(real, cfg, threads=1)
    link = tmp_path / "L"
    link.symlink_to(real)
    simulate(link, cfg, overwrite=True, threads=1)
    assert link.is_symlink() and (link / "meta.json").is_file()
    assert _leftovers(tmp_path) == []
    long = tmp_path / ("x" * 248)
    simulate(long, cfg, threads=1)
    assert (long / "meta.json").is_file() and _leftovers(tmp_path) == []


# --------------------------------------------------------------------------------------------------
# 6. The remaining items of issue 22
# --------------------------------------------------------------------------------------------------


def test_build_sfm_is_refused_before_any_work_while_another_holds_its_folder(sim6, tmp_path):
    """The lock is taken first: no clipping, calibration or matching against the other run's live cache."""
    import endomix.labels.sfm.build  # noqa: F401 - imported before the clock starts
    from endomix.locking import output_lock

    out = tmp_path / "out"
    with output_lock(out):  # as a running build-sfm holds it
        t0 = time.monotonic()
        res = CliRunner().invoke(app, ["build-sfm", str(sim6 / "frames"), "--out", str(out), "--matcher", "sift"])
        took = time.monotonic() - t0
    assert res.exit_code == 2, res.output
    errs = error_lines(res.output)
    assert len(errs) == 1 and "is being written by another endomix process" in errs[0], res.output
    assert sorted(p.name for p in out.iterdir()) == [".lock"]  # no clips/, cache/, camera/ or shard
    assert "seed matcher" not in res.output and took < 3, (took, res.output)


def _evil_pickle(path: Path, marker: Path) -> Path:
    """A torch file whose unpickling would run ``touch MARKER`` (a full load would; weights_only must not)."""
    import torch

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save({"model": Evil()}, path)
    return path


@pytest.mark.parametrize("case, msg", [
    ("empty", "is empty (0 bytes"),
    ("list", "holds a list, not a state dict"),
    ("empty-dict", "holds an empty dict, not a state dict"),
    ("empty-model", "holds an empty dict in its 'model' entry, not a state dict"),
    ("text", "is not a PyTorch weights file"),
    ("random", "is not a PyTorch weights file"),
    ("code", "needs pickled code (posix.system) that a weights_only load refuses to run (it was not run)"),
])
def test_import_weights_of_a_degenerate_checkpoint_is_one_line(tmp_path, case, msg):
    import torch

    src = tmp_path / f"{case}.pt"
    marker = tmp_path / "MARKER"
    if case == "empty":
        src.write_bytes(b"")
    elif case == "text":
        src.write_text("hello, not a checkpoint\n")
    elif case == "random":
        src.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    elif case == "code":
        _evil_pickle(src, marker)
    else:
        torch.save({"list": [1, 2], "empty-dict": {}, "empty-model": {"model": {}}}[case], src)
    res = CliRunner().invoke(app, ["import-weights", str(src), "--out", str(tmp_path / "o.pt")])
    assert res.exit_code == 2, res.output
    errs = error_lines(res.output)
    assert len(errs) == 1 and msg in errs[0] and "unexpected" not in errs[0], res.output
    assert not marker.exists() and not (tmp_path / "o.pt").exists()


@pytest.mark.parametrize("case", ["random", "code", "not-loftr"])
def test_doctor_reports_a_bad_weights_file_as_unusable(tmp_path, case):
    """--weights FILE is read weights_only and loaded into its matcher; a pickle of code is never run."""
    import json

    import torch

    src = tmp_path / "w.ckpt"
    marker = tmp_path / "MARKER"
    if case == "random":
        src.write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    elif case == "code":
        _evil_pickle(src, marker)
    else:
        torch.save({"state_dict": {"a": torch.zeros(2)}}, src)  # loads, but is not LoFTR
    res = CliRunner().invoke(app, ["doctor", "--json", "--weights", str(src)])
    assert res.exit_code == 1, res.output
    rows = {c["check"]: c for c in json.loads(res.output)["checks"]}
    w = rows["loftr weights"]
    assert not w["ok"] and w["value"].startswith("unusable (explicit): ") and str(src) in w["value"], w
    assert {"random": "is not a PyTorch weights file", "code": "needs pickled code (posix.system)",
            "not-loftr": "could not be loaded"}[case] in w["value"], w
    assert not marker.exists()


@pytest.mark.parametrize("case", ["zero-pairs", "zero-shards", "empty-folder"])
def test_stats_of_an_empty_dataset_exits_non_zero(small_dataset, tmp_path, case):
    import json

    from endomix.shards.builder import BuildSpec, build_dataset
    from tests.test_shards import produce

    d = tmp_path / "e"
    if case == "empty-folder":
        d.mkdir()
    else:
        spec = BuildSpec("test", {"domain": "dom"}, 0, units_per_shard=3)
        build_dataset(d, [{"id": "bad1"}, {"id": "bad2"}], produce, {"domain": "dom"}, spec)
        if case == "zero-shards":
            man = json.loads((d / "manifest.json").read_text())
            for s in man["shards"]:
                (d / s["file"]).unlink()
            man["shards"] = []
            (d / "manifest.json").write_text(json.dumps(man))
    res = CliRunner().invoke(app, ["stats", str(d)])
    assert res.exit_code == 2, res.output
    errs = error_lines(res.output)
    want = "no manifest.json" if case == "empty-folder" else f"{d} is empty: it holds no pairs"
    assert len(errs) == 1 and want in errs[0] and "Traceback" not in res.output, res.output
    # Beside a dataset that holds pairs: its numbers are printed, and the command still fails.
    res = CliRunner().invoke(app, ["stats", str(small_dataset), str(d)])
    assert res.exit_code == 2 and "total" in res.output and "1 of 2 datasets failed" in res.output, res.output


def _nan_label_producer(unit, rng, config):
    """tests.test_shards.produce with one label value made non-finite (``config["bad"]``)."""
    import dataclasses

    from tests.test_shards import produce

    rec = produce(unit, rng, config)[0]
    H = np.tile(np.eye(3), (3, 1, 1))
    K = np.stack([rec.K] * 3)
    poses = np.array(rec.cam_from_world, dtype=np.float64)
    if config["bad"] == "homography":
        H[1, 0, 0] = np.nan
    elif config["bad"] == "K":
        K[2, 0, 0] = np.nan
    elif config["bad"] == "pose":
        poses[0, 0, 3] = np.inf
    return [dataclasses.replace(rec, label_type="synthetic", homographies=H, K=K, cam_from_world=poses)]


@pytest.mark.parametrize("bad, want", [
    ("homography", "non-finite homographies in 1 pair(s), first pair 1 (frames 0-2)"),
    ("K", "non-finite K (frame 2) in 2 pair(s), first pair 1 (frames 0-2)"),
    ("pose", "non-finite cam_from_world (frame 0) in 2 pair(s), first pair 0 (frames 0-1)"),
    ("corr", "non-finite correspondences (1) in 1 pair(s), first pair 2 (frames 1-2)"),
])
def test_verify_deep_flags_non_finite_labels_that_the_checksums_vouch_for(tmp_path, bad, want):
    import json

    import h5py

    from endomix.shards.builder import BuildSpec, build_dataset
    from endomix.shards.reader import sha256_file

    d = tmp_path / "d"
    spec = BuildSpec("test", {"domain": "dom", "bad": bad}, 0, units_per_shard=1)
    build_dataset(d, [{"id": "c0"}], _nan_label_producer, {"domain": "dom", "bad": bad}, spec)
    man = json.loads((d / "manifest.json").read_text())
    shard = d / man["shards"][0]["file"]
    if bad == "corr":  # the writer refuses non-finite correspondences: edit the file, re-record its checksum
        with h5py.File(shard, "r+") as f:
            f["clips"]["c0"]["corr"][5, 1] = np.nan  # the first row of pair 2 (pair 1 has none)
        man["shards"][0].update(sha256=sha256_file(shard), bytes=shard.stat().st_size)
        (d / "manifest.json").write_text(json.dumps(man))
    assert sha256_file(shard) == man["shards"][0]["sha256"]  # the checksum matches the bad file
    for args in (["verify", "--deep", str(d)], ["verify", str(d)]):
        res = CliRunner().invoke(app, args)
        assert res.exit_code != 0 and f"shard-00000.h5:c0: {want}" in res.output, (args, res.output)


# Sets the file-size limit like _CHILD, then runs the Python code in argv[3] (one writer, called directly).
_CODE_CHILD = """
import os, resource, signal, sys
fsize, cwd = int(sys.argv[1]), sys.argv[2]
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
os.chdir(cwd)
exec(sys.argv[3])
"""


@pytest.mark.parametrize("writer", [
    "from endomix.labels.sfm.shared_camera import save_result; save_result(Path('camera/frames_000.json'), 'k', BIG)",
    "from endomix.ingest.clips.write import _atomic_json; _atomic_json(Path('camera/clip.json'), BIG)",
    "from endomix.shards.builder import _atomic_write; _atomic_write(Path('camera/manifest.json'), str(BIG))",
    "from matcher.inference.results import save_png; save_png(Path('camera') / ('x' * 248 + '.png'), "
    "np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8))",
], ids=["calibration", "clip-json", "manifest", "png-248"])
def test_a_failed_small_write_leaves_no_temporary_file(tmp_path, writer):
    """The JSON and PNG writers (a calibration's camera/.frames_*.json.tmp was seen left over) remove their
    temporary file when the write fails: here past the file-size limit (EFBIG)."""
    import subprocess

    (tmp_path / "camera").mkdir()
    code = ("import errno, numpy as np\nfrom pathlib import Path\nBIG = {'v': 'x' * 20000}\n"
            f"try:\n    {writer}\nexcept OSError as exc:\n    print('errno', errno.errorcode[exc.errno])\n")
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", _CODE_CHILD, "4096", str(tmp_path), code], env=env,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "errno EFBIG" in res.stdout, res.stdout + res.stderr
    assert [p.name for p in (tmp_path / "camera").iterdir()] == []


def test_match_writes_248_char_names_and_refuses_a_name_over_255_in_one_line(bladder_frames, tmp_path):
    """Temporary names stay under the 255-byte limit (hashed when the output's own name is long)."""
    a, b = str(bladder_frames[0]), str(bladder_frames[1])
    base = ["match", a, b, "--preset", "tiny", "--random-weights", "--size", "64", "-q"]
    npz, png = tmp_path / ("m" * 244 + ".npz"), tmp_path / ("p" * 244 + ".png")  # 248 characters each
    res = CliRunner().invoke(app, [*base, "--out", str(npz), "--png", str(png)])
    assert res.exit_code == 0, res.output
    assert npz.is_file() and png.is_file() and _leftovers(tmp_path) == []
    for flag, name in (("--png", "q" * 296 + ".png"), ("--out", "n" * 296 + ".npz")):
        res = CliRunner().invoke(app, [*base, flag, str(tmp_path / name)])
        assert res.exit_code == 2, res.output
        errs = error_lines(res.output)
        assert len(errs) == 1 and "file name too long" in errs[0] and "Traceback" not in res.output, res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([npz.name, png.name])


def test_build_depth_of_a_folder_whose_name_is_not_utf8(tmp_path):
    """The folder name becomes the clip id (an HDF5 group name): undecodable bytes are stored as \\xNN."""
    from endomix.shards.format import ClipRecord
    from endomix.shards.reader import ShardDataset

    src = os.fsencode(tmp_path) + b"/seq\xff\xfe"
    os.makedirs(src + b"/frames")
    for i in range(3):  # plain writes: OpenCV cannot be given such a path
        ok, buf = cv2.imencode(".png", np.random.default_rng(i).integers(0, 256, (32, 32, 3), dtype=np.uint8))
        with open(src + b"/frames/%06d.png" % i, "wb") as fh:
            fh.write(buf.tobytes())
    with open(src + b"/depth.npy", "wb") as fh:
        np.save(fh, np.ones((3, 32, 32), np.float32))
    with open(src + b"/cam_from_world.npy", "wb") as fh:
        np.save(fh, np.tile(np.eye(4), (3, 1, 1)))
    with open(src + b"/K.txt", "w") as fh:
        fh.write("30 0 16 0 30 16 0 0 1\n")
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["build-depth", os.fsdecode(src), "--format", "generic", "--out", str(out), "-q"])
    assert res.exit_code == 0, res.output
    ds = ShardDataset(out)
    assert len(ds) == 3 and ds[0].clip_id == "seq\\xff\\xfe_c0000"
    assert CliRunner().invoke(app, ["verify", str(out)]).exit_code == 0
    # Any other producer handing the writer such an id gets one line, not an HDF5 UnicodeEncodeError.
    rec = ClipRecord("bad\udcff", "d", "depth", [np.zeros((4, 4, 3), np.uint8)] * 2, [np.ones((4, 4), bool)] * 2,
                     np.zeros((0, 2), int), [])
    with pytest.raises(InputError, match=r"^clip id bad\\xff is not valid UTF-8"):
        rec.validate()
