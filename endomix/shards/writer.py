"""Write one shard atomically and reproducibly.

The shard is written to ``<name>.tmp`` and renamed only after the ``complete`` attribute is set and
the file is closed, so a crash never leaves a file that reads as a valid shard. Object modification
times are switched off for the file, every group and every dataset, so the same records give the
same bytes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from endomix.errors import InputError
from endomix.shards.format import FRAME_ENCODINGS, QUALITY_FIELDS, SCHEMA, SCHEMA_VERSION, ClipRecord

_DS_KW: dict[str, Any] = {"track_times": False}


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
    return json.dumps(obj, sort_keys=True, default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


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
        fid = h5py.h5f.create(str(self.tmp).encode(), h5py.h5f.ACC_TRUNC, fcpl=fcpl, fapl=fapl)
        self._file = h5py.File(fid)
        self._clips = _group(self._file, "clips")
        return self

    def add_clip(self, rec: ClipRecord) -> None:
        """Validate and write one clip record."""
        rec.validate()
        assert self._clips is not None, "use ShardWriter as a context manager"
        if rec.clip_id in self._clips:
            raise InputError(f"duplicate clip id {rec.clip_id!r} in one shard")
        g = _group(self._clips, rec.clip_id)
        n = len(rec.frames)
        h, w = rec.frames[0].shape[:2]
        if self.encoding == "raw":
            g.create_dataset("frames", data=np.stack(rec.frames), chunks=(1, h, w, 3), **_DS_KW)
        else:
            ds = g.create_dataset("frames", shape=(n,), dtype=h5py.vlen_dtype(np.uint8), **_DS_KW)
            for i, f in enumerate(rec.frames):
                ds[i] = encode_frame(f, self.encoding, self.jpeg_quality)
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
        if rec.cam_from_world is not None:
            g.create_dataset("cam_from_world", data=np.asarray(rec.cam_from_world, dtype=np.float64), **_DS_KW)
        if rec.homographies is not None:
            g.create_dataset("homographies", data=np.asarray(rec.homographies, dtype=np.float64), **_DS_KW)
        g.attrs["domain"] = rec.domain
        g.attrs["label_type"] = rec.label_type
        g.attrs["source"] = rec.source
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
            self._file.close()
            self.tmp.unlink(missing_ok=True)
            return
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
