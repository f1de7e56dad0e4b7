"""`endomix export`: a build-sfm dataset in the layouts other tools read (docs/interop.md).

- ``ddl``: per clip, Liu et al.'s SfM training layout (:mod:`endomix.labels.sfm.ddl`), which the
  EndoMatcher authors' trainer reads, from the clip's COLMAP model (``DATASET/colmap/<clip_id>``)
  and the registered frames of its shard. A camera with distortion is undistorted to a pinhole
  camera with the same K (frames and mask resampled), since the layout has no distortion.
- ``colmap``: per clip, the model (``*.bin``), ``database.db`` and an ``images`` link, as build-sfm
  wrote them (docs/sfm.md, "COLMAP export"), the link re-made for the new place (or the registered
  frames written there when the clip's frames cannot be found).
- ``hloc``: per clip, ``features.h5`` / ``matches.h5`` in hloc's layout and a ``pairs.txt``, from the
  seed cache that ``build-sfm --keep-cache`` kept (``DATASET/cache/<clip_id>`` or ``--cache-dir``).

Every clip's folder is written to a temporary name and renamed when complete; ``export.json``
(what was written, from what, and the conventions) is written last.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from endomix.errors import InputError

log = logging.getLogger(__name__)

FORMATS = ("ddl", "colmap", "hloc")
INDEX_NAME = "export.json"
CLIP_INFO = "endomix_export.json"
# camera_intrinsics_per_view holds K as we keep it (pixel centres at integer coordinates): the
# authors' code projects with it and indexes pixels by rounding, and model_io.read_model reads it so
# (docs/interop.md).
DDL_PRINCIPAL_POINT = "integer pixel centres"


@dataclass
class SfmClip:
    """One SfM clip of a dataset, as stored: registered frames, their clip frame indices and poses."""

    clip_id: str
    shard: Path
    frame_ids: np.ndarray
    K: np.ndarray
    camera_model: str
    dist: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int
    provenance: dict[str, Any]
    quality: dict[str, Any]
    _frames: list[np.ndarray] | None = field(default=None, repr=False)
    _mask: np.ndarray | None = field(default=None, repr=False)

    def load_images(self) -> tuple[list[np.ndarray], np.ndarray]:
        """The stored (registered) frames, RGB uint8, and the clip's FOV mask (bool)."""
        if self._frames is None:
            from endomix.shards.clips import read_fov_masks, read_frames
            from endomix.shards.reader import open_shard

            with open_shard(self.shard) as f:
                frames = read_frames(f, self.clip_id)
                self._mask = read_fov_masks(f, self.clip_id, 0)
            self._frames = frames
        return self._frames, self._mask  # type: ignore[return-value]

    @property
    def frame_numbers_from(self) -> str:
        """Where :attr:`frame_numbers` come from: ``source_frame_indices`` when the provenance has them
        for every stored frame, increasing (a clip at a higher rate than its video repeats source
        frames, which one file name per frame cannot hold), else ``clip_frame_indices``."""
        src = self.provenance.get("source_frame_indices")
        if src is not None and len(src) == len(self.frame_ids) and np.all(np.diff(np.asarray(src)) > 0):
            return "source_frame_indices"
        return "clip_frame_indices"

    @property
    def frame_numbers(self) -> np.ndarray:
        """Frame numbers of the stored frames: the source (video) frame numbers, else the clip frame
        indices (:attr:`frame_numbers_from`)."""
        if self.frame_numbers_from == "source_frame_indices":
            return np.asarray(self.provenance["source_frame_indices"], np.int64)
        return self.frame_ids.astype(np.int64)

    @property
    def video(self) -> str:
        return str((self.provenance.get("clip") or {}).get("source") or "")


def sfm_clips(dataset: str | Path) -> list[SfmClip]:
    """Every SfM-labelled clip of a dataset (checksums checked first), in manifest order."""
    from endomix.shards.clips import iter_clip_meta
    from endomix.shards.reader import check_checksums

    root = Path(dataset)
    man = check_checksums(root)
    out: list[SfmClip] = []
    others = 0
    for s in man["shards"]:
        for m in iter_clip_meta(root / s["file"]):
            if m.label_type != "sfm" or m.cam_from_world is None:
                others += 1
                continue
            n_dist = m.distortion.shape[1] if m.distortion is not None else 0
            out.append(SfmClip(
                clip_id=m.clip_id, shard=root / s["file"], frame_ids=np.asarray(m.frame_ids, np.int64),
                K=np.asarray(m.K[0], np.float64), camera_model=m.camera_model or "PINHOLE",
                dist=np.asarray(m.distortion[0], np.float64) if n_dist else np.zeros(0),
                cam_from_world=np.asarray(m.cam_from_world, np.float64), width=m.width, height=m.height,
                provenance=m.provenance, quality=m.quality))
    if not out:
        raise InputError(f"{dataset} holds no SfM clips ({others} other clip(s)); export reads datasets built "
                         "by `endomix build-sfm`")
    return out


