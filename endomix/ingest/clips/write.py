"""The writing pass: decode the frames the clips use, resize, write each clip atomically."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.imagefiles import write_bytes
from endomix.ingest.clips.config import ClipConfig, output_size
from endomix.ingest.clips.inputs import _config_digest
from endomix.ingest.clips.layout import CLIP_SCHEMA, SCHEMA_VERSION
from endomix.ingest.clips.report import ClipReport
from endomix.ingest.clips.timing import _scan_input, resample_plan
from endomix.ingest.decode import (
    FrameSource,
)
from endomix.ingest.fov import FovParams, FovResult, detect_fov, given_fov
from endomix.paths import atomic_write
from endomix.progress import progress

log = logging.getLogger(__name__)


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


def _png_bytes(rgb_or_gray: np.ndarray, compression: int) -> np.ndarray:
    """PNG bytes of an RGB or grey frame (deterministic: same pixels and compression, same bytes)."""
    img = rgb_or_gray if rgb_or_gray.ndim == 2 else cv2.cvtColor(rgb_or_gray, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:
        raise InputError("OpenCV could not encode a frame as PNG")
    return buf


def _write_png(path: Path, rgb_or_gray: np.ndarray, compression: int) -> None:
    write_bytes(path, _png_bytes(rgb_or_gray, compression))


def _atomic_json(path: Path, obj: Any) -> None:
    atomic_write(path, json.dumps(obj, indent=2) + "\n")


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
    if cfg.mask is not None:
        fov = given_fov(cfg.mask, *scan.original_size)
    else:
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
                # Encoded once: up-sampling repeats a source frame (3 times from 10 to 30 fps), and
                # encoding each copy was a third of `clip`'s time on the real video (docs/benchmarks.md).
                png = _png_bytes(_resize(frame, size), cfg.png_compression)
                for p, k in uses[i]:
                    write_bytes(tmp_dirs[p] / "frames" / f"{k:06d}.png", png)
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
