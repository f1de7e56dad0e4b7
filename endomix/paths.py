"""Natural ordering of file names: the one sort key for frame files everywhere in EndoMix."""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path


def natural_key(name: str) -> tuple:
    """Sort key that orders the numbers inside a name numerically: ``f2.png`` before ``f10.png``.

    Text is compared case-insensitively; the name itself breaks ties (``F1`` and ``f1``), so the
    order never depends on the order the files were listed in.
    """
    parts = re.split(r"(\d+)", name)
    # re.split with a group alternates text and digits, so positions never mix str and int.
    return tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts)), name


def natural_sorted(paths: Iterable[Path]) -> list[Path]:
    """Paths sorted by file name with :func:`natural_key` (frame_9 before frame_10)."""
    return sorted(paths, key=lambda p: natural_key(p.name))