# ----------------------------------------------------------------------------- folders


def _fresh_tmp(out: Path, name: str) -> Path:
    tmp = out / f".tmp-{name.replace('/', '_')}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    return tmp


def _commit(tmp: Path, final: Path) -> None:
    """Rename a completed temporary folder into place, replacing an earlier export of it."""
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.is_symlink() or final.is_file():
        final.unlink()
    elif final.exists():
        shutil.rmtree(final)
    tmp.rename(final)


def _link_or_write_images(clip: SfmClip, dest: Path, final: Path, linked_from: Path | None) -> str:
    """``dest/images``: a relative link to the clip's frames (named as COLMAP's images) if they can be
    found, else the stored registered frames written there as PNG. Returns ``link`` or ``frames``."""
    import cv2

    target = None
    if linked_from is not None and linked_from.exists():
        target = linked_from.resolve()
    if target is not None and target.is_dir():
        (dest / "images").symlink_to(os.path.relpath(target, final))
        return "link"
    frames, _ = clip.load_images()
    (dest / "images").mkdir()
    for fid, img in zip(clip.frame_ids, frames, strict=True):
        cv2.imwrite(str(dest / "images" / f"{int(fid):06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return "frames"


# ----------------------------------------------------------------------------- ddl


def undistortion_maps(K: np.ndarray, model: str, dist: np.ndarray, width: int,
                      height: int) -> tuple[np.ndarray, np.ndarray] | None:
    """cv2.remap maps from a pinhole camera with the same K to the distorted image, or None when the
    camera has no distortion. Our pixel convention on both sides (OpenCV's too)."""
    from endomix.labels.sfm import colmap

    dist = np.asarray(dist, np.float64).reshape(-1)
    if not len(dist) or not np.any(dist):
        return None
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    v = (ys - K[1, 2]) / K[1, 1]
    u = (xs - K[0, 2] - K[0, 1] * v) / K[0, 0]
    ud, vd = colmap.distort_normalized(u, v, model, dist)
    mx = K[0, 0] * ud + K[0, 1] * vd + K[0, 2]
    my = K[1, 1] * vd + K[1, 2]
    return mx.astype(np.float32), my.astype(np.float32)


def _pinhole_params(K: np.ndarray) -> list[float]:
    """fx, fy, cx, cy of the layout's pinhole camera: K's, pixel centres at integer coordinates."""
    return [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]


def ddl_folder_names(clips: list[SfmClip]) -> dict[str, str]:
    """``bag_<video>/_start_<first>_end_<last>_stride_<k>_segment_<n>`` per clip: one bag per source
    video (1-based, sorted), segments numbered within their video by first frame."""
    videos = sorted({c.video for c in clips})
    names: dict[str, str] = {}
    for vi, video in enumerate(videos, start=1):
        mine = sorted((c for c in clips if c.video == video), key=lambda c: (int(c.frame_numbers[0]), c.clip_id))
        for seg, c in enumerate(mine):
            n = c.frame_numbers
            stride = int(np.min(np.diff(n))) if len(n) > 1 else 1
            names[c.clip_id] = f"bag_{vi}/_start_{int(n[0]):06d}_end_{int(n[-1]):06d}_stride_{stride}_segment_{seg}"
    return names


def export_ddl_clip(clip: SfmClip, model_dir: Path, out: Path, folder: str, jpeg_quality: int = 95) -> dict[str, Any]:
    """Write one clip in Liu et al.'s layout at ``out/folder``; returns its index entry."""
    import cv2

    from endomix.labels.sfm import ddl
    from endomix.labels.sfm.colmap import load_model

    model = load_model(model_dir, clip.width, clip.height)
    if not np.array_equal(model.frame_ids, clip.frame_ids):
        raise InputError(f"{model_dir}: the model's registered frames differ from the shard's clip {clip.clip_id}; "
                         "the dataset and its colmap/ folder are from different builds: rebuild it")
    number = dict(zip(clip.frame_ids.tolist(), clip.frame_numbers.tolist(), strict=True))
    frames, mask = clip.load_images()
    maps = undistortion_maps(model.K, model.camera_model, model.dist, clip.width, clip.height)
    tmp = _fresh_tmp(out, folder)
    for fid, img in zip(clip.frame_ids, frames, strict=True):
        if maps is not None:
            img = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        cv2.imwrite(str(tmp / ddl.frame_name(number[int(fid)])), cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    m = mask.astype(np.uint8) * 255
    if maps is not None:
        m = cv2.remap(m, maps[0], maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cv2.imwrite(str(tmp / ddl.MASK), m)
    numbers = [number[int(f)] for f in model.frame_ids]
    world_from_cam = np.linalg.inv(model.cam_from_world)
    o = model.track_offsets
    views = [sorted({number[int(f)] for f in model.track_frames[o[p]:o[p + 1]]}) for p in range(len(model.points3D))]
    texts = {
        ddl.INTRINSICS: ddl.intrinsics_text(_pinhole_params(model.K)),
        ddl.MOTION_YAML: ddl.motion_from_world_from_cam(world_from_cam),
        ddl.VISIBLE: ddl.indexes_text(numbers),
        ddl.SELECTED: ddl.indexes_text(numbers),
        ddl.STRUCTURE: ddl.structure_text(model.points3D),
        ddl.VIEWS_PER_POINT: ddl.views_per_point_text(views),
    }
    for name, text in texts.items():
        (tmp / name).write_text(text)
    entry = {"clip": clip.clip_id, "folder": folder, "views": len(numbers), "points": int(len(model.points3D)),
             "frame_numbers": numbers, "frame_numbers_from": clip.frame_numbers_from,
             "clip_frame_indices": model.frame_ids.tolist(),
             "camera_model": model.camera_model, "dist": model.dist.tolist(), "undistorted": maps is not None,
             "K": model.K.tolist(), "width": clip.width, "height": clip.height, "video": clip.video}
    (tmp / CLIP_INFO).write_text(json.dumps(entry, indent=2, sort_keys=True))
    _commit(tmp, out / folder)
    return entry


# ----------------------------------------------------------------------------- colmap


def export_colmap_clip(clip: SfmClip, model_dir: Path, out: Path) -> dict[str, Any]:
    """Copy build-sfm's COLMAP export of one clip to ``out/<clip_id>`` with a fresh ``images`` link."""
    from endomix.labels.sfm.colmap import load_model

    load_model(model_dir, clip.width, clip.height)  # a readable model, or a one-line error
    tmp = _fresh_tmp(out, clip.clip_id)
    files = []
    for p in sorted(model_dir.iterdir()):
        if p.name == "images" or not p.is_file():
            continue
        shutil.copyfile(p, tmp / p.name)
        files.append(p.name)
    images = _link_or_write_images(clip, tmp, out / clip.clip_id, model_dir / "images")
    _commit(tmp, out / clip.clip_id)
    return {"clip": clip.clip_id, "folder": clip.clip_id, "files": files, "images": images,
            "database": "database.db" in files}


# ----------------------------------------------------------------------------- hloc


def export_hloc_clip(clip: SfmClip, cache: Path, model_dir: Path | None, out: Path) -> dict[str, Any]:
    """hloc's ``features.h5`` / ``matches.h5`` (and ``pairs.txt``) of one clip from its seed cache.

    Keypoints stay as they are: hloc, like us, puts pixel centres at integer coordinates (its
    ``triangulation.import_features`` adds COLMAP's 0.5 when writing a database). ``descriptors``
    (D,N) are written where the seed matcher has them (DISK, ALIKED; not SIFT or dense matchers).
    """
    import h5py

    from endomix.features.cache import FEATURES_H5, KEY_ATTR, MATCHES_H5

    fin, min_ = cache / FEATURES_H5, cache / MATCHES_H5
    if not fin.is_file() or not min_.is_file():
        raise InputError(f"clip {clip.clip_id}: no seed cache at {cache} (features.h5, matches.h5); rebuild with "
                         "`endomix build-sfm ... --keep-cache` (or pass the build's --cache-dir)")
    tmp = _fresh_tmp(out, clip.clip_id)
    n_feat = n_pairs = 0
    with h5py.File(fin, "r") as src, h5py.File(tmp / FEATURES_H5, "w") as dst:
        key = json.loads(src.attrs.get(KEY_ATTR, "{}"))
        if key.get("matcher") not in (None, clip.provenance.get("matcher")):
            log.warning("%s: the seed cache is of matcher %s, the clip was built with %s", clip.clip_id,
                        key.get("matcher"), clip.provenance.get("matcher"))
        for name in sorted(src):
            g, h = src[name], dst.create_group(name)
            for k in ("keypoints", "scores", "descriptors", "image_size"):
                if k in g:
                    h.create_dataset(k, data=np.asarray(g[k]))
            n_feat += 1
    pairs = []
    with h5py.File(min_, "r") as src, h5py.File(tmp / MATCHES_H5, "w") as dst:
        for n0 in sorted(src):
            for n1 in sorted(src[n0]):
                g, h = src[n0][n1], dst.require_group(n0).create_group(n1)
                h.create_dataset("matches0", data=np.asarray(g["matches0"], np.int32))
                h.create_dataset("matching_scores0", data=np.asarray(g["matching_scores0"], np.float32))
                pairs.append(f"{n0} {n1}")
                n_pairs += 1
    (tmp / "pairs.txt").write_text("".join(p + "\n" for p in pairs))
    images = _link_or_write_images(clip, tmp, out / clip.clip_id, model_dir / "images" if model_dir else None)
    _commit(tmp, out / clip.clip_id)
    return {"clip": clip.clip_id, "folder": clip.clip_id, "images": n_feat, "pairs": n_pairs,
            "descriptors": _has_descriptors(out / clip.clip_id / FEATURES_H5), "image_files": images}


def _has_descriptors(path: Path) -> bool:
    import h5py

    with h5py.File(path, "r") as f:
        return any("descriptors" in f[n] for n in f)


# ----------------------------------------------------------------------------- the dataset


CONVENTIONS = {
    "ddl": {"poses": "motion.yaml: camera-to-world, position x y z, orientation quaternion x y z w",
            "intrinsics": "camera_intrinsics_per_view: fx fy cx cy of a pinhole camera, pixel centres at integer "
                          "coordinates (as the authors' code indexes pixels: by rounding the projection)",
            "frames": "%08d.jpg named by source frame number (clip.json source_frame_indices)",
            "distortion": "a camera with distortion is undistorted to a pinhole camera with the same K"},
    "colmap": {"pixels": "COLMAP's own (pixel centres at +0.5), as build-sfm wrote them"},
    "hloc": {"pixels": "keypoints with pixel centres at integer coordinates, hloc's own convention (hloc adds "
                       "0.5 when it writes a COLMAP database)",
             "dtypes": "matches0 int32 (hloc writes int16; its readers take any integer type), "
                       "matching_scores0 float32"},
}


def export_dataset(dataset: str | Path, fmt: str, out: str | Path, cache_dir: str | Path | None = None,
                   clips: list[str] | None = None, jpeg_quality: int = 95) -> dict[str, Any]:
    """Export every SfM clip of ``dataset`` (or those named in ``clips``) in ``fmt`` into ``out``.

    Returns the index written to ``out/export.json``: format, dataset, conventions, one entry per
    clip written and ``failures`` (``{"clip", "error"}``) for the clips that could not be exported
    (the others are written). Raises InputError when none could.
    """
    if fmt not in FORMATS:
        raise InputError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    root = Path(dataset)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is an existing file, but a folder is written there; choose another path")
    if out.resolve() == root.resolve() or root.resolve() in out.resolve().parents:
        raise InputError(f"--out {out} is inside the dataset {root}; export to another folder")
    found = sfm_clips(root)
    if clips:
        unknown = sorted(set(clips) - {c.clip_id for c in found})
        if unknown:
            raise InputError(f"clip {unknown[0]} is not an SfM clip of {dataset}; its clips: "
                             f"{', '.join(c.clip_id for c in found)}")
        found = [c for c in found if c.clip_id in clips]
    out.mkdir(parents=True, exist_ok=True)
    cache_root = Path(cache_dir) if cache_dir is not None else root / "cache"
    names = ddl_folder_names(found) if fmt == "ddl" else {}
    entries, failures = [], []
    from endomix.progress import progress

    for clip in progress(found, desc=f"export {fmt}", total=len(found)):
        model_dir = root / "colmap" / clip.clip_id
        try:
            imported = (clip.provenance.get("imported_model") or {}).get("path")
            if imported and not model_dir.is_dir():
                raise InputError(f"clip {clip.clip_id} was imported from {imported} (build-sfm --from-model): that "
                                 "reconstruction is its model; export the datasets that build-sfm reconstructed")
            if fmt != "hloc" and not (model_dir / "images.bin").is_file():
                raise InputError(f"clip {clip.clip_id}: no COLMAP model at {model_dir}; rebuild the dataset with "
                                 "export_colmap = true (the default)")
            if fmt == "ddl":
                entries.append(export_ddl_clip(clip, model_dir, out, names[clip.clip_id], jpeg_quality))
            elif fmt == "colmap":
                entries.append(export_colmap_clip(clip, model_dir, out))
            else:
                entries.append(export_hloc_clip(clip, cache_root / clip.clip_id,
                                                model_dir if model_dir.is_dir() else None, out))
            log.info("%s: exported to %s", clip.clip_id, out / entries[-1]["folder"])
        except InputError as exc:
            log.warning("%s", exc)
            failures.append({"clip": clip.clip_id, "error": str(exc)})
    index = {"schema": "endomix.export", "schema_version": 1, "format": fmt, "dataset": str(root.resolve()),
             "conventions": CONVENTIONS[fmt], "clips": entries, "failures": failures}
    from endomix.paths import atomic_write

    atomic_write(out / INDEX_NAME, json.dumps(index, indent=2, sort_keys=True), out / (INDEX_NAME + ".tmp"))
    if not entries:
        raise InputError(f"no clip could be exported ({len(failures)} failed); first: {failures[0]['error']}")
    return index
