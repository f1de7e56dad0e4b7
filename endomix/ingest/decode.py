"""Frame readers for raw inputs: video files and image-folder sequences.

Every reader yields ``(timestamp_s, frame)`` with ``frame`` an RGB ``uint8`` ``(H, W, 3)`` array
(grayscale and RGBA inputs are converted). Videos are read with OpenCV (``cv2.VideoCapture``, the
timestamp of each frame from ``CAP_PROP_POS_MSEC``); when OpenCV cannot open a file, decodes no
frame, or reports no usable timestamps, PyAV is used instead, which reads each frame's pts exactly
(this matters for variable-frame-rate files). Image folders are sorted by the natural order of the
numbers in their names and timed ``index / source_fps``.

``frames(decode=...)`` takes a predicate on the frame index: frames it rejects are still read (their
timestamps are needed) but not converted, and are yielded as ``None``. This keeps a timing pass over
a long video cheap.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.imagefiles import FrameTooLargeError, check_frame_size, imread, video_path
from endomix.paths import natural_key

log = logging.getLogger(__name__)

VIDEO_EXTS = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".mpg", ".mpeg", ".webm", ".wmv")
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
BACKENDS = ("auto", "opencv", "pyav")

DecodePredicate = Callable[[int], bool] | None


FRAME_STEM = re.compile(r"^(.*?)(\d+)$")


@dataclass
class FrameFiles:
    """The frames of an image folder (by :func:`frame_files`' rule), their numbers, and the rest."""

    frames: list[Path]
    numbers: list[int]
    skipped: list[Path]


def _is_colour(path: Path) -> bool:
    img = imread(path, cv2.IMREAD_UNCHANGED)
    return img is not None and img.ndim == 3 and img.shape[2] >= 3


def frame_files(folder: Path) -> FrameFiles:
    """Which image files of ``folder`` are the frames of its sequence (docs/clips.md, "Image folders").

    A frame's name is a prefix, then a number, then an image extension (``0007.png``,
    ``FrameBuffer_0007.png``, ``frame-12.jpg``). The sequence is the largest group of files with one
    prefix and one extension; a tie goes to the group whose first file is a colour image (3 or 4
    channels, any bit depth: SimCol3D's frames are 16-bit RGBA; a depth map next to them,
    ``Depth_0007.png``, is 1-channel), then to the first prefix in name order. Everything else
    (``mask.bmp``, the other groups, a repeated number) is skipped and listed. Frames are ordered
    by their number, which is kept (``numbers``).
    """
    images = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS),
                    key=lambda p: natural_key(p.name))
    groups: dict[tuple[str, str], list[tuple[int, Path]]] = {}
    for p in images:
        m = FRAME_STEM.match(p.stem)
        if m:
            groups.setdefault((m.group(1), p.suffix.lower()), []).append((int(m.group(2)), p))
    if not groups:
        return FrameFiles([], [], images)
    top = max(len(v) for v in groups.values())
    tied = sorted(k for k, v in groups.items() if len(v) == top)
    if len(tied) > 1:
        colour = [k for k in tied if _is_colour(sorted(groups[k])[0][1])]
        tied = colour or tied
    chosen = sorted(groups[tied[0]], key=lambda e: (e[0], natural_key(e[1].name)))
    frames, numbers = [], []
    for num, p in chosen:
        if numbers and numbers[-1] == num:
            continue  # 7.png and 007.png: one frame number, the first name wins
        frames.append(p)
        numbers.append(num)
    keep = set(frames)
    return FrameFiles(frames, numbers, [p for p in images if p not in keep])


def list_images(folder: Path) -> list[Path]:
    """The frame files of ``folder`` (see :func:`frame_files`), in frame-number order."""
    return frame_files(folder).frames


def to_rgb(frame: np.ndarray, bgr: bool) -> np.ndarray:
    """Any decoded frame (gray, BGR(A), RGB(A), 16-bit) as RGB uint8 (H, W, 3)."""
    if frame.dtype != np.uint8:
        # 16-bit sources: keep the top byte, which is how 8-bit viewers show them.
        frame = (frame.astype(np.float64) / np.iinfo(frame.dtype).max * 255.0 + 0.5).astype(np.uint8)
    if frame.ndim == 2:
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)
    if frame.shape[2] == 1:
        return cv2.cvtColor(frame[:, :, 0], cv2.COLOR_GRAY2RGB)
    if frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2RGB if bgr else cv2.COLOR_RGBA2RGB)
    return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if bgr else np.ascontiguousarray(frame)


