"""Random access to pairs across the shards of one or more datasets.

The index (which shard, clip and pair each global pair index is) is built once from the small
``pairs``/``corr_offsets`` arrays. HDF5 handles are opened lazily and keyed by process id, so a
:class:`ShardDataset` that was pickled into PyTorch DataLoader workers opens its own handles in
each worker instead of sharing one across a fork.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import h5py
import numpy as np

from endomix.errors import InputError
from endomix.imagefiles import imdecode
from endomix.shards.format import (
    CLIPS_GROUP,
    MANIFEST_NAME,
    MANIFEST_SCHEMA,
    READABLE_VERSIONS,
    SCHEMA,
    SCHEMA_VERSION,
    PairSample,
)

# OpenCV >= 4.11 decodes straight to RGB; older ones decode BGR and swap (the same pixels).
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


def decode_frame(buf: np.ndarray) -> np.ndarray:
    """PNG/JPEG bytes to an RGB uint8 image.

    JPEG decoding is libjpeg-turbo's own cost here whichever library calls it: PIL was slower and
    torchvision's (deprecated) ``decode_jpeg`` no faster per pair (docs/benchmarks.md, "Shard reads").
    """
    buf = np.asarray(buf, dtype=np.uint8)
    # A hostile shard may hold a decompression bomb: the header's size is checked first.
    img = imdecode(buf, _IMREAD_RGB if _IMREAD_RGB is not None else cv2.IMREAD_COLOR, "stored in a shard")
    if img is None:
        raise InputError("a stored frame could not be decoded; run `endomix verify --deep` on the dataset")
    return img if _IMREAD_RGB is not None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_manifest(dataset: str | Path) -> dict:
    """Read a dataset's manifest.json, with a clear error when it is not a dataset."""
    path = Path(dataset) / MANIFEST_NAME
    if not path.is_file():
        raise InputError(f"{dataset} is not an EndoMix dataset (no {MANIFEST_NAME}); build one with `endomix "
                         "build-synthetic`, `build-depth` or `build-sfm`, or finish a build by re-running it")
    try:
        man = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError(f"{path} is not UTF-8 text (bad byte at offset {exc.start}); it is corrupt: rebuild "
                         "the dataset by re-running its build command") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid JSON ({exc}); rebuild the dataset") from None
    if not isinstance(man, dict) or man.get("schema") != MANIFEST_SCHEMA:
        found = man.get("schema") if isinstance(man, dict) else type(man).__name__
        raise InputError(f"{path} is not an EndoMix dataset manifest (schema {found!r}, expected "
                         f"{MANIFEST_SCHEMA!r}); point at a folder built by endomix")
    if not isinstance(man.get("schema_version"), int) or not isinstance(man.get("shards"), list):
        raise InputError(f"{path} has no valid schema_version or shards list; rebuild the dataset")
    if man["schema_version"] > SCHEMA_VERSION:
        raise InputError(f"{dataset} uses schema version {man.get('schema_version')}, newer than this "
                         f"EndoMix reads ({SCHEMA_VERSION}); upgrade endomix")
    for i, entry in enumerate(man["shards"]):
        check_shard_entry(dataset, i, entry)
    return man


def check_shard_entry(dataset: str | Path, i: int, entry: object) -> None:
    """Refuse a manifest entry whose file is not a plain file name inside the dataset folder.

    Readers open ``dataset / file``: a ``..``, an absolute path or a symlink that leaves the folder would
    make them read (and verify call "ok") a file the dataset does not own.
    """
    where = f"{Path(dataset) / MANIFEST_NAME}: shards[{i}]"
    name = entry.get("file") if isinstance(entry, dict) else None
    if not isinstance(name, str) or not name:
        raise InputError(f"{where} has no file name; the manifest is corrupt: rebuild the dataset")
    if name in (".", "..") or "/" in name or "\\" in name or "\0" in name or os.path.isabs(name):
        raise InputError(f"{where}.file {name!r} is not a plain file name inside the dataset folder; the manifest "
                         "is corrupt or hostile: rebuild the dataset")
    root = os.path.realpath(dataset)
    target = os.path.realpath(os.path.join(root, name))
    if os.path.dirname(target) != root:
        raise InputError(f"{where}.file {name!r} is a symlink that leaves the dataset folder (to {target}); "
                         "shards must be files inside it: rebuild the dataset")


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file, streamed."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@lru_cache(maxsize=4096)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    # Cached per (path, size, mtime): a process hashes each shard once however many readers open it.
    return sha256_file(path)


