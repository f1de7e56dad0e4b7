"""The validation curve of a run: ``history.jsonl`` in the run folder, one JSON line per finished epoch.

Each line: ``{"stage", "epoch", "global_step", "val": {domain: {"pck@5", "pck@10", "pck@20"}, "mean": ...}}``.
It covers the whole run across ``--resume`` (the epoch table that ``endomix train`` prints covers only
its own invocation); benchmarks/experiment_data.py plots it.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

from endomix.paths import atomic_write

HISTORY_NAME = "history.jsonl"


def append_history(path: Path, stage: str, epoch: int, global_step: int, metrics: dict[str, Any] | None) -> None:
    """Add one epoch's line. Lines at or after ``global_step`` are dropped first: a run killed between
    its checkpoint and this line resumes from the checkpoint, and must not count an epoch twice."""
    line = {"stage": stage, "epoch": epoch, "global_step": global_step,
            "val": {dom: {k: _number(v) for k, v in row.items()} for dom, row in (metrics or {}).items()}}
    kept = []
    if path.exists():
        for raw in path.read_text().splitlines():
            with contextlib.suppress(ValueError):
                if json.loads(raw).get("global_step", 0) < global_step:
                    kept.append(raw)
    kept.append(json.dumps(line, allow_nan=False, default=str))
    atomic_write(path, "\n".join(kept) + "\n")


def _number(v: Any) -> float | None:
    v = float(v)
    return None if v != v or v in (float("inf"), float("-inf")) else v  # strict JSON: no NaN


def read_history(path: Path) -> list[dict[str, Any]]:
    """The lines of a ``history.jsonl`` (empty when the run has not finished an epoch)."""
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
