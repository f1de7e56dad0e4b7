"""Image files read and written through bytes, so any path the OS accepts works.

OpenCV's ``imread``/``imwrite`` take a C string: a path that is not valid UTF-8 (Python hands it over
surrogate-escaped) crashes the process. Reading with ``np.fromfile`` + ``cv2.imdecode`` and writing
with ``cv2.imencode`` + ``tofile`` keeps the path in Python, which handles any bytes. Videos cannot
be opened from bytes, so :func:`video_path` refuses such a path with one line instead.

Every read checks the image's size in its header before decoding: a small file can hold a huge
image (a 1 MB PNG of 20000x20000 black pixels decodes to 400 MB per channel, then every later step
multiplies that). Frames over :func:`max_pixels` are refused with one line instead.
"""

from __future__ import annotations

import io
import os
import struct
import warnings
from pathlib import Path

import cv2
import numpy as np

from endomix.errors import InputError

# 40 Mpx holds any real endoscope frame, 4K (8.3 Mpx) and 8K (33 Mpx) included.
DEFAULT_MAX_MPX = 40.0
# The root option ``endomix --max-pixels`` sets this, so process-pool workers inherit it.
MAX_MPX_ENV = "ENDOMIX_MAX_MPX"


class FrameTooLargeError(InputError):
    """A frame over the pixel budget: no fallback reader should try it again."""


def max_pixels() -> int:
    """The largest frame (in pixels) any reader decodes: ``endomix --max-pixels`` (Mpx), default 40 Mpx."""
    raw = os.environ.get(MAX_MPX_ENV)
    if raw:
        try:
            mpx = float(raw)
        except ValueError:
            mpx = -1.0
        if not (0 < mpx < 1e6):
            raise InputError(f"{MAX_MPX_ENV}={raw!r} is not a number of megapixels above 0; set --max-pixels "
                             "to e.g. 40")
        return int(mpx * 1e6)
    return int(DEFAULT_MAX_MPX * 1e6)


def check_frame_size(name: str | Path, width: float, height: float) -> None:
    """Refuse a frame over the pixel budget with one line (before it is decoded)."""
    limit = max_pixels()
    width, height = int(width), int(height)
    if width * height > limit:
        raise FrameTooLargeError(
            f"frame {printable(name)} is {width}x{height} ({width * height / 1e6:.0f} Mpx); the limit is "
            f"{limit / 1e6:g} Mpx (--max-pixels); shrink the frame or raise the limit with "
            "`endomix --max-pixels MPX COMMAND ...`")


_OVER_PIL_LIMIT = (-1, -1)


def header_size(buf: bytes | np.ndarray) -> tuple[int, int] | None:
    """(width, height) from an encoded image's header without decoding it; None if it cannot tell."""
    b = memoryview(np.asarray(buf, dtype=np.uint8)).cast("B") if isinstance(buf, np.ndarray) else memoryview(buf)
    head = bytes(b[:32])
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return w, h
    if head[:2] == b"\xff\xd8":
        return _jpeg_size(b)
    if head[:2] == b"BM" and len(head) >= 26:
        w, h = struct.unpack("<ii", head[18:26])
        return abs(w), abs(h)
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow comes with matplotlib
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            # Image.open reads the header only; PIL's own bomb check may refuse first.
            with Image.open(io.BytesIO(b)) as im:
                return im.size
        except Image.DecompressionBombError:
            # PIL's own check refused it (over twice its MAX_IMAGE_PIXELS, 179 Mpx): over any budget too.
            return _OVER_PIL_LIMIT
        except Exception:  # noqa: BLE001 - not a format PIL knows: OpenCV decides
            return None


def _jpeg_size(b: memoryview) -> tuple[int, int] | None:
    """The frame size in a JPEG's first SOF segment."""
    i, n = 2, len(b)
    while i + 4 <= n:
        if b[i] != 0xFF:
            return None
        marker = b[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            i += 2
            continue
        (length,) = struct.unpack(">H", bytes(b[i + 2:i + 4]))
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", bytes(b[i + 5:i + 9]))
            return w, h
        if marker in (0xD9, 0xDA):  # end of image, start of scan before any SOF
            return None
        i += 2 + length
    return None


def imdecode(buf: np.ndarray, flags: int, name: str | Path) -> np.ndarray | None:
    """``cv2.imdecode`` after the header's size is checked against :func:`max_pixels` (``name`` for the message)."""
    size = header_size(buf)
    if size == _OVER_PIL_LIMIT:
        raise FrameTooLargeError(f"frame {printable(name)} is over 179 Mpx; the limit is {max_pixels() / 1e6:g} Mpx "
                         "(--max-pixels); shrink the frame")
    if size is not None:
        check_frame_size(name, *size)
    return cv2.imdecode(buf, flags)


def check_image_file(path: str | Path) -> None:
    """Refuse an image file over the pixel budget from its header alone (a cheap check before heavy imports).

    A file that cannot be read or whose header is not understood passes: the real read reports it.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 18)  # a JPEG's frame header may sit after up to 64 KB of EXIF, or more
            size = header_size(head)
            if size is None and len(head) == 1 << 18:
                size = header_size(head + f.read())
    except OSError:
        return
    if size == _OVER_PIL_LIMIT:
        imdecode(np.frombuffer(head, np.uint8), cv2.IMREAD_UNCHANGED, path)  # raises the one-line refusal
    elif size is not None:
        check_frame_size(path, *size)


def imread(path: str | Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray | None:
    """``cv2.imread`` for any path: the decoded image, or None when the file is missing or not an image.

    Raises InputError, before decoding, for an image over the pixel budget (:func:`max_pixels`).
    """
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError:
        return None
    if buf.size == 0:
        return None
    return imdecode(buf, flags, path)


def imwrite(path: str | Path, img: np.ndarray, params: list[int] | tuple[int, ...] = ()) -> bool:
    """``cv2.imwrite`` for any path (format from the suffix); False when OpenCV cannot encode it.

    An OSError from the write itself (disk full, no permission) propagates with its errno.
    """
    ok, buf = cv2.imencode(Path(path).suffix or ".png", img, list(params))
    if not ok:
        return False
    write_bytes(path, buf)
    return True


def write_bytes(path: str | Path, buf: np.ndarray | bytes) -> None:
    """Write encoded bytes to ``path``.

    Not ``ndarray.tofile``: a short write there is an OSError without an errno, so a full disk or the
    file-size limit could not be reported as such.
    """
    with open(path, "wb") as f:
        f.write(buf.tobytes() if isinstance(buf, np.ndarray) else buf)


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
