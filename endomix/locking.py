"""An exclusive lock on an output folder, so two writers never interleave their files.

The lock is an ``fcntl.flock`` on ``<folder>/.lock``: the kernel drops it when the holder exits,
however it exits (kill -9 included), so a stale lock file never blocks a later run.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from endomix.errors import InputError

LOCK_NAME = ".lock"
# The output folder most recently locked in this process, for the CLI's one-line write errors.
last_output: Path | None = None


@contextmanager
def output_lock(folder: str | Path, name: str = LOCK_NAME, remove: bool = False) -> Iterator[None]:
    """Hold an exclusive lock on ``folder`` (created if needed); refuse at once if another process holds it.

    ``name`` is the lock file inside ``folder`` (simulate locks ``.OUT.lock`` beside the folder it swaps,
    with ``remove``: the file is deleted, still locked, when the holder is done, so nothing is left
    beside the output).
    The folder is remembered (:data:`last_output`) so a write error can name it.
    """
    global last_output
    folder = Path(folder)
    last_output = folder
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / name, os.O_RDWR | os.O_CREAT, 0o644)
    except PermissionError:
        raise InputError(f"cannot write to {folder}: permission denied; choose another --out") from None
    except OSError as exc:
        raise InputError(f"cannot write to {folder}: {exc.strerror}; choose another --out") from None
    held = False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise InputError(f"{folder} is being written by another endomix process (pid {holder}); wait for "
                             "it to finish or use another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        held = True
        yield
    finally:
        if remove and held:
            with contextlib.suppress(OSError):
                os.unlink(folder / name)
        os.close(fd)  # closing the descriptor releases the lock
