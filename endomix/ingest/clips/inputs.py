"""The inputs of ``endomix clip``: videos and image folders, their signatures, clip names."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any

from endomix.config import to_dict
from endomix.ingest.clips.config import ClipConfig
from endomix.ingest.decode import (
    IMAGE_EXTS,
    VIDEO_EXTS,
    list_images,
)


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
    if cfg.mask is not None:  # the mask's bytes, not only its path, decide the clips
        content["mask_sha256"] = hashlib.sha256(Path(cfg.mask).read_bytes()).hexdigest()
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


def _clip_stem(path: Path, used: set[str]) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", path.stem if path.is_file() else path.name).strip("._") or "input"
    name, k = stem, 2
    # Two inputs with one stem (a/video.mp4, b/video.mp4) must not share clip ids: number them in input order.
    while name in used:
        name, k = f"{stem}-{k}", k + 1
    used.add(name)
    return name
