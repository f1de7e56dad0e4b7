"""Tests of `endomix clip`: decoding, timestamp resampling, FOV masks, failures, resume, CLI."""

from __future__ import annotations

import fractions
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from endomix.cli import app
from endomix.config import load_config
from endomix.errors import InputError
from endomix.ingest.clips import (
    ClipConfig,
    find_clips,
    load_clip,
    make_clips,
    output_size,
    parse_size,
    resample_plan,
)
from endomix.ingest.decode import iter_frames, natural_key, open_video
from endomix.ingest.fov import detect_fov

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SURGERY = DATA / "surgery-video" / "short_source.mp4"
BLADDER = DATA / "bladder-cystoscopy"

needs_surgery = pytest.mark.skipif(not SURGERY.is_file(), reason="shared surgery video not available")
needs_bladder = pytest.mark.skipif(not BLADDER.is_dir(), reason="shared bladder frames not available")


def nearest(src_ts, t):
    """Brute-force nearest source frame (ties to the earlier), independent of resample_plan."""
    d = np.abs(np.asarray(src_ts) - t)
    return int(np.flatnonzero(d <= d.min() + 1e-9)[0])


def write_avi(path: Path, frames: list[np.ndarray], fps: float = 10.0, gray: bool = False) -> Path:
    h, w = frames[0].shape[:2]
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h), not gray)
    assert wr.isOpened()
    for f in frames:
        wr.write(f)
    wr.release()
    return path


