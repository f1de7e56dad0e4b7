"""One clip of a shard, read and written by name: the only module outside the reader, writer and
verifier that knows a clip group's HDF5 layout (docs/format.md, "Shard").

A shard holds one group per clip under ``/clips``. What a report, an export or a training split needs
to know about a clip without touching its frames is a :class:`ClipMeta`: the group's attributes
(domain, label type, source, frame encoding, image size, camera model, and the provenance and quality
records, stored as JSON) and its small arrays (frame ids, pairs, correspondence offsets, K, distortion,
poses, homographies). The large arrays (frames, FOV masks, correspondences and their per-label
quality) are read on request by :func:`read_frame`, :func:`read_fov_masks`, :func:`read_corr` and
:func:`read_corr_quality`. :func:`write_clip_meta` is the writer's side of the attributes.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from endomix.config import json_default
from endomix.errors import InputError
from endomix.imagefiles import printable
from endomix.shards.format import CLIPS_GROUP, ClipRecord
from endomix.shards.reader import decode_frame, open_shard


@dataclass(frozen=True, eq=False)
class ClipMeta:
    """What a shard stores about one clip, short of its frames, masks and labels.

    Arrays are as stored: ``frame_ids`` int64 ``(N,)`` (the source frame index of each stored frame),
    ``pairs`` int32 ``(P,2)``, ``corr_offsets`` int64 ``(P+1,)`` (pair p owns correspondence rows
    ``corr_offsets[p]:corr_offsets[p+1]``); ``K`` ``(N,3,3)``, ``distortion`` ``(N,k)``,
    ``cam_from_world`` ``(N,4,4)`` and ``homographies`` ``(P,3,3)`` are None where the clip has none.
    ``camera_model`` is ``""`` in version 1 shards.
    """

    shard: Path
    clip_id: str
    domain: str
    label_type: str
    source: str
    frame_encoding: str
    width: int
    height: int
    n_frames: int
    frame_ids: np.ndarray
    pairs: np.ndarray
    corr_offsets: np.ndarray
    camera_model: str = ""
    K: np.ndarray | None = None
    distortion: np.ndarray | None = None
    cam_from_world: np.ndarray | None = None
    homographies: np.ndarray | None = None
    has_corr_quality: bool = False
    provenance: dict[str, Any] = field(default_factory=dict)
    quality: dict[str, Any] = field(default_factory=dict)

    @property
    def n_pairs(self) -> int:
        return int(len(self.corr_offsets) - 1)

    @property
    def corr_per_pair(self) -> np.ndarray:
        """Correspondences of each pair, int64 ``(P,)``."""
        return np.diff(self.corr_offsets).astype(np.int64)


def clip_ids(f: h5py.File) -> list[str]:
    """The clip ids of an open shard, in stored order."""
    return list(f[CLIPS_GROUP])


def _clip_group(f: h5py.File, clip_id: str) -> h5py.Group:
    clips = f[CLIPS_GROUP]
    if clip_id not in clips:
        raise InputError(f"{f.filename} holds no clip {clip_id!r}; check the clip id or rebuild the dataset")
    return clips[clip_id]


def _json_attr(g: h5py.Group, name: str, clip_id: str, shard: str) -> dict[str, Any]:
    try:
        value = json.loads(g.attrs.get(name, "{}"))
    except (TypeError, json.JSONDecodeError):
        value = None
    if not isinstance(value, dict):
        raise InputError(f"{shard}: clip {clip_id}'s {name} attribute is not a JSON object; the shard is "
                         "corrupt: run `endomix verify` and rebuild the dataset")
    return value


def _optional(g: h5py.Group, name: str) -> np.ndarray | None:
    return g[name][()] if name in g else None


def read_clip_meta(f: h5py.File, clip_id: str) -> ClipMeta:
    """The :class:`ClipMeta` of clip ``clip_id`` of an open shard (:func:`~endomix.shards.reader.open_shard`)."""
    g = _clip_group(f, clip_id)
    shard = str(f.filename)
    n = int(g["frames"].shape[0])
    return ClipMeta(
        shard=Path(shard),
        clip_id=str(clip_id),
        domain=str(g.attrs["domain"]),
        label_type=str(g.attrs["label_type"]),
        source=str(g.attrs.get("source", "") or ""),
        frame_encoding=str(g.attrs["frame_encoding"]),
        width=int(g.attrs["width"]),
        height=int(g.attrs["height"]),
        n_frames=n,
        # every writer stores frame_ids; its default is the clip's own frame order
        frame_ids=g["frame_ids"][()] if "frame_ids" in g else np.arange(n, dtype=np.int64),
        pairs=g["pairs"][()],
        corr_offsets=g["corr_offsets"][()],
        camera_model=str(g.attrs.get("camera_model", "")),
        K=_optional(g, "K"),
        distortion=_optional(g, "distortion"),
        cam_from_world=_optional(g, "cam_from_world"),
        homographies=_optional(g, "homographies"),
        has_corr_quality="corr_quality" in g,
        provenance=_json_attr(g, "provenance", clip_id, shard),
        quality=_json_attr(g, "quality", clip_id, shard),
    )


def iter_clip_meta(shard_path: str | Path) -> Iterator[ClipMeta]:
    """Every clip of one shard file as :class:`ClipMeta` (the shard is opened and checked first)."""
    with open_shard(shard_path) as f:
        for cid in clip_ids(f):
            yield read_clip_meta(f, cid)


def read_corr(f: h5py.File, clip_id: str) -> np.ndarray:
    """All correspondences of a clip, float32 ``(M,4)`` rows ``x_s, y_s, x_t, y_t``."""
    return _clip_group(f, clip_id)["corr"][()]


def read_corr_quality(f: h5py.File, clip_id: str) -> dict[str, np.ndarray] | None:
    """The per-label quality of a clip (the ``QUALITY_FIELDS`` it stores, one value per
    correspondence row), or None when it stores none (synthetic and depth labels, older shards)."""
    g = _clip_group(f, clip_id)
    if "corr_quality" not in g:
        return None
    return {k: g["corr_quality"][k][()] for k in g["corr_quality"]}


def read_fov_masks(f: h5py.File, clip_id: str, index: int | None = None) -> np.ndarray:
    """A clip's FOV masks, bool ``(N,H,W)``, or only mask ``index`` ``(H,W)``."""
    ds = _clip_group(f, clip_id)["fov_masks"]
    return (ds[()] if index is None else ds[index]).astype(bool)