@dataclass
class FrameSource:
    """An opened input: a video (``kind="video"``) or an image sequence (``kind="images"``).

    ``size`` is (W, H) of the first frame; ``nominal_fps`` is the container's frame rate (videos) or
    the rate used for timestamps (images); ``frame_count_hint`` is what the container claims, which
    may be wrong for damaged files.
    """

    path: Path
    kind: str
    backend: str
    size: tuple[int, int]
    nominal_fps: float | None
    frame_count_hint: int | None
    files: list[Path] = field(default_factory=list)
    numbers: list[int] = field(default_factory=list)  # image folders: the frame number in each name
    skipped: list[Path] = field(default_factory=list)  # image folders: files that are not frames

    def frames(self, decode: DecodePredicate = None) -> Iterator[tuple[float, np.ndarray | None]]:
        """Yield ``(timestamp_s, frame)`` for every frame; ``frame`` is None where ``decode(i)`` is false."""
        if self.kind == "images":
            return _image_frames(self, decode)
        if self.backend == "opencv":
            return _opencv_frames(self.path, decode)
        return _pyav_frames(self.path, decode, self.nominal_fps)


def open_source(path: str | Path, backend: str = "auto", source_fps: float = 30.0) -> FrameSource:
    """Open a video file or an image folder, raising a one-line :class:`InputError` if it is unreadable."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"input not found: {p}")
    if p.is_dir():
        return open_image_folder(p, source_fps)
    if p.suffix.lower() in IMAGE_EXTS:
        raise InputError(f"{p} is a single image; pass the folder that holds the image sequence")
    if p.suffix.lower() not in VIDEO_EXTS:
        raise InputError(
            f"{p} is not a video or image folder (extension '{p.suffix}'); "
            f"supported videos: {', '.join(VIDEO_EXTS)}"
        )
    return open_video(p, backend)


def open_image_folder(folder: Path, source_fps: float) -> FrameSource:
    """An image sequence: the folder's images in natural order, timed ``index / source_fps``."""
    ff = frame_files(folder)
    files = ff.frames
    if not files:
        raise InputError(f"folder {folder} holds no numbered images ({', '.join(IMAGE_EXTS)}, e.g. 0001.png) "
                         "to read as a sequence")
    if ff.skipped:
        log.info("%s: %d files are not frames of the sequence, skipped: %s", folder.name, len(ff.skipped),
                 ", ".join(p.name for p in ff.skipped[:5]) + (" ..." if len(ff.skipped) > 5 else ""))
    first = imread(files[0], cv2.IMREAD_UNCHANGED)
    if first is None:
        raise InputError(f"cannot read image {files[0]} (corrupt or unsupported)")
    h, w = first.shape[:2]
    return FrameSource(folder, "images", "images", (w, h), float(source_fps), len(files), files, ff.numbers,
                       ff.skipped)


def _image_frames(src: FrameSource, decode: DecodePredicate) -> Iterator[tuple[float, np.ndarray | None]]:
    fps = float(src.nominal_fps or 30.0)
    for i, f in enumerate(src.files):
        if decode is not None and not decode(i):
            yield i / fps, None
            continue
        img = imread(f, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"cannot read image {f} (corrupt or unsupported); remove it or fix it")
        if (img.shape[1], img.shape[0]) != src.size:
            raise InputError(
                f"image {f.name} is {img.shape[1]}x{img.shape[0]} but the sequence starts at "
                f"{src.size[0]}x{src.size[1]}; every frame of a folder must have one size"
            )
        yield i / fps, to_rgb(img, bgr=True)


def open_video(path: Path, backend: str = "auto") -> FrameSource:
    """Open a video with OpenCV, or PyAV when OpenCV fails or gives no timestamps (``backend="auto"``)."""
    if backend not in BACKENDS:
        raise InputError(f"unknown video backend '{backend}'; use one of {', '.join(BACKENDS)}")
    reasons = []
    if backend in ("auto", "opencv"):
        try:
            return _probe_opencv(path, require_timestamps=backend == "auto")
        except FrameTooLargeError:
            raise
        except InputError as exc:
            if backend == "opencv":
                raise InputError(f"cannot decode video {path}: {exc} (try --backend auto)") from None
            reasons.append(str(exc))
    try:
        return _probe_pyav(path)
    except FrameTooLargeError:
        raise
    except InputError as exc:
        reasons.append(str(exc))
    # The last reason is PyAV's, which is usually the more specific one.
    raise InputError(f"cannot decode video {path}: {reasons[-1]}")