def overlay_video(path: Path, n: int = 24, w: int = 200, h: int = 150, border: int = 20):
    """A moving texture inside a black border, with static white text: returns (path, text mask)."""
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (h * 3, w * 3, 3), dtype=np.uint8), (0, 0), 3)
    tex = cv2.normalize(tex, None, 40, 230, cv2.NORM_MINMAX)
    text = np.zeros((h, w), np.uint8)
    cv2.putText(
        text, "ENDO 12:34", (border + 6, border + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, 255, 1, cv2.LINE_AA
    )
    frames = []
    for i in range(n):
        f = tex[3 * i : 3 * i + h, 5 * i : 5 * i + w].copy()
        f[:border], f[-border:], f[:, :border], f[:, -border:] = 0, 0, 0, 0
        f[text > 0] = np.maximum(f[text > 0], text[text > 0, None])
        f[text > 128] = 255
        frames.append(f)
    return write_avi(path, frames), text > 0


def small_video(path: Path, n: int = 20, w: int = 64, h: int = 48, fps: float = 10.0) -> Path:
    """Frame i is a uniform gray level with a moving bright square (so content moves)."""
    frames = []
    for i in range(n):
        f = np.full((h, w, 3), (10 * i + 20) % 200, np.uint8)
        f[10:20, 2 * i % (w - 10) : 2 * i % (w - 10) + 10] = 250
        frames.append(f)
    return write_avi(path, frames, fps)


def vfr_video(path: Path, stamps_ms: list[int], backend_codec: str = "mpeg4") -> Path:
    """A variable-frame-rate mp4 made with PyAV: frame i is uniform gray 25 * i at pts stamps_ms[i]."""
    av = pytest.importorskip("av")
    tb = fractions.Fraction(1, 1000)
    with av.open(str(path), "w") as out:
        s = out.add_stream(backend_codec, rate=25)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        s.codec_context.time_base = tb
        s.time_base = tb
        for i, t in enumerate(stamps_ms):
            f = av.VideoFrame.from_ndarray(np.full((48, 64, 3), 25 * i % 256, np.uint8), format="rgb24")
            f.pts, f.time_base = t, tb
            for p in s.encode(f):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    return path


# ------------------------------------------------------------------------------------------------


@needs_surgery
def test_surgery_video_two_clips_metadata_and_fov(tmp_path):
    cfg = ClipConfig(seconds=1, fps=10, size=192)
    rep = make_clips([SURGERY], tmp_path, cfg)
    assert rep.failures == []
    assert rep.clips == ["short_source_c0000", "short_source_c0001"]
    clips = [load_clip(p) for p in find_clips(tmp_path)]
    assert [c.clip_id for c in clips] == rep.clips
    for j, c in enumerate(clips):
        assert c.fps == 10.0 and c.n_frames == 10
        assert c.start_s == pytest.approx(j * 1.0) and c.end_s == pytest.approx(j * 1.0 + 1.0)
        assert c.original_size == (1920, 1080) and c.size == (192, 108)
        assert np.all(np.diff(c.timestamps_s) > 0)
        assert np.allclose(c.timestamps_s, j + np.arange(10) / 10)
        assert list(c.source_frame_indices) == list(range(10 * j, 10 * j + 10))
        assert c.source_kind == "video" and Path(c.source) == SURGERY.resolve()
        assert c.read_frame(0).shape == (108, 192, 3)
        assert len(list((c.path / "frames").glob("*.png"))) == 10
        m = c.fov_mask()
        assert m.shape == (108, 192) and m.any()
        # The real video is pillar-boxed: about 62% of the frame is the view, the side bars are out.
        assert 0.5 < m.mean() < 0.75
        assert not m[:, :10].any() and not m[:, -10:].any() and m[54, 96]
        assert c.fov["shape"] == "rectangle" and c.fov["warning"] is None
    # The clip frame is the decoded source frame resized (INTER_AREA), pixel for pixel.
    ts, f10 = next((t, f) for k, (t, f) in enumerate(iter_frames(SURGERY)) if k == 10)
    assert ts == pytest.approx(1.0)
    expected = cv2.resize(f10, (192, 108), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(clips[1].read_frame(0), expected)
    index = json.loads((tmp_path / "clips.json").read_text())
    assert index["schema"] == "endomix.clips" and index["clips"] == rep.clips and index["failures"] == []
    assert index["config"]["fps"] == 10.0


@needs_surgery
def test_resample_10_to_30_fps_repeats_nearest_frames(tmp_path):
    rep = make_clips([SURGERY], tmp_path, ClipConfig(seconds=1, fps=30, size=48))
    clips = [load_clip(tmp_path / c) for c in rep.clips]
    assert [c.n_frames for c in clips] == [30, 30]  # 2.0 s of source -> 60 frames at 30 fps
    src_ts = np.arange(20) / 10
    idx = [i for c in clips for i in c.source_frame_indices]
    assert idx == [nearest(src_ts, k / 30) for k in range(60)]
    assert idx[:8] == [0, 0, 1, 1, 1, 2, 2, 2]
    counts = np.bincount(idx, minlength=20)
    # Nearest timestamp from t0: frame 0 covers [0, 0.05), frame 19 covers [1.85, 2.0) -> 2, 3, ..., 3, 4.
    assert counts.tolist() == [2] + [3] * 18 + [4]
    c = clips[0]
    # Repeated source frames are identical images; a new source frame is a new image.
    np.testing.assert_array_equal(c.read_frame(2), c.read_frame(4))
    assert not np.array_equal(c.read_frame(4), c.read_frame(5))
    # A repeated frame is encoded once and written as the same bytes: OpenCV's PNG of its pixels.
    png = cv2.imencode(".png", cv2.cvtColor(c.read_frame(2), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])[1]
    for k in (2, 3, 4):
        assert c.frame_path(k).read_bytes() == png.tobytes()
    assert np.allclose(c.timestamps_s, np.arange(30) / 30)
    assert np.allclose(c.meta["source_timestamps_s"], src_ts[list(c.source_frame_indices)])


def test_resample_plan_rules():
    t, idx = resample_plan(np.arange(60) / 30, 10)  # down-sampling skips frames
    assert len(t) == 20 and idx.tolist() == list(range(0, 60, 3))
    t, idx = resample_plan(np.array([0.0, 0.1, 0.2]), 20)  # exact tie (0.05): the earlier frame
    assert idx.tolist() == [0, 0, 1, 1, 2, 2]
    t, idx = resample_plan(np.array([0.5]), 30)  # one frame: one target at its time
    assert t.tolist() == [0.5] and idx.tolist() == [0]


def test_vfr_video_resamples_by_timestamps(tmp_path):
    stamps = [0, 40, 80, 200, 240, 500, 520, 540, 900, 1000]
    path = vfr_video(tmp_path / "vfr.mp4", stamps)
    src = np.array(stamps) / 1000
    # Both readers report the true pts; PyAV is the fallback when OpenCV cannot.
    for backend in ("opencv", "pyav"):
        got = [t for t, _ in iter_frames(path, backend=backend)]
        assert np.allclose(got, src, atol=1e-6), backend
    assert open_video(path, "auto").backend == "opencv"

    for backend in ("auto", "pyav"):
        out = tmp_path / f"out_{backend}"
        rep = make_clips([path], out, ClipConfig(seconds=0.5, fps=10, keep_tail=True, backend=backend))
        assert rep.failures == []
        clips = [load_clip(out / c) for c in rep.clips]
        assert [c.n_frames for c in clips] == [5, 5, 1]  # 1.04 s (last frame lasts the median 40 ms)
        idx = [i for c in clips for i in c.source_frame_indices]
        assert idx == [nearest(src, k / 10) for k in range(11)] == [0, 2, 3, 4, 5, 5, 7, 7, 8, 8, 9]
        # Not what a constant-rate assumption (index / nominal fps) would pick.
        assert idx != list(range(11))
        levels = [int(np.round(c.read_frame(k).mean() / 25)) for c in clips for k in range(c.n_frames)]
        assert levels == idx
        assert clips[2].start_s == pytest.approx(1.0) and clips[2].end_s == pytest.approx(1.1)


def test_synthetic_border_and_static_text_are_outside(tmp_path):
    path, text = overlay_video(tmp_path / "overlay.avi")
    rep = make_clips([path], tmp_path / "out", ClipConfig(seconds=1, fps=10))
    clip = load_clip(tmp_path / "out" / rep.clips[0])
    m = clip.fov_mask()
    assert m.shape == (150, 200)
    assert not m[:18].any() and not m[-18:].any() and not m[:, :18].any() and not m[:, -18:].any()
    assert (~m[text]).mean() >= 0.95  # the static text is excluded
    content = np.zeros_like(m)
    content[20:-20, 20:-20] = True
    near_text = cv2.dilate(text.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert m[content & ~near_text].mean() >= 0.98  # the moving content is kept
    assert clip.fov["method"] == "darkness+static-overlay"


def test_static_and_dark_inputs_keep_a_mask():
    rng = np.random.default_rng(1)
    f = np.zeros((60, 80, 3), np.uint8)
    f[10:50, 10:70] = rng.integers(60, 255, (40, 60, 3), dtype=np.uint8)
    f[20:23, 20:60] = 255  # bright and static, but the whole view is static: not an overlay
    r = detect_fov(np.repeat(f[None], 8, axis=0))
    assert r.info["method"] == "darkness" and r.mask[10:50, 10:70].all() and not r.mask[:8].any()
    r = detect_fov(np.zeros((5, 60, 80, 3), np.uint8))
    assert r.mask.all() and r.info["method"] == "fallback-all" and r.info["warning"]


@needs_bladder
def test_bladder_image_folder_circular_fov(tmp_path):
    cfg = ClipConfig(seconds=0.5, fps=10, source_fps=10)
    rep = make_clips([BLADDER], tmp_path, cfg)
    assert rep.clips == ["bladder-cystoscopy_c0000", "bladder-cystoscopy_c0001"]  # 11 frames: tail dropped
    c = load_clip(tmp_path / rep.clips[1])
    assert c.source_kind == "images" and c.size == (350, 350) and c.n_frames == 5
    assert list(c.source_frame_indices) == [5, 6, 7, 8, 9]
    assert np.allclose(c.timestamps_s, np.arange(5, 10) / 10)
    names = sorted(BLADDER.glob("*.png"), key=lambda p: natural_key(p.name))
    first = cv2.cvtColor(cv2.imread(str(names[5])), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(c.read_frame(0), first)
    m = c.fov_mask()
    assert (
        not m[:15, :15].any()
        and not m[:15, -15:].any()
        and not m[-15:, :15].any()
        and not m[-15:, -15:].any()
    )
    assert m[150:200, 150:200].all()
    circ = c.fov["circle"]
    assert c.fov["shape"] == "circle" and circ["iou"] >= 0.95
    assert circ["cx"] == pytest.approx(175, abs=10) and circ["r"] == pytest.approx(178, abs=10)
    ys, xs = np.mgrid[0:350, 0:350]
    disk = (xs - circ["cx"]) ** 2 + (ys - circ["cy"]) ** 2 <= circ["r"] ** 2
    assert abs(m.sum() - disk.sum()) / disk.sum() < 0.04
    assert (m == disk).mean() > 0.97


def test_image_folder_natural_order_and_source_fps(tmp_path):
    folder = tmp_path / "seq"
    folder.mkdir()
    for k in (1, 2, 10, 3):
        cv2.imwrite(str(folder / f"img_{k}.png"), np.full((20, 30), 20 * k, np.uint8))  # grayscale
    assert [p for p in sorted(["f10", "f2", "f1"], key=natural_key)] == ["f1", "f2", "f10"]
    rep = make_clips([folder], tmp_path / "out", ClipConfig(seconds=1, fps=4, source_fps=2, keep_tail=True))
    c = load_clip(tmp_path / "out" / rep.clips[0])
    # 4 images at 2 fps last 2 s: 8 frames at 4 fps; each image shown twice, in order 1, 2, 3, 10.
    assert [c.n_frames for c in map(load_clip, find_clips(tmp_path / "out"))] == [4, 4]
    assert list(c.source_frame_indices) == [0, 0, 1, 1]
    assert c.read_frame(2).shape == (20, 30, 3) and int(c.read_frame(2)[0, 0, 0]) == 40
    last = load_clip(tmp_path / "out" / rep.clips[1])
    assert [int(last.read_frame(k)[0, 0, 1]) for k in (0, 2)] == [60, 200]


def test_odd_size_grayscale_video(tmp_path):
    av = pytest.importorskip("av")
    rng = np.random.default_rng(2)
    path = tmp_path / "gray.mkv"
    # OpenCV's writer rounds sizes down to even; PyAV's lossless FFV1 keeps 321x239 gray.
    with av.open(str(path), "w") as out:
        s = out.add_stream("ffv1", rate=10)
        s.width, s.height, s.pix_fmt = 321, 239, "gray"
        for _ in range(12):
            img = rng.integers(0, 256, (239, 321), dtype=np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="gray")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    rep = make_clips([path], tmp_path / "out", ClipConfig(seconds=0.5, fps=10, size=100))
    assert rep.failures == [] and len(rep.clips) == 2
    c = load_clip(tmp_path / "out" / rep.clips[0])
    assert c.original_size == (321, 239) and c.size == (100, 74)
    f = c.read_frame(0)
    assert (
        f.shape == (74, 100, 3)
        and np.array_equal(f[..., 0], f[..., 1])
        and np.array_equal(f[..., 1], f[..., 2])
    )
    assert c.fov_mask().shape == (74, 100) and c.fov_mask().any()
    assert output_size((321, 239), "64x64") == (64, 64) and output_size((321, 239), None) == (321, 239)
    assert parse_size("384") == ("long", 384, 384)
    with pytest.raises(InputError):
        parse_size("big")


def test_bad_inputs_are_listed_while_good_input_succeeds(tmp_path):
    good = small_video(tmp_path / "good.avi")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(np.random.default_rng(3).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    text = tmp_path / "notes.txt"
    text.write_text("not a video")
    whole = vfr_video(tmp_path / "whole.mp4", list(range(0, 2000, 40)))
    truncated = tmp_path / "truncated.mp4"
    truncated.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])  # moov atom lost
    missing = tmp_path / "missing.mp4"
    nothing = tmp_path / "nothing"
    nothing.mkdir()
    bad = [junk, empty, text, truncated, missing, nothing]
    out = tmp_path / "out"
    rep = make_clips(
        [junk, good, empty, text, truncated, missing, nothing], out, ClipConfig(seconds=1, fps=10)
    )
    assert rep.clips == ["good_c0000", "good_c0001"]
    assert [f["input"] for f in rep.failures] == [str(p) for p in bad]
    for f in rep.failures:
        assert f["error"] and "\n" not in f["error"]
    errors = {Path(f["input"]).name: f["error"] for f in rep.failures}
    assert "not found" in errors["missing.mp4"] and "not a video" in errors["notes.txt"]
    assert "cannot decode" in errors["junk.mp4"] and "cannot decode" in errors["truncated.mp4"]
    index = json.loads((out / "clips.json").read_text())
    assert index["failures"] == rep.failures and index["clips"] == rep.clips
    assert not rep.all_failed
    assert not list(out.glob(".tmp-*"))


def test_short_input_drop_or_keep_tail(tmp_path):
    path = small_video(tmp_path / "short.avi", n=7)
    rep = make_clips([path], tmp_path / "a", ClipConfig(seconds=1, fps=10))
    assert rep.clips == [] and "shorter than one clip" in rep.failures[0]["error"] and rep.all_failed
    rep = make_clips([path], tmp_path / "b", ClipConfig(seconds=1, fps=10, keep_tail=True))
    assert rep.clips == ["short_c0000"] and load_clip(tmp_path / "b" / "short_c0000").n_frames == 7


def test_resume_skips_complete_clips(tmp_path, caplog):
    path = small_video(tmp_path / "vid.avi", n=30)
    out = tmp_path / "out"
    cfg = ClipConfig(seconds=1, fps=10)
    rep1 = make_clips([path], out, cfg)
    assert rep1.written == ["vid_c0000", "vid_c0001", "vid_c0002"]
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*.png")}
    with caplog.at_level(logging.INFO, logger="endomix"):
        rep2 = make_clips([path], out, cfg)
    assert rep2.written == [] and rep2.skipped == rep1.written and rep2.clips == rep1.clips
    assert "skipped" in caplog.text
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.png")} == mtimes
    # A lost clip (and a stale temp folder of an interrupted run) is redone; the others are kept.
    import shutil

    shutil.rmtree(out / "vid_c0001")
    (out / ".tmp-vid_c0001" / "frames").mkdir(parents=True)
    rep3 = make_clips([path], out, cfg)
    assert rep3.written == ["vid_c0001"] and rep3.skipped == ["vid_c0000", "vid_c0002"]
    assert (out / "vid_c0000" / "frames" / "000000.png").stat().st_mtime_ns == mtimes[
        out / "vid_c0000" / "frames" / "000000.png"
    ]
    assert not (out / ".tmp-vid_c0001").exists()
    # Other settings make other clips: everything is rewritten.
    rep4 = make_clips([path], out, ClipConfig(seconds=1, fps=10, size=32))
    assert rep4.written == rep1.written and load_clip(out / "vid_c0000").size == (32, 24)


def test_config_toml_and_overrides(tmp_path):
    toml = tmp_path / "recipe.toml"
    toml.write_text('[clip]\nseconds = 2\nfps = 15\nsize = "64x32"\nkeep_tail = true\n')
    cfg = load_config(ClipConfig, toml, {"fps": 10.0, "size": None}, section="clip")
    assert (cfg.seconds, cfg.fps, cfg.size, cfg.keep_tail) == (2.0, 10.0, "64x32", True)
    assert cfg.frames_per_clip == 20
    toml.write_text("[clip]\nsize = 0\n")
    with pytest.raises(InputError):
        load_config(ClipConfig, toml, section="clip")
    with pytest.raises(InputError):
        find_clips([tmp_path / "no_such_root"])
    with pytest.raises(InputError):
        load_clip(tmp_path)


def test_cli_exit_codes_json_and_one_line_errors(tmp_path):
    runner = CliRunner()
    good = small_video(tmp_path / "good.avi")
    missing = tmp_path / "missing.mp4"

    res = runner.invoke(app, ["clip", str(missing), "--out", str(tmp_path / "o1")])
    assert res.exit_code == 2
    assert "Traceback" not in res.output
    err_lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(err_lines) == 1 and "missing.mp4" in err_lines[0]
    assert any("failed:" in ln and "input not found" in ln for ln in res.stderr.splitlines())

    res = runner.invoke(
        app,
        [
            "clip",
            str(good),
            str(missing),
            "--out",
            str(tmp_path / "o2"),
            "--seconds",
            "1",
            "--fps",
            "10",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["clips"] == ["good_c0000", "good_c0001"] and len(data["failures"]) == 1

    res = runner.invoke(
        app, ["clip", str(good), str(missing), "--out", str(tmp_path / "o3"), "--seconds", "1", "--strict"]
    )
    assert res.exit_code == 2 and "--strict" in res.stderr

    toml = tmp_path / "r.toml"
    toml.write_text("[clip]\nseconds = 0.5\nfps = 20\n")
    res = runner.invoke(
        app,
        [
            "clip",
            str(good),
            "--out",
            str(tmp_path / "o4"),
            "--config",
            str(toml),
            "--fps",
            "10",
            "--keep-tail",
            "-q",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "4 clips in" in res.stdout and "failed input" not in res.stdout
    index = json.loads((tmp_path / "o4" / "clips.json").read_text())
    assert (
        index["config"]["fps"] == 10.0 and index["config"]["seconds"] == 0.5 and index["config"]["keep_tail"]
    )
    assert len(index["clips"]) == 4 and "--keep-tail" in index["command"]

    res = runner.invoke(app, ["clip", str(good), "--out", str(tmp_path / "o5"), "--size", "huge"])
    assert res.exit_code == 2 and "Traceback" not in res.output and "--size" in res.stderr


def test_pyav_fallback_when_opencv_fails_or_has_no_timestamps(tmp_path, monkeypatch):
    stamps = [0, 40, 80, 200, 240, 500, 520, 540, 900, 1000]
    path = vfr_video(tmp_path / "vfr.mp4", stamps)
    real = cv2.VideoCapture

    class NoTimestamps:
        """OpenCV as some backends behave: frames decode, CAP_PROP_POS_MSEC stays 0."""

        def __init__(self, *args):
            self._cap = real(*args)

        def get(self, prop):
            return 0.0 if prop == cv2.CAP_PROP_POS_MSEC else self._cap.get(prop)

        def __getattr__(self, name):
            return getattr(self._cap, name)

    class CannotOpen(NoTimestamps):
        def isOpened(self):
            return False

    for fake in (NoTimestamps, CannotOpen):
        monkeypatch.setattr(cv2, "VideoCapture", fake)
        assert open_video(path, "auto").backend == "pyav"
        out = tmp_path / fake.__name__
        rep = make_clips([path], out, ClipConfig(seconds=0.5, fps=10))
        c = load_clip(out / rep.clips[1])
        assert c.meta["backend"] == "pyav" and list(c.source_frame_indices) == [5, 7, 7, 8, 8]
    monkeypatch.setattr(cv2, "VideoCapture", CannotOpen)
    rep = make_clips([path], tmp_path / "forced", ClipConfig(seconds=0.5, fps=10, backend="opencv"))
    assert rep.clips == [] and "OpenCV cannot open" in rep.failures[0]["error"]


def test_folder_of_videos_duplicate_stems_and_repeated_inputs(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    small_video(tmp_path / "a" / "case.avi", n=10)
    small_video(tmp_path / "a" / "other.avi", n=10)
    small_video(tmp_path / "b" / "case.avi", n=10)
    out = tmp_path / "out"
    rep = make_clips(
        [tmp_path / "a", tmp_path / "b" / "case.avi", tmp_path / "a" / "case.avi"], out, ClipConfig(1, 10)
    )
    assert rep.clips == ["case_c0000", "other_c0000", "case-2_c0000"] and rep.failures == []
    assert Path(load_clip(out / "case-2_c0000").source) == (tmp_path / "b" / "case.avi").resolve()
    assert [p.name for p in find_clips([out, out / "other_c0000"])] == rep.clips


def test_consumers_refuse_an_interrupted_clip_run(tmp_path, caplog):
    from endomix.labels.synthetic import SyntheticConfig, build_synthetic

    out = tmp_path / "out"
    make_clips([small_video(tmp_path / "vid.avi", n=40)], out, ClipConfig(seconds=1, fps=10))
    assert len(find_clips(out)) == 4
    # Killed before its last step: clip folders are there, the completion index is not.
    (out / "clips.json").rename(tmp_path / "clips.json")
    with pytest.raises(InputError, match=r"holds 4 clip\(s\) but no clips.json: its `endomix clip` run did not"):
        find_clips(out)
    with pytest.raises(InputError, match="did not finish"):
        build_synthetic([out], tmp_path / "syn", SyntheticConfig(size=32))
    # A finished run whose clips were partly deleted afterwards: a warning names what is missing.
    (tmp_path / "clips.json").rename(out / "clips.json")
    import shutil

    shutil.rmtree(out / "vid_c0002")
    logger = logging.getLogger("endomix")  # the CLI tests switch its propagation off: listen on it directly
    logger.addHandler(caplog.handler)
    try:
        with caplog.at_level(logging.WARNING, logger="endomix"):
            assert len(find_clips(out)) == 3
    finally:
        logger.removeHandler(caplog.handler)
    assert "1 clip(s) listed in clips.json are missing, used the other 3: vid_c0002" in caplog.text


def test_a_second_clip_run_into_the_same_folder_is_refused(tmp_path):
    from endomix.locking import output_lock

    path = small_video(tmp_path / "vid.avi", n=20)
    with output_lock(tmp_path / "out"):
        with pytest.raises(InputError, match="being written by another endomix process"):
            make_clips([path], tmp_path / "out", ClipConfig(seconds=1, fps=10))
    assert make_clips([path], tmp_path / "out", ClipConfig(seconds=1, fps=10)).clips == ["vid_c0000", "vid_c0001"]


def test_given_mask_replaces_detection_and_a_wrong_aspect_is_one_line(tmp_path):
    video = small_video(tmp_path / "v.avi", n=20, w=64, h=48)
    mask = np.zeros((96, 128), np.uint8)  # twice the source size, same aspect: resized
    cv2.circle(mask, (64, 48), 40, 255, -1)
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    cfg = ClipConfig(seconds=1, fps=10, size=32, mask=str(tmp_path / "mask.png"))
    rep = make_clips([video], tmp_path / "clips", cfg)
    clip = load_clip(tmp_path / "clips" / rep.clips[0])
    expect = cv2.resize(cv2.resize(mask, (64, 48), interpolation=cv2.INTER_NEAREST).astype(np.float32) / 255,
                        (32, 24), interpolation=cv2.INTER_LINEAR) >= 0.5
    np.testing.assert_array_equal(clip.fov_mask(), expect)
    assert clip.fov["method"] == "given" and clip.fov["shape"] == "circle" and clip.fov["mask"].endswith("mask.png")
    # another mask file re-writes the clips (its bytes are in the settings digest)
    cv2.imwrite(str(tmp_path / "mask.png"), np.full((48, 64), 255, np.uint8))
    rep = make_clips([video], tmp_path / "clips", cfg)
    assert rep.written and load_clip(tmp_path / "clips" / rep.clips[0]).fov_mask().all()
    cv2.imwrite(str(tmp_path / "wide.png"), np.full((48, 100), 255, np.uint8))
    res = CliRunner().invoke(app, ["clip", str(video), "--out", str(tmp_path / "o"), "--seconds", "1",
                                   "--mask", str(tmp_path / "wide.png")])
    assert res.exit_code == 2 and "Traceback" not in res.output
    err = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "--mask" in err[0] and "100x48 but the frames are 64x48" in err[0], res.stderr
    res = CliRunner().invoke(app, ["clip", str(video), "--out", str(tmp_path / "o"),
                                   "--mask", str(tmp_path / "no.png")])
    assert res.exit_code == 2 and "no such file" in res.output and len(res.output.strip().splitlines()) == 1
