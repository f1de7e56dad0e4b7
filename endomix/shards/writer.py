"""Write one shard atomically and reproducibly.

The shard is written to ``<name>.tmp`` and renamed only after the ``complete`` attribute is set and
the file is closed, so a crash never leaves a file that reads as a valid shard. Object modification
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
from endomix.shards.format import FRAME_ENCODINGS, QUALITY_FIELDS, SCHEMA, SCHEMA_VERSION, ClipRecord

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


def disk_full(path: str | Path, needed: int) -> DiskFullError:
    """The one-line error for a full file system under ``path``."""
    free = shutil.disk_usage(mount_point(path)).free
    return DiskFullError(f"no space left on {mount_point(path)} (needed about {_mb(needed)} MB, {_mb(free)} MB "
                         "free); free some space or use another --out, then re-run the same command to resume")


def _mb(n: int) -> str:
    return f"{n / _MB:.1f}" if n < 10 * _MB else f"{n / _MB:.0f}"


def is_no_space(exc: BaseException) -> bool:
    """Whether an OSError (h5py reports HDF5 write failures as OSError) means the disk is full."""
    return isinstance(exc, OSError) and (exc.errno == errno.ENOSPC or "errno = 28" in str(exc)
                                         or "No space left" in str(exc))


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
        fid = h5py.h5f.create(os.fsencode(self.tmp), h5py.h5f.ACC_TRUNC, fcpl=fcpl, fapl=fapl)
        self._file = h5py.File(fid)
        self._clips = _group(self._file, "clips")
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
        encoded = (None if self.encoding == "raw"
                   else [encode_frame(f, self.encoding, self.jpeg_quality) for f in rec.frames])
        needed = self._estimate(rec, encoded)
        if shutil.disk_usage(self.tmp.parent).free < needed + _HEADROOM:
            raise disk_full(self.tmp, needed + _HEADROOM + self.tmp.stat().st_size)
        try:
            self._write_clip(rec, encoded)
        except OSError as exc:
            if is_no_space(exc):
                raise disk_full(self.tmp, needed + _HEADROOM + self.tmp.stat().st_size) from None
            raise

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
        if rec.camera_model:
            g.attrs["camera_model"] = rec.camera_model
        if rec.cam_from_world is not None:
            g.create_dataset("cam_from_world", data=np.asarray(rec.cam_from_world, dtype=np.float64), **_DS_KW)
        if rec.homographies is not None:
            g.create_dataset("homographies", data=np.asarray(rec.homographies, dtype=np.float64), **_DS_KW)
        g.attrs["domain"] = rec.domain
        g.attrs["label_type"] = rec.label_type
        # HDF5 strings are UTF-8: a source path with undecodable bytes is stored with them as \xNN.
        g.attrs["source"] = printable(rec.source) if rec.source else ""
        g.attrs["frame_encoding"] = self.encoding
        g.attrs["height"] = h
        g.attrs["width"] = w
        g.attrs["provenance"] = _attr_json(rec.provenance)
        g.attrs["quality"] = _attr_json(rec.quality)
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
        except OSError as exc:
            size = self.tmp.stat().st_size if self.tmp.exists() else 0
            self._discard()
            if is_no_space(exc):
                raise disk_full(self.tmp, size + _HEADROOM) from None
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
        self._file.close()
        with open(self.tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(self.tmp, self.path)