def check_checksums(dataset: str | Path, manifest: dict | None = None) -> dict:
    """Refuse a dataset whose shards differ from the SHA-256 in its manifest; returns the manifest.

    Every reader (training, evaluation, stats) calls this before trusting the labels, so a flipped
    byte is an error instead of a silently wrong label.
    """
    man = manifest if manifest is not None else load_manifest(dataset)
    for s in man["shards"]:
        path = Path(dataset) / s["file"]
        try:
            st = path.stat()
        except OSError:
            raise InputError(f"{path} is listed in the manifest but missing; re-run the build command to "
                             "rebuild it") from None
        if st.st_size != s.get("bytes", st.st_size) or _sha256(str(path.resolve()), st.st_size,
                                                               st.st_mtime_ns) != s.get("sha256"):
            raise InputError(f"{path} differs from the SHA-256 in its manifest (corrupt or changed since the "
                             f"build); run `endomix verify {dataset}` and re-run the build command to rebuild it")
    return man


def open_shard(path: str | Path) -> h5py.File:
    """Open a finished shard read-only, refusing files that are not complete EndoMix shards."""
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path} is not a readable HDF5 shard ({exc}); re-run the build to redo it") from None
    if f.attrs.get("schema") != SCHEMA or not f.attrs.get("complete", False):
        f.close()
        raise InputError(f"{path} is not a complete EndoMix shard; re-run the build to redo it")
    if int(f.attrs.get("schema_version", 0)) not in READABLE_VERSIONS:
        version = f.attrs.get("schema_version")
        f.close()
        raise InputError(f"{path} has shard schema version {version}; this EndoMix reads versions "
                         f"{', '.join(map(str, READABLE_VERSIONS))}: upgrade endomix or rebuild the dataset")
    return f


@dataclass(frozen=True)
class _ClipRef:
    shard: int
    name: str
    domain: str
    label_type: str
    encoding: str
    pairs: np.ndarray  # (P,2) int32, cached: small, read on every access otherwise
    offsets: np.ndarray  # (P+1,) int64


class _OpenClip:
    """The datasets of one clip, looked up once per process (h5py name look-ups are slow)."""

    def __init__(self, g: h5py.Group):
        self.frames = g["frames"]
        self.masks = g["fov_masks"]
        self.corr = g["corr"]
        self.K = g["K"][()] if "K" in g else None
        self.T = g["cam_from_world"][()] if "cam_from_world" in g else None
        self.H = g["homographies"][()] if "homographies" in g else None
        self.dist = g["distortion"][()] if "distortion" in g else None  # schema version >= 2
        self.camera_model = str(g.attrs.get("camera_model", ""))
        self.quality = {k: g["corr_quality"][k] for k in g["corr_quality"]} if "corr_quality" in g else None
        self.frame_ids = g["frame_ids"][()] if "frame_ids" in g else None
        self._frame_type = h5py.h5t.py_create(self.frames.dtype)  # the vlen conversion, made once

    def frame(self, i: int) -> np.ndarray:
        """Stored frame ``i``: its encoded bytes, or the (H,W,3) pixels of a raw clip."""
        out = _read_row(self.frames, i, self._frame_type)
        return out[0] if out.dtype == object else out.reshape(self.frames.shape[1:])

    def mask(self, i: int) -> np.ndarray:
        return _read_row(self.masks, i).reshape(self.masks.shape[1:]).astype(bool)


def _read_row(ds: h5py.Dataset, i: int, mtype: h5py.h5t.TypeID | None = None) -> np.ndarray:
    """Row ``i`` of a dataset through the low-level API: the same bytes as ``ds[i]`` without h5py's
    selection machinery, which cost as much as the row itself for a vlen frame or a mask (3 of the
    4 reads of a pair). A fresh file space per call: nothing shared between threads."""
    shape = (1, *ds.shape[1:])
    fspace = ds.id.get_space()
    fspace.select_hyperslab((i,) + (0,) * (len(shape) - 1), shape)
    out = np.empty(shape, dtype=ds.dtype)
    ds.id.read(h5py.h5s.create_simple(shape), fspace, out, mtype)
    return out


