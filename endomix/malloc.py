"""Bound glibc's malloc arenas for the process (Linux only).

glibc gives each thread that meets a locked arena a new one, up to 8 per core, and memory freed in
one arena is not reused by another. build-sfm's thread pools (labelling, frame encoding, the
aligner) then leave freed numpy buffers stranded in up to 16 arenas on 2 cores: the simulated
150-frame 384 px clip peaked at 2.09-2.13 GB with glibc's default and at 1.91-1.98 GB with 2 arenas,
in the same time (docs/benchmarks.md). The labels are the same bytes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

#: mallopt's parameter number for the arena cap (glibc's malloc.h: M_ARENA_MAX).
_M_ARENA_MAX = -8
#: Arenas when the user sets no MALLOC_ARENA_MAX (one per core of this 2-core target, few enough for
#: the threads of one build to share without stranding memory).
DEFAULT_ARENAS = 2


def limit_arenas(n: int = DEFAULT_ARENAS) -> bool:
    """Cap the arenas at ``n`` unless ``MALLOC_ARENA_MAX`` is set (glibc reads it itself); True when
    the cap was applied. A no-op off glibc (macOS, musl): their allocators do not need it."""
    if not sys.platform.startswith("linux") or os.environ.get("MALLOC_ARENA_MAX"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_ARENA_MAX, int(n)))
