"""glibc malloc settings for the process (Linux only): bounded arenas, and freed memory kept for reuse.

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

#: mallopt's parameter numbers (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
#: Arenas when the user sets no MALLOC_ARENA_MAX (one per core of this 2-core target, few enough for
#: the threads of one build to share without stranding memory).
DEFAULT_ARENAS = 2


def _mallopt():
    """glibc's ``mallopt``, or None off glibc."""
    if not sys.platform.startswith("linux"):
        return None
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return mallopt


def keep_freed_memory(top_pad: int = 256 << 20) -> bool:
    """Keep freed memory in the process for the next allocation of the same size, for training.

    A training step allocates and frees the same large tensors (a 16 MB descriptor map at 128 px, its
    gradient, the backward's temporaries) every step. glibc serves a block above its mmap threshold
    with a fresh mapping and returns the heap's free top to the system, so each step page-faults its
    memory in again: 1.7 M minor faults in 32 steps of the tiny preset at 128 px, batch 4. With large
    blocks from the heap (threshold 1 GiB), no trimming, and the heap grown 256 MB at a time, 0.26 M,
    and a step 20% faster on this 2-core machine, for 14% more peak RSS (docs/benchmarks.md).
    Unchanged numbers: only where memory comes from. Skipped (False) where the user set any of
    glibc's own variables for these, or off glibc."""
    if any(os.environ.get(v) for v in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")):
        return False
    mallopt = _mallopt()
    if mallopt is None:
        return False
    # The mmap threshold first: setting the trim threshold alone freezes glibc's adaptive mmap
    # threshold at 128 KB, and every large block is then mapped afresh (4x the faults, measured).
    ok = bool(mallopt(_M_MMAP_THRESHOLD, 1 << 30))
    ok = bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)) and ok
    return bool(mallopt(_M_TOP_PAD, int(top_pad))) and ok


def limit_arenas(n: int = DEFAULT_ARENAS) -> bool:
    """Cap the arenas at ``n`` unless ``MALLOC_ARENA_MAX`` is set (glibc reads it itself); True when
    the cap was applied. A no-op off glibc (macOS, musl): their allocators do not need it."""
    if os.environ.get("MALLOC_ARENA_MAX"):
        return False
    mallopt = _mallopt()
    return mallopt is not None and bool(mallopt(_M_ARENA_MAX, int(n)))
