"""The outcome of one ``endomix clip`` run: :class:`ClipReport`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class ClipReport:
    """What :func:`make_clips` did: clip ids (all, newly written, skipped), per-input rows, failures."""

    out_dir: Path
    clips: list[str] = field(default_factory=list)
    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    inputs: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, str]] = field(default_factory=list)

    @property
    def all_failed(self) -> bool:
        """True when no input succeeded (and there was at least one)."""
        return bool(self.failures) and not any(r["status"] == "ok" for r in self.inputs)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (the CLI's --json output)."""
        return {
            "out_dir": str(self.out_dir),
            "n_clips": len(self.clips),
            "clips": list(self.clips),
            "written": list(self.written),
            "skipped": list(self.skipped),
            "inputs": list(self.inputs),
            "failures": list(self.failures),
        }
