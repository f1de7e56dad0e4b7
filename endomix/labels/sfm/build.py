"""`build-sfm`: clips -> seed matches -> COLMAP -> back-projected labels -> shards.

``build_sfm`` builds a dataset with one clip per shard, so an interrupted build redoes only
unfinished clips; ``produce_sfm`` is its producer, running the per-clip pipeline
(:func:`~endomix.labels.sfm.pipeline.reconstruct_clip`). Each reconstruction is also exported in
COLMAP's format to ``DATASET/colmap/<clip_id>/``. Seed features and matches are cached per clip in
hloc's layout under ``DATASET/cache/<clip_id>/`` (or ``cache_dir``; ``seed_cache``), reused by re-runs
with the same matcher settings and removed when the clip's shard is complete unless ``keep_cache``.

The jobs around it have their own modules: ``seed`` (the seed matcher and its device, the seed
stage), ``seed_cache``, ``pipeline`` (one clip), ``intrinsics`` (trusting the camera, recording it),
``shared_camera`` (one camera per video) and ``endomix.ingest.clips.raw`` (videos and image folders
clipped first). Their public names used by the CLI, tests and benchmarks are re-exported here.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.executors import ExecutorConfig
from endomix.labels.sfm.config import SfmConfig, is_flat, nest_flat
from endomix.labels.sfm.intrinsics import FIXED, focal_check, record_intrinsics, trust_intrinsics
from endomix.labels.sfm.pipeline import ClipResult, calibrate_clip, map_clip, reconstruct_clip
from endomix.labels.sfm.seed import SeedStage, check_seed, resolve_seed, seed_stage
from endomix.labels.sfm.seed_cache import cache_key, clip_sha256
from endomix.labels.sfm.shared_camera import share_cameras
from endomix.shards.format import ClipRecord

__all__ = ["CACHE_DIR", "CAMERA_DIR", "COLMAP_DIR", "FIXED", "ClipResult", "ProducerConfig", "SeedStage",
           "build_sfm", "cache_key", "calibrate_clip", "clip_sha256", "focal_check", "map_clip", "prefetch_seed",
           "produce_sfm", "reconstruct_clip", "record_intrinsics", "resolve_seed", "seed_stage", "share_cameras",
           "trust_intrinsics", "upgrade_flat_build_key"]

log = logging.getLogger(__name__)

COLMAP_DIR = "colmap"
CACHE_DIR = "cache"
CAMERA_DIR = "camera"  # per-clip calibration results of the shared cameras (resumable)


@dataclass(frozen=True)
class ProducerConfig:
    """What the producer needs beyond the clip: the SfM config, where to export COLMAP models and cache."""

    sfm: SfmConfig
    colmap_dir: str | None = None
    cache_dir: str | None = None


def produce_sfm(unit: dict[str, Any], rng: np.random.Generator, config: ProducerConfig) -> list[ClipRecord]:
    """The builder's producer: one clip folder in, one ClipRecord out (or InputError with the reason)."""
    seed = int(rng.integers(0, 2**31 - 1))
    export = None
    if config.colmap_dir is not None and config.sfm.export_colmap:
        export = Path(config.colmap_dir) / f".{unit['id']}.tmp"
        shutil.rmtree(export, ignore_errors=True)
    cache = Path(config.cache_dir) / unit["id"] if config.cache_dir is not None else None
    try:
        res = reconstruct_clip(unit["path"], config.sfm, seed, export, rng, cache, unit.get("camera"))
    except BaseException:
        if export is not None:
            shutil.rmtree(export, ignore_errors=True)
        raise
    if export is not None:
        final = Path(config.colmap_dir) / unit["id"]
        # COLMAP's image_path for this model: the clip's own frames (names match the database's),
        # linked by a relative path so the dataset and the clips can move together.
        (export / "images").symlink_to(os.path.relpath(Path(unit["path"]) / "frames", final))
        shutil.rmtree(final, ignore_errors=True)
        export.rename(final)
    return [res.record]


def prefetch_seed(unit: dict[str, Any], config: ProducerConfig) -> None:
    """The pipelined build's prepare stage: match one clip into its seed cache, nothing else.

    :func:`produce_sfm` then reads the matches back from the cache (the same graph), so the
    matching of clip ``i+1`` runs in a side process while clip ``i`` is mapped and labelled.
    """
    if config.cache_dir is not None:
        seed_stage(unit["path"], config.sfm, Path(config.cache_dir) / unit["id"])


def build_sfm(clips: list[str | Path], out: str | Path, cfg: SfmConfig,
              executor: ExecutorConfig | None = None, cache_dir: str | Path | None = None,
              keep_cache: bool = False, use_cache: bool = True) -> dict[str, Any]:
    """Build an SfM-labelled dataset from clip folders or clips roots; returns the manifest.

    The output folder is locked before any work (clipping, calibration, matching): a second build
    into it is refused at once, not after redoing the work against the first one's live cache.
    """
    from endomix.locking import LOCK_NAME, output_lock

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder; choose another path")
    created = not out.exists()
    with output_lock(out):
        try:
            return _build_sfm(clips, out, cfg, executor, cache_dir, keep_cache, use_cache)
        except BaseException:
            # a folder this run created and left empty (bad inputs) is not left behind, lock file and all
            if created and [p.name for p in out.iterdir()] == [LOCK_NAME]:
                (out / LOCK_NAME).unlink()
                out.rmdir()
            raise


