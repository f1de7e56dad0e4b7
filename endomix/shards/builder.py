"""Turn a list of work units into a dataset of shards: resumable, parallel, reproducible.

A *work unit* is a small JSON-able description of one input (a clip folder, an image, a sequence).
A *producer* is a picklable top-level function ``produce(unit, rng, config) -> list[ClipRecord]``.
Units are grouped into shards in input order; unit ``i`` always gets the generator
``default_rng(SeedSequence([seed, i]))``. So each shard depends only on its own units, a finished
shard is skipped on re-run, and a resumed or parallel build writes the same bytes as an
uninterrupted serial one. A unit whose producer raises is recorded as a failure (with the reason)
in its shard and in the manifest, and the build goes on.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import platform
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endomix import __version__
from endomix.errors import DiskFullError, EndomixError, InputError
from endomix.executors import ExecutorConfig, run_jobs, run_pipelined
from endomix.locking import output_lock
from endomix.paths import atomic_write
from endomix.shards.format import MANIFEST_NAME, MANIFEST_SCHEMA, SCHEMA_VERSION, ClipRecord
from endomix.shards.reader import open_shard, sha256_file
from endomix.shards.writer import ShardWriter, disk_full, write_errno, write_failed

log = logging.getLogger(__name__)

BUILD_KEY_NAME = ".build.json"
Producer = Callable[[Any, np.random.Generator, Any], list[ClipRecord]]


@dataclass(frozen=True)
class BuildSpec:
    """Everything that determines a dataset's bytes."""

    command: str
    config: dict[str, Any]
    seed: int
    units_per_shard: int = 8
    encoding: str = "png"
    jpeg_quality: int = 95


