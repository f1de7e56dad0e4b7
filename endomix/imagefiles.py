"""Image files read and written through bytes, so any path the OS accepts works.

OpenCV's ``imread``/``imwrite`` take a C string: a path that is not valid UTF-8 (Python hands it over
surrogate-escaped) crashes the process. Reading with ``np.fromfile`` + ``cv2.imdecode`` and writing
with ``cv2.imencode`` + ``tofile`` keeps the path in Python, which handles any bytes. Videos cannot
be opened from bytes, so :func:`video_path` refuses such a path with one line instead.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from endomix.errors import InputError


def imread(path: str | Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray | None:
    """``cv2.imread`` for any path: the decoded image, or None when the file is missing or not an image."""
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError:
        return None
    if buf.size == 0:
        return None
    return cv2.imdecode(buf, flags)


def imwrite(path: str | Path, img: np.ndarray, params: list[int] | tuple[int, ...] = ()) -> bool:
    """``cv2.imwrite`` for any path (format from the suffix); False when OpenCV cannot encode it.

    An OSError from the write itself (disk full, no permission) propagates with its errno.
    """
    ok, buf = cv2.imencode(Path(path).suffix or ".png", img, list(params))
    if not ok:
        return False
    buf.tofile(path)
    return True


def printable(path: str | Path) -> str:
    """A path as text that can always be printed (undecodable bytes as ``\\xNN``)."""
    return os.fsencode(path).decode("utf-8", errors="backslashreplace")


def video_path(path: str | Path) -> str:
    """The path as a string OpenCV/PyAV can open, or a one-line refusal when it is not valid UTF-8."""
    text = str(path)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise InputError(f"video path {printable(path)} is not valid UTF-8, and OpenCV cannot open such a "
                         "path; rename the file or its folder") from None
    return text
