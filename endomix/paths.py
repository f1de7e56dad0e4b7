"""Natural ordering of file names (the one sort key for frame files everywhere in EndoMix), and the
temporary names and atomic writes of small output files."""

from __future__ import annotations

import hashlib
import os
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


def temp_path(path: str | os.PathLike, tag: str = "") -> Path:
    """A hidden temporary sibling of ``path``: ``.NAME[.TAG].tmp``, or a hashed stand-in for ``NAME`` when
    that would pass the 255-byte limit of a file name (so a 250-byte output name still gets one)."""
    p = Path(path)
    suffix = f".{tag}.tmp" if tag else ".tmp"
    name = f".{p.name}{suffix}"
    if len(os.fsencode(name)) > 255:
        name = f".{hashlib.sha1(os.fsencode(p.name)).hexdigest()[:16]}{suffix}"
    return p.with_name(name)


def atomic_write(path: str | os.PathLike, data: str | bytes, tmp: str | os.PathLike | None = None) -> Path:
    """Write ``data`` (text as UTF-8) to ``tmp`` (default :func:`temp_path`), then rename it to ``path``.

    On any failure (a full disk, the file-size limit, an interrupt) the temporary file is removed: a
    failed write leaves the old file, or nothing, never a ``.tmp``.
    """
    p = Path(path)
    t = Path(tmp) if tmp is not None else temp_path(p)
    try:
        with open(t, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
        os.replace(t, p)
    except BaseException:
        t.unlink(missing_ok=True)
        raise
    return p