def read_frame(f: h5py.File, clip_id: str, i: int) -> np.ndarray:
    """Stored frame ``i`` of a clip, decoded: RGB uint8 ``(H,W,3)``."""
    g = _clip_group(f, clip_id)
    data = g["frames"][i]
    return np.asarray(data) if str(g.attrs["frame_encoding"]) == "raw" else decode_frame(data)


def read_frames(f: h5py.File, clip_id: str) -> list[np.ndarray]:
    """Every stored frame of a clip, decoded (RGB uint8)."""
    n = int(_clip_group(f, clip_id)["frames"].shape[0])
    return [read_frame(f, clip_id, i) for i in range(n)]


def write_clip_meta(g: h5py.Group, rec: ClipRecord, encoding: str, height: int, width: int) -> None:
    """Write a clip's attributes (the :class:`ClipMeta` fields that are not arrays) to its group, after
    its datasets. ``camera_model`` is the exception: the writer sets it next to ``K`` and
    ``distortion``, where every existing shard has it (moving it changes the file's bytes)."""
    g.attrs["domain"] = rec.domain
    g.attrs["label_type"] = rec.label_type
    # HDF5 strings are UTF-8: a source path with undecodable bytes is stored with them as \xNN.
    g.attrs["source"] = printable(rec.source) if rec.source else ""
    g.attrs["frame_encoding"] = encoding
    g.attrs["height"] = height
    g.attrs["width"] = width
    g.attrs["provenance"] = json.dumps(rec.provenance, sort_keys=True, default=json_default)
    g.attrs["quality"] = json.dumps(rec.quality, sort_keys=True, default=json_default)