def unit_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of work unit ``index``: independent of sharding and execution order."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def software_versions() -> dict[str, str]:
    """Versions of the packages that shape the output, for the manifest."""
    from importlib import metadata

    out = {"endomix": __version__, "python": platform.python_version(), "numpy": np.__version__}
    # Package metadata, not imports: importing torch or pycolmap just to read a version costs seconds.
    for name in ("h5py", "opencv-python-headless", "pycolmap", "torch", "kornia"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def _shard_name(i: int) -> str:
    return f"shard-{i:05d}.h5"


def _sidecar(path: Path) -> Path:
    """Where a finished shard's SHA-256 is recorded the moment it is written (before any manifest)."""
    return path.with_name(f".{path.name}.sha256")


def build_shard(out_dir: str, shard_index: int, first_unit: int, units: list[Any], produce: Producer,
                config: Any, spec: BuildSpec) -> dict[str, Any]:
    """Produce and write one shard (top-level so it pickles into workers and Ray tasks)."""
    path = Path(out_dir) / _shard_name(shard_index)
    failures: list[dict[str, Any]] = []
    with ShardWriter(path, encoding=spec.encoding, jpeg_quality=spec.jpeg_quality) as writer:
        for k, unit in enumerate(units):
            rng = unit_rng(spec.seed, first_unit + k)
            try:
                records = produce(unit, rng, config)
            except EndomixError as exc:
                if isinstance(exc, DiskFullError):
                    raise  # the output cannot take more: every later unit would fail the same way
                failures.append({"unit": _unit_label(unit), "reason": str(exc)})
                log.warning("skipped %s: %s", _unit_label(unit), exc)
                continue
            except Exception as exc:  # noqa: BLE001 - one bad unit must not stop a long build
                code = write_errno(exc)
                if code is not None:
                    # A write in the unit's own files (caches, models) failed: stop with one line.
                    where = Path(os.fsdecode(exc.filename)).parent if getattr(exc, "filename", None) else out_dir
                    raise (disk_full(Path(where) / "x", 0, exc) if code in (errno.ENOSPC, errno.EDQUOT)
                           else write_failed(where, code)) from None
                failures.append({"unit": _unit_label(unit), "reason": f"{type(exc).__name__}: {exc}"})
                log.warning("skipped %s: %s: %s", _unit_label(unit), type(exc).__name__, exc)
                continue
            for rec in records:
                writer.add_clip(rec)
        writer.set_failures(failures)
    summary = _shard_summary(path)
    _atomic_write(_sidecar(path), summary["sha256"] + "\n")
    return summary


def _unit_label(unit: Any) -> str:
    if isinstance(unit, dict):
        return str(unit.get("id") or unit.get("path") or unit)
    return str(unit)


def _shard_summary(path: Path) -> dict[str, Any]:
    with open_shard(path) as f:
        counts = json.loads(f.attrs["counts"])
        domains = json.loads(f.attrs["domains"])
        label_types = json.loads(f.attrs["label_types"])
        failures = json.loads(f.attrs["failures"])
    return {
        "file": path.name,
        "sha256": sha256_file(path),
        "bytes": path.stat().st_size,
        "domains": domains,
        "label_types": label_types,
        "failures": failures,
        **counts,
    }


def _build_key(spec: BuildSpec, units: list[Any]) -> dict[str, Any]:
    return {
        "command": spec.command,
        "config": spec.config,
        "seed": spec.seed,
        "units_per_shard": spec.units_per_shard,
        "encoding": spec.encoding,
        "jpeg_quality": spec.jpeg_quality,
        "units": units,
    }


def prepare_units(prepare: Callable[[Any, Any], None], units: list[Any], config: Any) -> None:
    """Run a producer's prepare stage on each unit of one shard (top-level: it pickles into workers)."""
    for unit in units:
        prepare(unit, config)


def build_dataset(out_dir: str | Path, units: list[Any], produce: Producer, config: Any, spec: BuildSpec,
                  executor: ExecutorConfig | None = None, extra_manifest: dict[str, Any] | None = None,
                  prepare: Callable[[Any, Any], None] | None = None, locked: bool = False) -> dict[str, Any]:
    """Build (or finish building) a dataset in ``out_dir``; returns the manifest.

    Re-running with the same inputs and settings skips finished shards. Re-running into a folder
    built with different inputs or settings is refused rather than mixing two builds. ``prepare``
    (``prepare(unit, config)``, picklable) is a stage of the producer that only warms a cache the
    producer reads through; with ``executor.pipeline`` it runs for the next shard's units in side
    processes while this shard is produced (:func:`endomix.executors.run_pipelined`). ``locked``: the
    caller already holds :func:`~endomix.locking.output_lock` on ``out_dir`` (taken before its own work).
    """
    out = Path(out_dir)
    if not units:
        raise InputError("nothing to build: no inputs were found (check the paths you passed)")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder; choose another path")
    with nullcontext() if locked else output_lock(out):
        manifest = _build_locked(out, units, produce, config, spec, executor, prepare)
        if extra_manifest:
            manifest.update(extra_manifest)
        _atomic_write(out / MANIFEST_NAME, json.dumps(manifest, indent=2, sort_keys=True))
    return manifest


def _build_locked(out: Path, units: list[Any], produce: Producer, config: Any, spec: BuildSpec,
                  executor: ExecutorConfig | None, prepare: Callable[[Any, Any], None] | None
                  ) -> dict[str, Any]:
    key = json.loads(json.dumps(_build_key(spec, units), sort_keys=True, default=str))
    key_path = out / BUILD_KEY_NAME
    if key_path.exists():
        old = json.loads(key_path.read_text())
        if old != key:
            raise InputError(f"{out} holds a build with different inputs or settings; use a new --out "
                             "folder or delete this one")
    elif any(out.glob("shard-*.h5")) or (out / MANIFEST_NAME).exists():
        raise InputError(f"{out} already holds a dataset from another build; use a new --out folder")
    else:
        _atomic_write(key_path, json.dumps(key, sort_keys=True, indent=1))
    t0 = time.time()
    n = spec.units_per_shard
    recorded = _recorded_checksums(out)
    jobs, done = [], {}
    for si, start in enumerate(range(0, len(units), n)):
        path = out / _shard_name(si)
        if path.exists():
            summary = _kept_shard(path, recorded.get(path.name))
            if summary is not None:
                done[si] = summary
                continue
            path.unlink()
        jobs.append((si, (str(out), si, start, units[start:start + n], produce, config, spec)))
    if done:
        log.info("resuming: %d of %d shards already complete", len(done), len(done) + len(jobs))
    ex = executor or ExecutorConfig()
    if ex.pipeline and prepare is not None:
        results = run_pipelined(prepare_units, [(prepare, j[3], config) for _, j in jobs], build_shard,
                                [j for _, j in jobs], ex, desc=spec.command)
    else:
        results = run_jobs(build_shard, [j for _, j in jobs], ex, desc=spec.command)
    for (si, _), summary in zip(jobs, results, strict=True):
        done[si] = summary
    shards = [done[i] for i in sorted(done)]
    manifest = {
        "schema": MANIFEST_SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "command": spec.command,
        "config": spec.config,
        "seed": spec.seed,
        "encoding": spec.encoding,
        "software": software_versions(),
        "domains": sorted({d for s in shards for d in s["domains"]}),
        "label_types": sorted({t for s in shards for t in s["label_types"]}),
        "totals": {k: int(sum(s[k] for s in shards)) for k in ("clips", "frames", "pairs", "correspondences")},
        "failures": [f for s in shards for f in s["failures"]],
        "shards": shards,
        "build_seconds": round(time.time() - t0, 3),
    }
    return manifest


def _recorded_checksums(out: Path) -> dict[str, str]:
    """SHA-256 of each shard as recorded by an earlier run: the manifest's, unreadable manifests ignored."""
    try:
        man = json.loads((out / MANIFEST_NAME).read_text())
        return {str(s["file"]): str(s["sha256"]) for s in man.get("shards", [])}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def _kept_shard(path: Path, manifest_sha: str | None) -> dict[str, Any] | None:
    """The summary of a finished shard that may be kept, or None when it must be rebuilt.

    A shard is kept only if its bytes still match the SHA-256 recorded when it was written (its
    sidecar, else the manifest): re-hashing whatever is on disk would launder a corrupted shard.
    """
    side = _sidecar(path)
    expected = side.read_text().strip() if side.is_file() else manifest_sha
    try:
        summary = _shard_summary(path)
    except EndomixError:
        return None
    if expected is None:
        log.warning("%s: no recorded checksum to trust it by; rebuilding it", path.name)
        return None
    if summary["sha256"] != expected:
        log.warning("%s: bytes differ from the checksum recorded when it was written (corrupt or "
                    "changed); rebuilding it", path.name)
        return None
    return summary


def _atomic_write(path: Path, text: str) -> None:
    atomic_write(path, text, path.with_name(path.name + ".tmp"))