def _probe_opencv(path: Path, require_timestamps: bool) -> FrameSource:
    cap = cv2.VideoCapture(video_path(path))
    try:
        if not cap.isOpened():
            raise InputError("OpenCV cannot open it")
        check_frame_size(path, cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        stamps = []
        first = None
        # Three frames are enough to see whether the backend reports timestamps at all.
        for _ in range(3):
            if not cap.grab():
                break
            stamps.append(cap.get(cv2.CAP_PROP_POS_MSEC))
            if first is None:
                ok, first = cap.retrieve()
                if not ok or first is None:
                    raise InputError("OpenCV decodes no frame")
        if first is None:
            raise InputError("OpenCV decodes no frame")
        if require_timestamps and len(stamps) > 1 and not np.all(np.diff(stamps) > 0):
            raise InputError("OpenCV reports no per-frame timestamps")
        fps = cap.get(cv2.CAP_PROP_FPS)
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        h, w = first.shape[:2]
        return FrameSource(
            path,
            "video",
            "opencv",
            (w, h),
            float(fps) if fps and fps > 0 else None,
            count if count > 0 else None,
        )
    finally:
        cap.release()


def _opencv_frames(path: Path, decode: DecodePredicate) -> Iterator[tuple[float, np.ndarray | None]]:
    cap = cv2.VideoCapture(video_path(path))
    if not cap.isOpened():
        raise InputError(f"OpenCV cannot open {path}")
    try:
        i = 0
        # grab() decodes but skips the colour conversion, so frames nobody needs cost less.
        while cap.grab():
            ts = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            frame = None
            if decode is None or decode(i):
                ok, raw = cap.retrieve()
                if not ok or raw is None:
                    log.warning("%s: OpenCV could not convert frame %d; stopping there", path.name, i)
                    return
                frame = to_rgb(raw, bgr=True)
            yield ts, frame
            i += 1
    finally:
        cap.release()


def _import_av():
    try:
        import av
    except ImportError:  # pragma: no cover - av is a declared dependency
        raise InputError("PyAV is not installed (pip install av); it reads videos OpenCV cannot") from None
    return av


def _probe_pyav(path: Path) -> FrameSource:
    av = _import_av()
    try:
        with av.open(video_path(path)) as container:
            if not container.streams.video:
                raise InputError("the file has no video stream")
            stream = container.streams.video[0]
            check_frame_size(path, stream.codec_context.width or 0, stream.codec_context.height or 0)
            rate = stream.average_rate or stream.guessed_rate
            fps = float(rate) if rate else None
            count = int(stream.frames) if stream.frames else None
            for frame in container.decode(stream):
                return FrameSource(path, "video", "pyav", (frame.width, frame.height), fps, count)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - PyAV raises many error types for damaged files
        raise InputError(_one_line(exc)) from None
    raise InputError("no frames could be decoded")


def _pyav_frames(
    path: Path, decode: DecodePredicate, nominal_fps: float | None
) -> Iterator[tuple[float, np.ndarray | None]]:
    av = _import_av()
    step = 1.0 / nominal_fps if nominal_fps else 1.0 / 30.0
    with av.open(video_path(path)) as container:
        stream = container.streams.video[0]
        start = stream.start_time
        # Timestamps relative to the stream start, as OpenCV's CAP_PROP_POS_MSEC reports them.
        t_start = float(start * stream.time_base) if start is not None and stream.time_base else 0.0
        prev = None
        it = container.decode(stream)
        i = 0
        while True:
            try:
                frame = next(it)
            except StopIteration:
                return
            except Exception as exc:  # noqa: BLE001 - a damaged tail ends the stream, it does not void it
                log.warning("%s: decoding stopped after %d frames: %s", path.name, i, _one_line(exc))
                return
            if frame.pts is not None and frame.time is not None:
                ts = float(frame.time) - t_start
            else:
                # No pts on this frame: continue at the nominal rate rather than invent a jump.
                ts = 0.0 if prev is None else prev + step
            if prev is not None and ts <= prev:
                ts = prev + 1e-6
            prev = ts
            img = None
            if decode is None or decode(i):
                img = to_rgb(frame.to_ndarray(format="rgb24"), bgr=False)
            yield ts, img
            i += 1


def iter_frames(
    path: str | Path, backend: str = "auto", source_fps: float = 30.0
) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(timestamp_s, RGB uint8 frame)`` for every frame of a video or image folder."""
    src = open_source(path, backend=backend, source_fps=source_fps)
    for ts, frame in src.frames():
        assert frame is not None  # decode=None converts every frame
        yield ts, frame


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
