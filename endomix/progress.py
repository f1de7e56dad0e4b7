"""Progress bars for long work: tqdm on stderr, silenced when logging is set above INFO (--quiet)."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")

_scopes: list[str] = []  # enclosing displays (build-mix's domain): inner bars are drawn below, labelled


@contextmanager
def scope(label: str) -> Iterator[None]:
    """Bars opened inside are labelled ``label: ...`` and drawn one line below the enclosing bar, so a
    command running several builds (``build-mix``) keeps one display."""
    _scopes.append(label)
    try:
        yield
    finally:
        _scopes.pop()


def progress(iterable: Iterable[T], desc: str, total: int | None = None, unit: str = "it") -> Iterable[T]:
    """Wrap ``iterable`` in a progress bar unless the ``endomix`` logger is quiet or stderr is no terminal."""
    quiet = not logging.getLogger("endomix").isEnabledFor(logging.INFO)
    if _scopes:
        desc = f"{_scopes[-1]}: {desc}"
    # disable=None: tqdm itself turns the bar off when stderr is not a TTY (CI logs, pipes).
    return tqdm(iterable, desc=desc, total=total, unit=unit, disable=True if quiet else None, leave=False,
                dynamic_ncols=True, position=len(_scopes) or None)
