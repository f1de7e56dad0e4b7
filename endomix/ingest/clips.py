"""Cut raw videos and image sequences into fixed-length clips at a fixed frame rate, with FOV masks.

The on-disk layout is the "Clips" section of docs/layouts.md; the method is in docs/clips.md.

Each input is read twice: a timing pass collects every frame's timestamp and a sample of frames for
the field-of-view mask, then a writing pass converts only the frames the clips use. Clips are written
to ``OUT/.tmp-<clip_id>/`` and renamed when complete, so a clip folder that exists is complete; the
index ``clips.json`` is written last, atomically. Re-running the same command skips complete clips.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import shlex
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.ingest.decode import (
    IMAGE_EXTS,
    VIDEO_EXTS,
    FrameSource,
    list_images,
    open_source,
    open_video,
)
from endomix.ingest.fov import FovParams, FovResult, detect_fov
from endomix.progress import progress

log = logging.getLogger(__name__)

CLIP_SCHEMA = "endomix.clip"
CLIPS_SCHEMA = "endomix.clips"
SCHEMA_VERSION = 1
ANALYSIS_LONG_SIDE = 640


@dataclass(frozen=True)
class ClipConfig:
    """Settings of ``endomix clip`` (TOML table ``[clip]``; CLI flags override)."""

    seconds: float = 5.0
    fps: float = 30.0
    # Output size: an int (or "384") resizes the long side keeping the aspect; "WxH" is exact; None keeps it.
    size: int | str | None = None
    keep_tail: bool = False
    # Frame rate of image-folder inputs (their timestamps are index / source_fps); None = fps.
    source_fps: float | None = None
    # Any failed input makes the command fail (exit 2), not only all of them failing.
    strict: bool = False
    backend: Literal["auto", "opencv", "pyav"] = "auto"
    fov_sample_frames: int = 48
    fov_dark_threshold: float = 30.0
    fov_static_std: float = 2.0
    png_compression: int = 3

    def validate(self) -> None:
        """Reject values that cannot make clips, with a one-line reason."""
        if not (self.fps > 0 and math.isfinite(self.fps)):
            raise InputError(f"--fps must be positive, got {self.fps}")
        if not (self.seconds > 0 and math.isfinite(self.seconds)):
            raise InputError(f"--seconds must be positive, got {self.seconds}")
        if round(self.seconds * self.fps) < 1:
            raise InputError(f"--seconds {self.seconds} at --fps {self.fps} gives clips of no frames")
        if self.source_fps is not None and not self.source_fps > 0:
            raise InputError(f"--source-fps must be positive, got {self.source_fps}")
        if self.fov_sample_frames < 1:
            raise InputError("fov_sample_frames must be at least 1")
        if not 0 <= self.png_compression <= 9:
            raise InputError("png_compression must be 0..9")
        parse_size(self.size)

    @property
    def frames_per_clip(self) -> int:
        """round(seconds * fps): the frame count of every full clip."""
        return round(self.seconds * self.fps)


def parse_size(size: int | str | None) -> tuple[str, int, int] | None:
    """``384`` / ``"384"`` -> ("long", 384, 384); ``"384x288"`` -> ("exact", 384, 288); None -> None."""
    if size is None:
        return None
    if isinstance(size, int) and not isinstance(size, bool):
        if size < 1:
            raise InputError(f"--size must be positive, got {size}")
        return ("long", size, size)
    text = str(size).strip().lower()
    if re.fullmatch(r"\d+", text):
        return parse_size(int(text))
    m = re.fullmatch(r"(\d+)\s*x\s*(\d+)", text)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise InputError(f"--size must be the long side (e.g. 384) or WxH (e.g. 384x288), got '{size}'")
    return ("exact", int(m.group(1)), int(m.group(2)))


def output_size(original: tuple[int, int], size: int | str | None) -> tuple[int, int]:
    """(W, H) of the clip frames for a source of ``original`` (W, H)."""
    spec = parse_size(size)
    w, h = original
    if spec is None:
        return (w, h)
    if spec[0] == "exact":
        return (spec[1], spec[2])
    s = spec[1] / max(w, h)
    return (max(1, round(w * s)), max(1, round(h * s)))


def resample_plan(timestamps: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Target times ``t_k = t0 + k / fps`` and, for each, the source frame with the nearest timestamp.

    The source covers ``[t0, t_last + dt)`` with ``dt`` the median source frame interval, so a 2.0 s
    video of 20 frames gives 20 frames at 10 fps and 60 at 30 fps. Ties go to the earlier frame.
    No interpolation: a frame is repeated (up-sampling) or skipped (down-sampling).
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    if ts.size == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    dt = float(np.median(np.diff(ts))) if ts.size > 1 else 1.0 / fps
    t0 = float(ts[0])
    duration = float(ts[-1]) + dt - t0
    n = max(1, math.ceil(duration * fps - 1e-6))
    t = t0 + np.arange(n, dtype=np.float64) / fps
    j = np.searchsorted(ts, t, side="left")
    nxt = np.clip(j, 0, ts.size - 1)
    prev = np.clip(j - 1, 0, ts.size - 1)
    take_next = (ts[nxt] - t) < (t - ts[prev]) - 1e-9
    return t, np.where(take_next, nxt, prev).astype(np.int64)


@dataclass(frozen=True)
class Clip:
    """One clip folder, as written by :func:`make_clips` (see docs/layouts.md, "Clips")."""

    path: Path
    clip_id: str
    source: str
    source_kind: str
    start_s: float
    end_s: float
    fps: float
    n_frames: int
    original_size: tuple[int, int]
    size: tuple[int, int]
    timestamps_s: tuple[float, ...]
    source_frame_indices: tuple[int, ...]
    fov: dict[str, Any] = field(hash=False, compare=False)
    meta: dict[str, Any] = field(hash=False, compare=False, repr=False)

    @property
    def frame_paths(self) -> list[Path]:
        """Paths of all frames, in order."""
        return [self.frame_path(i) for i in range(self.n_frames)]

    def frame_path(self, i: int) -> Path:
        """Path of frame ``i`` (0-based)."""
        return self.path / "frames" / f"{i:06d}.png"

    def read_frame(self, i: int) -> np.ndarray:
        """Frame ``i`` as RGB uint8 (H, W, 3)."""
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame {i} outside clip {self.clip_id} of {self.n_frames} frames")
        p = self.frame_path(i)
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"cannot read {p}; the clip is damaged, re-run endomix clip")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def frames(self):
        """Iterate over all frames, RGB uint8."""
        for i in range(self.n_frames):
            yield self.read_frame(i)

    def fov_mask(self) -> np.ndarray:
        """The field-of-view mask, bool (H, W), true = inside."""
        p = self.path / "fov_mask.png"
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise InputError(f"cannot read {p}; the clip is damaged, re-run endomix clip")
        return m > 127


def load_clip(path: str | Path) -> Clip:
    """Load a clip folder (or its ``clip.json``)."""
    p = Path(path)
    if p.name == "clip.json":
        p = p.parent
    meta_path = p / "clip.json"
    if not meta_path.is_file():
        raise InputError(f"{p} is not a clip folder (no clip.json); make clips with endomix clip")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read {meta_path}: {exc}") from None
    if meta.get("schema") != CLIP_SCHEMA:
        raise InputError(f"{meta_path} is not an {CLIP_SCHEMA} file (schema {meta.get('schema')!r})")
    if int(meta.get("schema_version", 0)) > SCHEMA_VERSION:
        raise InputError(f"{meta_path} has schema_version {meta['schema_version']}; this endomix reads <= 1")
    try:
        return Clip(
            path=p,
            clip_id=str(meta["clip_id"]),
            source=str(meta["source"]),
            source_kind=str(meta["source_kind"]),
            start_s=float(meta["start_s"]),
            end_s=float(meta["end_s"]),
            fps=float(meta["fps"]),
            n_frames=int(meta["n_frames"]),
            original_size=(int(meta["original_size"][0]), int(meta["original_size"][1])),
            size=(int(meta["size"][0]), int(meta["size"][1])),
            timestamps_s=tuple(float(t) for t in meta["timestamps_s"]),
            source_frame_indices=tuple(int(i) for i in meta["source_frame_indices"]),
            fov=dict(meta.get("fov") or {}),
            meta=meta,
        )
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"{meta_path} is missing or has a bad key ({exc}); re-run endomix clip") from None


def find_clips(paths: list[str | Path] | str | Path) -> list[Path]:
    """Clip folders from clip folders and/or clips roots (a root's ``clips.json`` order, else sorted).

    A root without ``clips.json`` (an interrupted run) yields its complete clip folders.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if (p / "clip.json").is_file():
            found = [p]
        elif (p / "clips.json").is_file():
            index = _read_index(p / "clips.json")
            if index is None:
                raise InputError(f"{p / 'clips.json'} is not a readable clips index; re-run endomix clip")
            found = [p / cid for cid in index.get("clips", []) if (p / cid / "clip.json").is_file()]
            if not found:
                raise InputError(f"{p / 'clips.json'} lists no complete clips; see its failures and re-run")
            missing = [cid for cid in index.get("clips", []) if not (p / cid / "clip.json").is_file()]
            if missing:
                log.warning(
                    "%s: %d clips listed in clips.json are missing (e.g. %s)", p, len(missing), missing[0]
                )
        elif p.is_dir():
            found = sorted(
                (c for c in p.iterdir() if not c.name.startswith(".") and (c / "clip.json").is_file()),
                key=lambda c: c.name,
            )
            if not found:
                raise InputError(f"no clips found in {p}; make them with endomix clip VIDEO --out {p}")
        else:
            raise InputError(f"clip folder or clips root not found: {p}")
        for f in found:
            if f not in out:
                out.append(f)
    return out


@dataclass
class ClipReport:
    """What :func:`make_clips` did: clip ids (all, newly written, skipped), per-input rows, failures."""

    out_dir: Path
    clips: list[str] = field(default_factory=list)
    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    inputs: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, str]] = field(default_factory=list)

    @property
    def all_failed(self) -> bool:
        """True when no input succeeded (and there was at least one)."""
        return bool(self.failures) and not any(r["status"] == "ok" for r in self.inputs)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (the CLI's --json output)."""
        return {
            "out_dir": str(self.out_dir),
            "n_clips": len(self.clips),
            "clips": list(self.clips),
            "written": list(self.written),
            "skipped": list(self.skipped),
            "inputs": list(self.inputs),
            "failures": list(self.failures),
        }


# ----------------------------------------------------------------------------------------------
# Inputs


def expand_inputs(paths: list[str | Path]) -> list[tuple[Path, str | None]]:
    """Each input as ``(path, error)``: a folder of videos (and no images) expands to its videos."""
    out: list[tuple[Path, str | None]] = []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            try:
                images = list_images(p)
            except OSError as exc:
                out.append((p, f"cannot list folder: {exc}"))
                continue
            if images:
                out.append((p, None))
                continue
            videos = sorted(
                (c for c in p.iterdir() if c.is_file() and c.suffix.lower() in VIDEO_EXTS),
                key=lambda c: c.name,
            )
            if not videos:
                out.append((p, f"folder holds no images ({', '.join(IMAGE_EXTS)}) and no videos"))
            out.extend((v, None) for v in videos)
        else:
            out.append((p, None))
    return out


def _signature(path: Path) -> dict[str, Any]:
    """Size and mtime of a file, or of a folder's images: a changed source invalidates its clips."""
    if path.is_dir():
        files = list_images(path)
        return {
            "n_files": len(files),
            "bytes": sum(f.stat().st_size for f in files),
            "mtime_ns": max((f.stat().st_mtime_ns for f in files), default=0),
        }
    st = path.stat()
    return {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns}


def _config_digest(cfg: ClipConfig) -> str:
    content = to_dict(cfg)
    # Settings that do not change what is written do not invalidate clips.
    for k in ("strict", "png_compression"):
        content.pop(k, None)
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


def _clip_stem(path: Path, used: set[str]) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", path.stem if path.is_file() else path.name).strip("._") or "input"
    name, k = stem, 2
    # Two inputs with one stem (a/video.mp4, b/video.mp4) must not share clip ids: number them in input order.
    while name in used:
        name, k = f"{stem}-{k}", k + 1
    used.add(name)
    return name


# ----------------------------------------------------------------------------------------------
# Timing pass


@dataclass
class _Scan:
    source: FrameSource
    timestamps: np.ndarray
    samples: np.ndarray
    sample_indices: list[int]
    original_size: tuple[int, int]


def _analysis_frame(frame: np.ndarray) -> np.ndarray:
    h, w = frame.shape[:2]
    s = ANALYSIS_LONG_SIDE / max(h, w)
    if s >= 1:
        return frame
    return cv2.resize(frame, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _scan(src: FrameSource, n_samples: int) -> _Scan:
    """All timestamps, and up to ``n_samples`` frames spread over the input, at analysis size."""
    size = src.size
    if src.kind == "images":
        n = len(src.files)
        want = set(np.unique(np.linspace(0, n - 1, min(n, n_samples)).round().astype(int)).tolist())
        items = []
        stamps = []
        for i, (ts, frame) in enumerate(src.frames(decode=lambda i: i in want)):
            stamps.append(ts)
            if frame is not None:
                items.append((i, _analysis_frame(frame)))
    else:
        # Decimating buffer: keep every stride-th frame, halve the buffer and double the stride when
        # it fills, so the sample spans the whole video without knowing its length in advance.
        stride = [1]  # a cell, so the decode predicate sees the stride as it doubles
        items = []
        stamps = []
        for i, (ts, frame) in enumerate(src.frames(decode=lambda i: i % stride[0] == 0)):
            stamps.append(ts)
            if frame is not None:
                if not items:
                    size = (frame.shape[1], frame.shape[0])
                items.append((i, _analysis_frame(frame)))
                if len(items) >= 2 * n_samples:
                    items = items[::2]
                    stride[0] *= 2
    if not stamps:
        raise InputError(f"no frames could be decoded from {src.path}")
    if len(items) > n_samples:
        pick = np.unique(np.linspace(0, len(items) - 1, n_samples).round().astype(int))
        items = [items[k] for k in pick]
    shape0 = items[0][1].shape
    frames = [f if f.shape == shape0 else cv2.resize(f, (shape0[1], shape0[0])) for _, f in items]
    return _Scan(src, np.asarray(stamps, np.float64), np.stack(frames), [i for i, _ in items], size)


def _timestamps_ok(ts: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(ts))) and (ts.size < 2 or bool(np.all(np.diff(ts) > 0)))


def _scan_input(path: Path, cfg: ClipConfig) -> _Scan:
    src = open_source(path, backend=cfg.backend, source_fps=cfg.source_fps or cfg.fps)
    scan = _scan(src, cfg.fov_sample_frames)
    if src.backend == "opencv" and not _timestamps_ok(scan.timestamps):
        if cfg.backend == "opencv":
            raise InputError(f"OpenCV gives no increasing timestamps for {path}; use --backend pyav")
        log.info("%s: OpenCV timestamps are not increasing; reading with PyAV", path.name)
        scan = _scan(open_video(path, "pyav"), cfg.fov_sample_frames)
    hint = src.frame_count_hint
    if src.kind == "video" and hint and len(scan.timestamps) < 0.9 * hint:
        log.warning(
            "%s: decoded %d of the %d frames the container announces (truncated or damaged file?)",
            path.name,
            len(scan.timestamps),
            hint,
        )
    return scan


# ----------------------------------------------------------------------------------------------
# Writing


def _clip_complete(folder: Path, expect: dict[str, Any]) -> bool:
    """A clip folder holds a clip.json matching the planned clip and all its frames."""
    try:
        meta = json.loads((folder / "clip.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    for k, v in expect.items():
        if meta.get(k) != v:
            return False
    n = int(meta.get("n_frames", -1))
    return (
        (folder / "fov_mask.png").is_file()
        and all((folder / "frames" / f"{i:06d}.png").is_file() for i in (0, n - 1))
        and len(list((folder / "frames").glob("*.png"))) == n
    )


def _write_png(path: Path, rgb_or_gray: np.ndarray, compression: int) -> None:
    img = rgb_or_gray if rgb_or_gray.ndim == 2 else cv2.cvtColor(rgb_or_gray, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, compression]):
        raise InputError(f"cannot write {path} (disk full or no permission?)")


def _atomic_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def _resize(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    h, w = frame.shape[:2]
    if (w, h) == size:
        return frame
    interp = cv2.INTER_AREA if size[0] * size[1] < w * h else cv2.INTER_LINEAR
    return cv2.resize(frame, size, interpolation=interp)


def _process_input(
    path: Path, stem: str, out_dir: Path, cfg: ClipConfig, report: ClipReport, signature: dict[str, Any]
) -> list[str]:
    scan = _scan_input(path, cfg)
    src = scan.source
    fov = detect_fov(
        scan.samples,
        FovParams(dark_threshold=cfg.fov_dark_threshold, static_std=cfg.fov_static_std),
    )
    size = output_size(scan.original_size, cfg.size)
    mask, fov_info = FovResult(fov.mask, fov.info).resized(size)
    fov_info["sample_frame_indices"] = scan.sample_indices
    if fov_info.get("warning"):
        log.warning("%s: %s", path.name, fov_info["warning"])

    t, idx = resample_plan(scan.timestamps, cfg.fps)
    L = cfg.frames_per_clip
    n_full, tail = divmod(len(t), L)
    spans = [(j * L, L) for j in range(n_full)]
    if tail and cfg.keep_tail:
        spans.append((n_full * L, tail))
    duration = float(scan.timestamps[-1] - scan.timestamps[0]) + (
        float(np.median(np.diff(scan.timestamps))) if len(scan.timestamps) > 1 else 1.0 / cfg.fps
    )
    row = {
        "input": str(path),
        "kind": src.kind,
        "backend": src.backend,
        "source_frames": int(len(scan.timestamps)),
        "duration_s": round(duration, 4),
        "clips": 0,
        "written": 0,
        "skipped": 0,
        "fov": fov_info.get("shape"),
        "status": "ok",
        "skipped_files": [p.name for p in src.skipped],
    }
    if tail and not cfg.keep_tail:
        log.info(
            "%s: dropping a %.3f s tail shorter than --seconds (use --keep-tail to keep it)",
            path.name,
            tail / cfg.fps,
        )
    if not spans:
        raise InputError(
            f"{path.name} lasts {duration:.3f} s, shorter than one clip of {cfg.seconds:g} s; "
            "pass a smaller --seconds or --keep-tail"
        )

    digest = _config_digest(cfg)
    source = str(path.resolve())
    plans = []
    for j, (a, n) in enumerate(spans):
        clip_id = f"{stem}_c{j:04d}"
        meta = {
            "schema": CLIP_SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "clip_id": clip_id,
            "source": source,
            "source_kind": src.kind,
            "start_s": round(float(t[a]), 9),
            "end_s": round(float(t[a]) + n / cfg.fps, 9),
            "fps": float(cfg.fps),
            "n_frames": int(n),
            "original_size": [int(scan.original_size[0]), int(scan.original_size[1])],
            "size": [int(size[0]), int(size[1])],
            "timestamps_s": [round(float(x), 9) for x in t[a : a + n]],
            "source_frame_indices": [int(i) for i in idx[a : a + n]],
            # image folders: the number in each frame's file name (gaps in the names are real gaps)
            "source_frame_numbers": [int(src.numbers[i]) if src.numbers else int(i) for i in idx[a : a + n]],
            "source_timestamps_s": [round(float(scan.timestamps[i]), 9) for i in idx[a : a + n]],
            "backend": src.backend,
            "source_signature": signature,
            "config_digest": digest,
            "fov": fov_info,
        }
        expect = {k: meta[k] for k in ("source", "source_frame_indices", "size", "fps", "config_digest")}
        expect["source_signature"] = signature
        if _clip_complete(out_dir / clip_id, expect):
            report.skipped.append(clip_id)
            row["skipped"] += 1
            log.debug("%s: complete, skipped", clip_id)
        else:
            plans.append(meta)
    row["clips"] = len(spans)
    ids = [f"{stem}_c{j:04d}" for j in range(len(spans))]
    if not plans:
        log.info("%s: all %d clips already complete, skipped", path.name, len(spans))
        report.inputs.append(row)
        return ids

    _write_clips(src, plans, mask, size, out_dir, cfg, path)
    report.written.extend(m["clip_id"] for m in plans)
    row["written"] = len(plans)
    report.inputs.append(row)
    log.info(
        "%s: %d clips (%d written, %d already complete)", path.name, len(spans), len(plans), row["skipped"]
    )
    return ids


def _write_clips(
    src: FrameSource,
    plans: list[dict[str, Any]],
    mask: np.ndarray,
    size: tuple[int, int],
    out_dir: Path,
    cfg: ClipConfig,
    path: Path,
) -> None:
    """The writing pass: decode once more, writing each needed frame into its clips' temp folders."""
    # source frame index -> [(plan number, frame number in the clip)]
    uses: dict[int, list[tuple[int, int]]] = {}
    last_use = {}
    for p, meta in enumerate(plans):
        for k, i in enumerate(meta["source_frame_indices"]):
            uses.setdefault(i, []).append((p, k))
        last_use[p] = meta["source_frame_indices"][-1]
    finish_at: dict[int, list[int]] = {}
    for p, i in last_use.items():
        finish_at.setdefault(i, []).append(p)
    tmp_dirs = {}
    for p, meta in enumerate(plans):
        tmp = out_dir / f".tmp-{meta['clip_id']}"
        if tmp.exists():
            shutil.rmtree(tmp)
        (tmp / "frames").mkdir(parents=True)
        _write_png(tmp / "fov_mask.png", mask.astype(np.uint8) * 255, cfg.png_compression)
        tmp_dirs[p] = tmp
    last_needed = max(uses)
    done = 0
    frames = src.frames(decode=lambda i: i in uses)
    try:
        for i, (_, frame) in enumerate(progress(frames, desc=path.name, total=last_needed + 1, unit="frame")):
            if i in uses:
                small = _resize(frame, size)
                for p, k in uses[i]:
                    _write_png(tmp_dirs[p] / "frames" / f"{k:06d}.png", small, cfg.png_compression)
            for p in finish_at.get(i, []):
                meta = plans[p]
                _atomic_json(tmp_dirs[p] / "clip.json", meta)
                final = out_dir / meta["clip_id"]
                if final.exists():
                    log.info("%s: replacing an outdated or incomplete clip folder", meta["clip_id"])
                    shutil.rmtree(final)
                os.replace(tmp_dirs[p], final)
                done += 1
            if i >= last_needed:
                break
    finally:
        frames.close()
        for tmp in tmp_dirs.values():
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    if done < len(plans):
        raise InputError(
            f"{path.name}: the second decoding pass ended early ({done} of {len(plans)} clips written); "
            "the file may be damaged"
        )


# ----------------------------------------------------------------------------------------------
# Entry point


def _read_index(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) and data.get("schema") == CLIPS_SCHEMA else None


def make_clips(
    inputs: list[str | Path], out_dir: str | Path, cfg: ClipConfig | None = None, command: str | None = None
) -> ClipReport:
    """Cut every input (video file, image folder, or folder of videos) into clips under ``out_dir``.

    A failing input is logged on one line and recorded in the report and in ``clips.json``
    ``failures``; the other inputs go on. Complete clips of an earlier run with the same settings are
    skipped (and a whole input is skipped without decoding when the previous ``clips.json`` lists it
    with the same source signature and settings).
    """
    cfg = cfg or ClipConfig()
    cfg.validate()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    report = ClipReport(out_dir=out)
    previous = _read_index(out / "clips.json") or {}
    prev_inputs = {r.get("input"): r for r in previous.get("inputs", []) if isinstance(r, dict)}
    digest = _config_digest(cfg)
    used: set[str] = set()
    index_inputs = []
    seen: set[Path] = set()
    for path, error in expand_inputs(list(inputs)):
        if error is None and not path.exists():
            error = f"input not found: {path}"
        if error is None and path.resolve() in seen:
            log.warning("%s: given twice, clipped once", path)
            continue
        seen.add(path.resolve())
        if error is not None:
            _fail(report, path, error)
            continue
        stem = _clip_stem(path, used)
        try:
            signature = _signature(path)
            prev = prev_inputs.get(str(path.resolve()))
            if (
                prev
                and prev.get("signature") == signature
                and prev.get("config_digest") == digest
                and prev.get("stem") == stem
                and prev.get("clips")
                and all(
                    _clip_complete(out / c, {"config_digest": digest, "source": str(path.resolve())})
                    for c in prev["clips"]
                )
            ):
                ids = list(prev["clips"])
                report.skipped.extend(ids)
                report.inputs.append(
                    {**prev.get("row", {}), "written": 0, "skipped": len(ids), "status": "ok"}
                )
                log.info("%s: unchanged since the last run, %d clips skipped", path.name, len(ids))
            else:
                ids = _process_input(path, stem, out, cfg, report, signature)
        except InputError as exc:
            _fail(report, path, str(exc))
            continue
        except Exception as exc:  # noqa: BLE001 - one bad input must not stop the others
            log.debug("%s failed", path, exc_info=True)
            text = str(exc).strip().splitlines()
            _fail(
                report, path, f"{type(exc).__name__}: {text[0] if text else ''} (--verbose for the traceback)"
            )
            continue
        report.clips.extend(ids)
        index_inputs.append(
            {
                "input": str(path.resolve()),
                "stem": stem,
                "signature": signature,
                "config_digest": digest,
                "clips": ids,
                "row": report.inputs[-1],
            }
        )
    index = {
        "schema": CLIPS_SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "command": command or shlex.join(["endomix", "clip", *map(str, inputs), "--out", str(out)]),
        "config": to_dict(cfg),
        "clips": report.clips,
        "failures": report.failures,
        "inputs": index_inputs,
    }
    _atomic_json(out / "clips.json", index)
    return report


def _fail(report: ClipReport, path: Path, error: str) -> None:
    error = " ".join(error.split())
    log.error("failed: %s: %s", path, error)
    report.failures.append({"input": str(path), "error": error})
    report.inputs.append({"input": str(path), "status": "failed", "error": error})
