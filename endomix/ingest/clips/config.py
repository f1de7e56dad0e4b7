"""The clip recipe: :class:`ClipConfig` and the output frame size (``--size``)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from endomix.errors import InputError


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
    # A known FOV mask (image, white inside, the source's size or its aspect ratio) used instead of
    # detecting one, for every input.
    mask: str | None = None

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
        if self.mask is not None and not Path(self.mask).is_file():
            raise InputError(f"--mask {self.mask}: no such file; pass a PNG, white inside the view")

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
