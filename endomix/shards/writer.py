"""Write one shard atomically and reproducibly.

The shard is built in memory (HDF5's core driver) and written to ``<name>.tmp`` in one plain write
when complete, then renamed, so a crash never leaves a file that reads as a valid shard. HDF5 never
writes to disk itself: a full disk, the file-size limit or an I/O error can only fail that one write,
which raises a clean OSError (HDF5's own write failures surface late, in object deallocation, where
they are ignored, and end in a segfault when the interpreter flushes the half-dead file at exit). Object modification
times are switched off for the file, every group and every dataset, so the same records give the
same bytes.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from endomix.config import json_default
from endomix.errors import DiskFullError, InputError
from endomix.imagefiles import printable
from endomix.shards.clips import write_clip_meta
from endomix.shards.format import CLIPS_GROUP, FRAME_ENCODINGS, QUALITY_FIELDS, SCHEMA, SCHEMA_VERSION, ClipRecord

_DS_KW: dict[str, Any] = {"track_times": False}
_MB = 1 << 20
_HEADROOM = 2 * _MB  # HDF5 metadata, the manifest and the sidecar need a little room beyond the data


def mount_point(path: str | Path) -> str:
    """The mount point of the file system holding ``path`` (or its nearest existing parent)."""
    p = Path(os.path.abspath(path))
    while not p.exists():
        p = p.parent
    dev = p.stat().st_dev
    while p.parent != p and p.parent.stat().st_dev == dev:
        p = p.parent
    return str(p)


def disk_full(path: str | Path, needed: int, exc: BaseException | None = None) -> DiskFullError:
    """The one-line error for a full file system under ``path`` (or another write error, from ``exc``)."""
    free = shutil.disk_usage(mount_point(path)).free
    code = write_errno(exc) if exc is not None else errno.ENOSPC
    if code in (None, errno.ENOSPC, errno.EDQUOT):
        return DiskFullError(f"no space left on {mount_point(path)} (needed about {_mb(needed)} MB, {_mb(free)} MB "
                             "free); free some space or use another --out, then re-run the same command to resume")
    return write_failed(Path(path).parent, code)


def write_failed(folder: str | Path, code: int) -> DiskFullError:
    """The one-line error for a write that failed with ``code`` (EFBIG, EIO, ...) in ``folder``."""
    where = mount_point(folder)
    free = shutil.disk_usage(where).free
    why = {errno.EFBIG: "a file grew past the file-size limit (ulimit -f) or the file system's largest file",
           errno.EIO: "an I/O error (a failing disk or a lost network mount)"}.get(code, os.strerror(code))
    return DiskFullError(f"cannot write in {printable(folder)}: {why} ({_mb(free)} MB free on {where}); fix it or "
                         "use another --out, then re-run the same command to resume")


# errno values that mean "the output cannot take more bytes": the whole build stops with one line.
WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO)


def write_errno(exc: BaseException | None) -> int | None:
    """The errno of a failed write (h5py and SQLite put it only in the message), or None if it is not one."""
    if not isinstance(exc, (OSError, RuntimeError)):
        return None
    if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:
        return exc.errno
    text = str(exc)
    for code in WRITE_ERRNOS:
        if f"errno = {code}," in text or f"errno = {code} " in text or f"errno = {code})" in text \
                or os.strerror(code) in text:
            return code
    if "disk I/O error" in text:  # SQLite's words for any failed write
        return errno.EIO
    return None


def _mb(n: int) -> str:
    return f"{n / _MB:.1f}" if n < 10 * _MB else f"{n / _MB:.0f}"


def is_no_space(exc: BaseException) -> bool:
    """Whether an error (h5py reports HDF5 write failures as OSError) means the output cannot be written:
    a full disk, a quota, the file-size limit or an I/O error."""
    return write_errno(exc) is not None


def encode_frame(img: np.ndarray, encoding: str, jpeg_quality: int = 95) -> np.ndarray:
    """Encode an RGB uint8 frame as PNG or JPEG bytes (uint8 array)."""
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if encoding == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    elif encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise InputError(f"unknown frame encoding {encoding!r}; use one of {FRAME_ENCODINGS}")
    if not ok:
        raise InputError("OpenCV could not encode a frame")
    return buf.reshape(-1)


def _group(parent: h5py.Group, name: str) -> h5py.Group:
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    gid = h5py.h5g.create(parent.id, name.encode(), gcpl=gcpl)
    return h5py.Group(gid)


def _attr_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=json_default)


class ShardWriter:
    """Context manager writing :class:`ClipRecord` objects into one shard file.

    >>> with ShardWriter(path, encoding="png") as w:
    ...     w.add_clip(record)
    ...     w.set_failures([{"unit": "x", "reason": "..."}])
    """

    def __init__(self, path: str | Path, encoding: str = "png", jpeg_quality: int = 95):
        if encoding not in FRAME_ENCODINGS:
            raise InputError(f"unknown frame encoding {encoding!r}; use one of {', '.join(FRAME_ENCODINGS)}")
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.encoding = encoding
        self.jpeg_quality = jpeg_quality
        self._file: h5py.File | None = None
        self._clips: h5py.Group | None = None
        self.counts = {"clips": 0, "frames": 0, "pairs": 0, "correspondences": 0}
        self.domains: set[str] = set()
        self.label_types: set[str] = set()
        self._failures: list[dict[str, Any]] = []

    def __enter__(self) -> ShardWriter:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.tmp.exists():
            self.tmp.unlink()
        fcpl = h5py.h5p.create(h5py.h5p.FILE_CREATE)
        fcpl.set_obj_track_times(False)
        fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
        fapl.set_libver_bounds(h5py.h5f.LIBVER_V110, h5py.h5f.LIBVER_LATEST)
        fapl.set_fapl_core(1 << 20, False)  # in memory only; _finish writes the image
        fid = h5py.h5f.create(os.fsencode(self.tmp), h5py.h5f.ACC_TRUNC, fcpl=fcpl, fapl=fapl)
        self._file = h5py.File(fid)
        self._clips = _group(self._file, CLIPS_GROUP)
        return self

    def add_clip(self, rec: ClipRecord) -> None:
        """Validate and write one clip record.

        Refuses with :class:`DiskFullError` before writing when the file system has clearly too little
        room for the clip, and turns a write that fails for lack of space into the same error.
        """
        rec.validate()
        assert self._clips is not None, "use ShardWriter as a context manager"
        if rec.clip_id in self._clips:
            raise InputError(f"duplicate clip id {rec.clip_id!r} in one shard")
        encoded = None if self.encoding == "raw" else self._encode(rec.frames)
        needed = self._estimate(rec, encoded)
        if shutil.disk_usage(self.tmp.parent).free < needed + _HEADROOM:
            raise disk_full(self.tmp, needed + _HEADROOM + self._size())
        try:
            self._write_clip(rec, encoded)
        except (OSError, RuntimeError) as exc:
            if is_no_space(exc):
                raise disk_full(self.tmp, needed + _HEADROOM + self._size(), exc) from None
            raise

    def _encode(self, frames) -> list[np.ndarray]:
        """Every frame encoded, in two threads (OpenCV releases the GIL; each frame's bytes depend on
        that frame alone, and they are gathered in order)."""
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(2) as ex:
            return list(ex.map(lambda f: encode_frame(f, self.encoding, self.jpeg_quality), frames))

    @staticmethod
    def _estimate(rec: ClipRecord, encoded: list[np.ndarray] | None) -> int:
        """Bytes the clip will take: frames as encoded, masks as gzip leaves them (about 1/16), labels."""
        n, (h, w) = len(rec.frames), rec.frames[0].shape[:2]
        frames = sum(len(b) for b in encoded) if encoded is not None else n * h * w * 3
        labels = sum(len(c) for c in rec.correspondences) * 16 + len(rec.pairs) * 8 * 12 + n * 256
        return int(frames + n * h * w // 16 + labels)

    def _write_clip(self, rec: ClipRecord, encoded: list[np.ndarray] | None) -> None:
        assert self._clips is not None
        g = _group(self._clips, rec.clip_id)
        n = len(rec.frames)
        h, w = rec.frames[0].shape[:2]
        if encoded is None:
            g.create_dataset("frames", data=np.stack(rec.frames), chunks=(1, h, w, 3), **_DS_KW)
        else:
            ds = g.create_dataset("frames", shape=(n,), dtype=h5py.vlen_dtype(np.uint8), **_DS_KW)
            for i, buf in enumerate(encoded):
                ds[i] = buf
        masks = np.stack([np.asarray(m, dtype=bool) for m in rec.fov_masks]).astype(np.uint8)
        g.create_dataset("fov_masks", data=masks, chunks=(1, h, w), compression="gzip", compression_opts=4,
                         **_DS_KW)
        pairs = np.asarray(rec.pairs, dtype=np.int32).reshape(-1, 2)
        counts = np.array([len(c) for c in rec.correspondences], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        corr = (np.concatenate(rec.correspondences).astype(np.float32) if len(rec.correspondences)
                else np.zeros((0, 4), np.float32))
        g.create_dataset("pairs", data=pairs, **_DS_KW)
        g.create_dataset("corr_offsets", data=offsets, **_DS_KW)
        g.create_dataset("corr", data=corr.reshape(-1, 4), maxshape=(None, 4),
                         chunks=(max(1, min(len(corr), 65536)), 4), **_DS_KW)
        frame_ids = rec.frame_ids if rec.frame_ids is not None else np.arange(n)
        if rec.corr_quality is not None:
            qg = g.create_group("corr_quality")
            for name, dtype in QUALITY_FIELDS.items():
                vals = [np.asarray(q[name], dtype) for q in rec.corr_quality]
                qg.create_dataset(name, data=np.concatenate(vals) if vals else np.zeros(0, dtype), **_DS_KW)
        g.create_dataset("frame_ids", data=np.asarray(frame_ids, dtype=np.int64), **_DS_KW)
        if rec.K is not None:
            K = np.asarray(rec.K, dtype=np.float64)
            K = np.broadcast_to(K, (n, 3, 3)) if K.shape == (3, 3) else K
            g.create_dataset("K", data=np.ascontiguousarray(K), **_DS_KW)
        if rec.distortion is not None:
            d = np.asarray(rec.distortion, dtype=np.float64)
            d = np.broadcast_to(d, (n, d.shape[-1])) if d.ndim == 1 else d
            g.create_dataset("distortion", data=np.ascontiguousarray(d), **_DS_KW)
        if rec.camera_model:  # here, not with the other attributes: the bytes of existing shards stay the same
            g.attrs["camera_model"] = rec.camera_model
        if rec.cam_from_world is not None:
            g.create_dataset("cam_from_world", data=np.asarray(rec.cam_from_world, dtype=np.float64), **_DS_KW)
        if rec.homographies is not None:
            g.create_dataset("homographies", data=np.asarray(rec.homographies, dtype=np.float64), **_DS_KW)
        write_clip_meta(g, rec, self.encoding, h, w)
        self.counts["clips"] += 1
        self.counts["frames"] += n
        self.counts["pairs"] += len(pairs)
        self.counts["correspondences"] += int(offsets[-1])
        self.domains.add(rec.domain)
        self.label_types.add(rec.label_type)

    def set_failures(self, failures: list[dict[str, Any]]) -> None:
        """Record the work units that produced no clip, with their reasons."""
        self._failures = list(failures)

    def __exit__(self, exc_type, exc, tb) -> None:
        assert self._file is not None
        if exc_type is not None:
            self._discard()
            return
        try:
            self._finish()
        except (OSError, RuntimeError) as exc:
            size = self._size()
            self._discard()
            if is_no_space(exc):
                raise disk_full(self.tmp, size + _HEADROOM, exc) from None
            raise

    def _discard(self) -> None:
        """Close and delete the temporary file after a failure: nothing half-written stays behind."""
        assert self._file is not None
        try:
            self._file.close()
        except Exception:  # noqa: BLE001 - closing after a failed write may fail too; the file goes anyway
            pass
        self.tmp.unlink(missing_ok=True)

    def _finish(self) -> None:
        assert self._file is not None
        a = self._file.attrs
        a["schema"] = SCHEMA
        a["schema_version"] = SCHEMA_VERSION
        a["counts"] = _attr_json(self.counts)
        a["domains"] = _attr_json(sorted(self.domains))
        a["label_types"] = _attr_json(sorted(self.label_types))
        a["failures"] = _attr_json(self._failures)
        a["complete"] = True  # written last: a reader trusts a shard only with this set
        self._file.flush()
        image = self._file.id.get_file_image()
        self._image_size = len(image)
        self._file.close()
        with open(self.tmp, "wb") as fh:
            fh.write(image)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(self.tmp, self.path)

    def _size(self) -> int:
        """Bytes of the shard so far (in memory until it is written)."""
        try:
            if self._file is not None and self._file.id.valid:
                return int(self._file.id.get_filesize())
        except Exception:  # noqa: BLE001 - only an estimate for the error message
            pass
        return getattr(self, "_image_size", 0)
