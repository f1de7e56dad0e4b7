"""Making clips: :func:`make_clips` over all inputs, skipping complete clips, and the index ``clips.json``."""

from __future__ import annotations

import logging
import shlex
from pathlib import Path

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.ingest.clips.config import ClipConfig
from endomix.ingest.clips.inputs import _clip_stem, _config_digest, _signature, expand_inputs
from endomix.ingest.clips.layout import CLIPS_SCHEMA, SCHEMA_VERSION, _read_index
from endomix.ingest.clips.report import ClipReport
from endomix.ingest.clips.write import _atomic_json, _clip_complete, _process_input
from endomix.locking import output_lock

log = logging.getLogger(__name__)


def make_clips(
    inputs: list[str | Path], out_dir: str | Path, cfg: ClipConfig | None = None, command: str | None = None
) -> ClipReport:
    """Cut every input (video file, image folder, or folder of videos) into clips under ``out_dir``.

    A failing input is logged on one line and recorded in the report and in ``clips.json``
    ``failures``; the other inputs go on. Complete clips of an earlier run with the same settings are
    skipped (and a whole input is skipped without decoding when the previous ``clips.json`` lists it
    with the same source signature and settings).
    """
    cfg = cfg or ClipConfig()
    cfg.validate()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    with output_lock(out):  # a second `clip` into the same folder is refused, not interleaved
        return _make_clips(inputs, out, cfg, command)


def _make_clips(inputs: list[str | Path], out: Path, cfg: ClipConfig, command: str | None) -> ClipReport:
    report = ClipReport(out_dir=out)
    previous = _read_index(out / "clips.json") or {}
    prev_inputs = {r.get("input"): r for r in previous.get("inputs", []) if isinstance(r, dict)}
    digest = _config_digest(cfg)
    used: set[str] = set()
    index_inputs = []
    seen: set[Path] = set()
    for path, error in expand_inputs(list(inputs)):
        if error is None and not path.exists():
            error = f"input not found: {path}"
        if error is None and path.resolve() in seen:
            log.warning("%s: given twice, clipped once", path)
            continue
        seen.add(path.resolve())
        if error is not None:
            _fail(report, path, error)
            continue
        stem = _clip_stem(path, used)
        try:
            signature = _signature(path)
            prev = prev_inputs.get(str(path.resolve()))
            if (
                prev
                and prev.get("signature") == signature
                and prev.get("config_digest") == digest
                and prev.get("stem") == stem
                and prev.get("clips")
                and all(
                    _clip_complete(out / c, {"config_digest": digest, "source": str(path.resolve())})
                    for c in prev["clips"]
                )
            ):
                ids = list(prev["clips"])
                report.skipped.extend(ids)
                report.inputs.append(
                    {**prev.get("row", {}), "written": 0, "skipped": len(ids), "status": "ok"}
                )
                log.info("%s: unchanged since the last run, %d clips skipped", path.name, len(ids))
            else:
                ids = _process_input(path, stem, out, cfg, report, signature)
        except InputError as exc:
            _fail(report, path, str(exc))
            continue
        except Exception as exc:  # noqa: BLE001 - one bad input must not stop the others
            from endomix.shards.writer import write_errno

            if write_errno(exc) is not None:
                raise  # a full disk or the file-size limit stops every input: the CLI says so in one line
            log.debug("%s failed", path, exc_info=True)
            text = str(exc).strip().splitlines()
            _fail(
                report, path, f"{type(exc).__name__}: {text[0] if text else ''} (--verbose for the traceback)"
            )
            continue
        report.clips.extend(ids)
        index_inputs.append(
            {
                "input": str(path.resolve()),
                "stem": stem,
                "signature": signature,
                "config_digest": digest,
                "clips": ids,
                "row": report.inputs[-1],
            }
        )
    index = {
        "schema": CLIPS_SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "command": command or shlex.join(["endomix", "clip", *map(str, inputs), "--out", str(out)]),
        "config": to_dict(cfg),
        "clips": report.clips,
        "failures": report.failures,
        "inputs": index_inputs,
    }
    _atomic_json(out / "clips.json", index)
    return report


def _fail(report: ClipReport, path: Path, error: str) -> None:
    error = " ".join(error.split())
    log.error("failed: %s: %s", path, error)
    report.failures.append({"input": str(path), "error": error})
    report.inputs.append({"input": str(path), "status": "failed", "error": error})