def _build_sfm(clips: list[str | Path], out: Path, cfg: SfmConfig, executor: ExecutorConfig | None,
               cache_dir: str | Path | None, keep_cache: bool, use_cache: bool) -> dict[str, Any]:
    """:func:`build_sfm` under its output lock.

    ``matching.matcher = "auto"`` is resolved once for this machine (logged; the choice and its reason
    go to the manifest's ``seed_matcher``). Seed caches live in ``cache_dir`` (default ``OUT/cache``),
    one folder per clip, and are removed when the clip's shard is complete unless ``keep_cache``.
    ``executor.pipeline`` matches the next clip(s) into their caches in ``workers - 1`` side
    processes while this one is mapped; it needs the cache, and writes the same bytes.
    """
    from endomix.ingest.clips import clips_from_raw, find_clips, load_clip
    from endomix.shards.builder import BuildSpec, build_dataset

    paths = find_clips(clips_from_raw(clips, Path(out) / "clips", cfg.mask))
    units, loaded = [], []
    for p in paths:
        c = load_clip(p)
        loaded.append(c)
        units.append({"id": c.clip_id, "path": str(Path(p).resolve())})
    ids = [u["id"] for u in units]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise InputError(f"clip id {dup!r} appears twice in the inputs; pass each clip once")
    requested = cfg.matching.matcher
    cfg, reason, device = resolve_seed(cfg)
    log.info("seed matcher: %s", reason)
    check_seed(cfg)  # before starting workers, when the seed cannot run at all
    ex = executor or ExecutorConfig()
    if ex.pipeline and not use_cache:
        raise InputError("--pipeline hands the seed matches over through the seed cache: build with the "
                         "cache (the default) or without --pipeline")
    if ex.num_gpus_per_task == 0 and device == "cuda":
        ex = replace(ex, num_gpus_per_task=1.0)
    out = Path(out)
    spec = BuildSpec(command="build-sfm", config=to_dict(cfg), seed=cfg.seed, units_per_shard=1,
                     encoding="png")
    colmap_dir = str((out / COLMAP_DIR).resolve()) if cfg.export_colmap else None
    cache_root = Path(cache_dir) if cache_dir is not None else out / CACHE_DIR
    producer = ProducerConfig(cfg, colmap_dir, str(cache_root.resolve()) if use_cache else None)
    seed_info = {"requested": requested, "chosen": cfg.matching.matcher, "reason": reason, "device": device}
    upgrade_flat_build_key(out, spec.config)
    _refuse_other_build(out, spec)
    shared = share_cameras(loaded, units, cfg, out / CAMERA_DIR, producer.cache_dir, ex)
    man = build_dataset(out, units, produce_sfm, producer, spec, ex,
                        extra_manifest={"seed_matcher": seed_info, "shared_cameras": shared},
                        prepare=prefetch_seed, locked=True)
    man = record_intrinsics(out, man)
    man = record_seed_choices(out, man)
    # build_dataset returns once every shard is complete (one clip per shard, failures included)
    if use_cache and not keep_cache and len(man["shards"]) == len(units):
        from endomix.labels.sfm.seed_cache import remove_caches

        remove_caches(cache_root, [u["id"] for u in units])
    return man


def record_seed_choices(out: Path, man: dict[str, Any]) -> dict[str, Any]:
    """Add the seed each clip ran and why (its provenance's ``matcher`` and ``matcher_choice``: the
    seed probe may change it per clip) to the manifest's ``seed_matcher["per_clip"]``."""
    from endomix.paths import atomic_write
    from endomix.shards.clips import iter_clip_meta
    from endomix.shards.format import MANIFEST_NAME

    per_clip = {meta.clip_id: {"matcher": meta.provenance.get("matcher"),
                               "reason": meta.provenance.get("matcher_choice")}
                for s in man["shards"] for meta in iter_clip_meta(out / s["file"])}
    man = {**man, "seed_matcher": {**man.get("seed_matcher", {}), "per_clip": per_clip}}
    atomic_write(out / MANIFEST_NAME, json.dumps(man, indent=2, sort_keys=True), out / (MANIFEST_NAME + ".tmp"))
    return man


def upgrade_flat_build_key(out: Path, config: dict[str, Any]) -> None:
    """A folder built before the SfM config was nested records its config flat (``max_gap`` where the
    config now has ``labels.max_gap``). When those are this build's settings, the record is rewritten in
    the nested layout, so the build resumes and keeps its finished shards; otherwise it is left as it is
    and the build is refused as one with other settings."""
    from endomix.paths import atomic_write
    from endomix.shards.builder import BUILD_KEY_NAME

    path = out / BUILD_KEY_NAME
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return
    if not isinstance(old, dict) or not is_flat(old.get("config")):
        return
    new = json.loads(json.dumps(config, sort_keys=True, default=str))
    if nest_flat(old["config"]) != new:
        return
    atomic_write(path, json.dumps({**old, "config": new}, sort_keys=True, indent=1))
    log.info("%s: the build record of an older EndoMix (flat config) has this build's settings; rewritten in "
             "the nested layout", out)


def _refuse_other_build(out: Path, spec: Any) -> None:
    """Refuse an output folder built with other settings before calibrating (build_dataset would,
    but only after the calibration's mapping)."""
    from endomix.shards.builder import BUILD_KEY_NAME

    try:
        old = json.loads((out / BUILD_KEY_NAME).read_text())
    except (OSError, ValueError):
        return
    if isinstance(old, dict) and old.get("config") != json.loads(json.dumps(spec.config, default=str)):
        older = " (recorded by an older EndoMix, in the flat config layout)" if is_flat(old.get("config")) else ""
        raise InputError(f"{out} holds a build with different inputs or settings{older}; use a new --out "
                         "folder or delete this one")
