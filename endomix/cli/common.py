"""Shared CLI plumbing: logging flags, one-line errors, JSON output.

Every command calls :func:`run` with its work as a function, so errors are handled the same way
everywhere: an :class:`~endomix.errors.EndomixError` prints ``error: <message>`` on one line and
exits 2; any other exception prints one line and exits 1; ``--verbose`` shows the traceback.
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Callable
from typing import Annotated, Any

import typer

from endomix.config import json_default
from endomix.errors import EndomixError

Verbose = Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging and full tracebacks.")]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="Only warnings and errors; no progress bars.")]
JsonOut = Annotated[bool, typer.Option("--json", help="Print one JSON object on stdout instead of a table.")]


def setup_logging(verbose: bool, quiet: bool) -> None:
    """Log to stderr at DEBUG (--verbose), WARNING (--quiet) or INFO."""
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    logger = logging.getLogger("endomix")
    logger.handlers.clear()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s" if verbose else "%(message)s"))
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
    for name in ("matcher",):
        other = logging.getLogger(name)
        other.handlers = logger.handlers
        other.setLevel(level)
        other.propagate = False


def run(fn: Callable[[], Any], verbose: bool = False, quiet: bool = False) -> Any:
    """Run a command body with uniform logging and error handling."""
    setup_logging(verbose, quiet)
    try:
        return fn()
    except EndomixError as exc:
        if verbose:
            raise
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        typer.echo("error: interrupted; re-run the same command to resume", err=True)
        raise typer.Exit(130) from None
    except typer.Exit:
        raise
    except OSError as exc:
        if verbose:
            raise
        msg = _os_error_line(exc)
        if msg is None:
            typer.echo(f"error: unexpected OSError: {exc} (re-run with --verbose for the traceback)", err=True)
            raise typer.Exit(1) from None
        typer.echo(f"error: {msg}", err=True)
        raise typer.Exit(2) from None
    except Exception as exc:  # noqa: BLE001 - the CLI boundary turns every failure into one line
        if verbose:
            raise
        from endomix.shards.writer import write_errno

        code = write_errno(exc)  # SQLite and h5py report a failed write as a RuntimeError
        if code is not None:
            typer.echo(f"error: {_write_error_line(None, code)}", err=True)
            raise typer.Exit(2) from None
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        typer.echo(
            f"error: unexpected {type(exc).__name__}: {msg} (re-run with --verbose for the traceback)", err=True
        )
        raise typer.Exit(1) from None


def _os_error_line(exc: OSError) -> str | None:
    """One line for the OSErrors a user can fix (full disk, permissions, a file where a folder belongs)."""
    import errno

    where = exc.filename if exc.filename is not None else "the output"
    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO):
        return _write_error_line(exc.filename, exc.errno)
    if exc.errno == errno.ENAMETOOLONG:
        return (f"{where}: file name too long (a name over 255 bytes, or a path over 4096); choose a shorter "
                "name")
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"cannot write {where}: {exc.strerror}; fix its permissions or choose another --out"
    if exc.errno in (errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
        return f"{where}: {exc.strerror}; choose another path"
    return None


def _write_error_line(filename: Any, code: int) -> str:
    """One line for a failed write: the folder written (the file's, else the locked output), its free space."""
    import errno
    import os
    from pathlib import Path

    from endomix import locking
    from endomix.shards.writer import disk_full, write_failed

    if filename is not None:
        folder = Path(os.fsdecode(filename)).parent
    elif locking.last_output is not None:
        folder = locking.last_output
    else:
        folder = Path(".")
    if code in (errno.ENOSPC, errno.EDQUOT):
        return str(disk_full(folder / "x", 0)).replace(" (needed about 0.0 MB, ", " (")
    return str(write_failed(folder, code))


def check_out_folder(out: Any, flag: str = "--out") -> None:
    """Refuse an output folder path that names an existing file, before any work starts."""
    from pathlib import Path

    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise EndomixError(f"{flag} {out} is an existing file, but a folder is written there; choose another "
                           "path")


def finish_build(man: dict[str, Any], out: Any) -> None:
    """End a build command: list inputs that failed, and exit non-zero if any did or nothing was built.

    Called after the summary is printed, so the user sees what was built before the error line.
    """
    bad = man.get("input_failures") or []
    for f in bad:
        typer.echo(f"failed input {f['input']}: {f['error']}", err=True)
    if man["totals"]["pairs"] == 0:
        fails = man.get("failures") or []
        first = f"; first: {fails[0]['reason']}" if fails else ""
        raise EndomixError(f"no pairs were produced ({len(fails)} unit(s) failed{first}); {out} holds nothing "
                           "usable")
    if bad:
        raise EndomixError(f"{len(bad)} input(s) failed (listed above); the others were built into {out}")


def emit_json(obj: Any) -> None:
    """Write one JSON object on stdout."""
    sys.stdout.write(json.dumps(obj, indent=2, sort_keys=True, default=json_default) + "\n")


def table(rows: list[dict[str, Any]], columns: list[str] | None = None) -> str:
    """A plain fixed-width text table."""
    if not rows:
        return "(no rows)"
    columns = columns or list(rows[0].keys())

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) < 1000 else f"{v:.1f}"
        return str(v)

    cells = [[fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    line = "  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)).rstrip()
    sep = "  ".join("-" * w for w in widths)
    body = ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)).rstrip() for row in cells]
    return "\n".join([line, sep, *body])


def markdown_table(rows: list[dict[str, Any]], columns: list[str] | None = None) -> str:
    """A GitHub-flavoured markdown table."""
    if not rows:
        return ""
    columns = columns or list(rows[0].keys())

    def fmt(v: Any) -> str:
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    out = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    out += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(out)
