"""Reading the clips layout (docs/layouts.md): :class:`Clip`, :func:`load_clip`, :func:`find_clips`."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.imagefiles import imread

log = logging.getLogger(__name__)


CLIP_SCHEMA = "endomix.clip"
CLIPS_SCHEMA = "endomix.clips"
SCHEMA_VERSION = 1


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
        img = imread(p, cv2.IMREAD_COLOR)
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
        m = imread(p, cv2.IMREAD_GRAYSCALE)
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

    A root without ``clips.json`` (an interrupted run) is refused: its clip folders may be a part
    of the input only. A ``clips.json`` whose clips are partly missing gives a warning naming them.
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
                log.warning("%s: %d clip(s) listed in clips.json are missing, used the other %d: %s", p,
                            len(missing), len(found), ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else ""))
        elif p.is_dir():
            found = sorted(
                (c for c in p.iterdir() if not c.name.startswith(".") and (c / "clip.json").is_file()),
                key=lambda c: c.name,
            )
            if not found:
                raise InputError(f"no clips found in {p}; make them with endomix clip VIDEO --out {p}")
            # clips.json is written last: without it the clip run that made these was interrupted, and
            # using what is there would silently build on part of the input.
            raise InputError(f"{p} holds {len(found)} clip(s) but no clips.json: its `endomix clip` run did "
                             "not finish; re-run that command to complete it (or pass clip folders one by one)")
        else:
            raise InputError(f"clip folder or clips root not found: {p}")
        for f in found:
            if f not in out:
                out.append(f)
    return out


def _read_index(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) and data.get("schema") == CLIPS_SCHEMA else None
