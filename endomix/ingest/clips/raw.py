"""Raw inputs of a labelling command as clips: a video or an image folder is clipped first.

``build-sfm`` takes clip folders and clips roots, and also a video or an image folder, which
:func:`clips_from_raw` cuts into clips with ``endomix clip``'s defaults (resumable like any
``endomix clip`` run) before the build starts.
"""

from __future__ import annotations

import logging
from pathlib import Path

from endomix.errors import InputError
from endomix.ingest.clips.config import ClipConfig
from endomix.ingest.clips.make import make_clips
from endomix.ingest.decode import VIDEO_EXTS, frame_files

log = logging.getLogger(__name__)


def clips_from_raw(inputs: list[str | Path], clips_dir: Path, mask: str | None = None,
                   command: str = "build-sfm") -> list[str | Path]:
    """Inputs as clip folders or clips roots: a video or an image folder is clipped into ``clips_dir``
    first (with the known FOV ``mask`` as its clips' ``fov_mask.png`` when one is given).

    A video is cut into clips of the default length (``endomix clip``'s defaults, the tail kept); an
    image folder becomes one clip of all its frames (one sequence; docs/clips.md "Image folders").
    Anything else is passed on as it is (``find_clips`` then says what is wrong with it).
    """
    out_list: list[str | Path] = []
    for raw in inputs:
        p = Path(raw)
        is_clip = (p / "clip.json").is_file() or (p / "clips.json").is_file()
        if is_clip or (p.is_dir() and any((c / "clip.json").is_file() for c in p.iterdir() if c.is_dir())):
            out_list.append(p)
            continue
        if p.is_file() and p.suffix.lower() in VIDEO_EXTS:
            cfg = ClipConfig(keep_tail=True, mask=mask)
        elif p.is_dir() and (n := len(frame_files(p).frames)):
            cfg = ClipConfig(seconds=n / ClipConfig.fps, keep_tail=True, mask=mask)
        else:
            out_list.append(p)  # find_clips says what is wrong with it
            continue
        rep = make_clips([p], clips_dir, cfg, command=command)
        if rep.failures:
            raise InputError(f"{p}: could not cut it into clips: {rep.failures[0]['error']}")
        out_list.extend(clips_dir / c for c in rep.clips)
        log.info("%s: %d clip(s) in %s (%s)", p, len(rep.clips), clips_dir,
                 "one sequence" if p.is_dir() else f"{cfg.seconds:g} s each")
    return out_list