class ShardDataset:
    """All pairs of one or more datasets, with random access by integer index.

    ``domains`` restricts the index to those domain names; ``label_types`` likewise.
    """

    def __init__(self, datasets: str | Path | list[str | Path], domains: list[str] | None = None,
                 label_types: list[str] | None = None):
        if isinstance(datasets, (str, Path)):
            datasets = [datasets]
        self.shard_paths: list[Path] = []
        for d in datasets:
            man = check_checksums(d)
            for s in man["shards"]:
                self.shard_paths.append(Path(d) / s["file"])
        clips: list[_ClipRef] = []
        pair_clip, pair_idx, pair_n = [], [], []
        for si, p in enumerate(self.shard_paths):
            with open_shard(p) as f:
                for name in f[CLIPS_GROUP]:
                    g = f[CLIPS_GROUP][name]
                    dom, lt = str(g.attrs["domain"]), str(g.attrs["label_type"])
                    if domains is not None and dom not in domains:
                        continue
                    if label_types is not None and lt not in label_types:
                        continue
                    offs = g["corr_offsets"][()]
                    ci = len(clips)
                    clips.append(_ClipRef(si, name, dom, lt, str(g.attrs["frame_encoding"]),
                                          g["pairs"][()].astype(np.int32).reshape(-1, 2), offs))
                    npairs = len(offs) - 1
                    pair_clip.append(np.full(npairs, ci, dtype=np.int64))
                    pair_idx.append(np.arange(npairs, dtype=np.int64))
                    pair_n.append(np.diff(offs))
        self.clips = clips
        self.pair_clip = np.concatenate(pair_clip) if pair_clip else np.zeros(0, np.int64)
        self.pair_index = np.concatenate(pair_idx) if pair_idx else np.zeros(0, np.int64)
        self.pair_num_corr = np.concatenate(pair_n) if pair_n else np.zeros(0, np.int64)
        self._handles: dict[int, h5py.File] = {}
        self._open_clips: dict[int, _OpenClip] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.pair_clip)

    @property
    def domains(self) -> list[str]:
        """Domain names present, sorted."""
        return sorted({c.domain for c in self.clips})

    def pair_domains(self) -> np.ndarray:
        """Domain name of every pair (object array), for samplers."""
        names = np.array([c.domain for c in self.clips], dtype=object)
        return names[self.pair_clip] if len(self.pair_clip) else np.zeros(0, dtype=object)

    def _file(self, shard: int) -> h5py.File:
        if os.getpid() != self._pid:  # forked into a worker: never reuse the parent's handles
            self._handles = {}
            self._open_clips = {}
            self._pid = os.getpid()
        f = self._handles.get(shard)
        if f is None:
            f = open_shard(self.shard_paths[shard])
            self._handles[shard] = f
        return f

    def _clip(self, ci: int) -> _OpenClip:
        if os.getpid() != self._pid:
            self._file(0)  # resets the per-process caches
        oc = self._open_clips.get(ci)
        if oc is None:
            ref = self.clips[ci]
            oc = _OpenClip(self._file(ref.shard)[CLIPS_GROUP][ref.name])
            self._open_clips[ci] = oc
        return oc

    @staticmethod
    def _frame(oc: _OpenClip, i: int, encoding: str) -> np.ndarray:
        data = oc.frame(i)
        return data if encoding == "raw" else decode_frame(data)

    def pair(self, index: int) -> PairSample:
        """Read pair ``index``: both frames (decoded), masks, correspondences and geometry."""
        if not 0 <= index < len(self):
            raise IndexError(f"pair index {index} out of range [0, {len(self)})")
        ci = int(self.pair_clip[index])
        ref = self.clips[ci]
        p = int(self.pair_index[index])
        oc = self._clip(ci)
        s, t = int(ref.pairs[p, 0]), int(ref.pairs[p, 1])
        o0, o1 = int(ref.offsets[p]), int(ref.offsets[p + 1])
        corr = oc.corr[o0:o1] if o1 > o0 else np.zeros((0, 4), np.float32)
        return PairSample(
            image_s=self._frame(oc, s, ref.encoding),
            image_t=self._frame(oc, t, ref.encoding),
            mask_s=oc.mask(s),
            mask_t=oc.mask(t),
            corr=np.asarray(corr, dtype=np.float32),
            domain=ref.domain,
            label_type=ref.label_type,
            clip_id=ref.name,
            frames=(s, t),
            K_s=None if oc.K is None else oc.K[s],
            K_t=None if oc.K is None else oc.K[t],
            pose_s=None if oc.T is None else oc.T[s],
            pose_t=None if oc.T is None else oc.T[t],
            homography=None if oc.H is None else oc.H[p],
            camera_model=oc.camera_model,
            dist_s=None if oc.dist is None else oc.dist[s],
            dist_t=None if oc.dist is None else oc.dist[t],
            quality=None if oc.quality is None else {k: np.asarray(v[o0:o1]) for k, v in oc.quality.items()},
            frame_ids=None if oc.frame_ids is None else (int(oc.frame_ids[s]), int(oc.frame_ids[t])),
        )

    def __getitem__(self, index: int) -> PairSample:
        return self.pair(index)

    def close(self) -> None:
        """Close every open handle of this process."""
        self._open_clips = {}
        for f in self._handles.values():
            f.close()
        self._handles = {}

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_handles"] = {}  # handles never cross a pickle
        state["_open_clips"] = {}
        return state
