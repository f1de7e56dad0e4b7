"""endomix.malloc: the arena cap the CLI applies before any thread starts, and the kept memory of training."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# A child that (optionally) caps the arenas, lets 8 threads allocate, then asks glibc's malloc_stats
# (stderr) how many arenas exist: glibc gives each new thread its own until the cap.
CHILD = """
import ctypes, sys, threading
from endomix.malloc import limit_arenas
applied = limit_arenas(2) if sys.argv[1] == "cap" else None
alive = threading.Barrier(8)
def work():
    bufs = [bytearray(1000) for _ in range(200)]
    alive.wait()  # all 8 threads hold their memory at once (an exited thread's arena is reused)
    del bufs
threads = [threading.Thread(target=work) for _ in range(8)]
for t in threads: t.start()
for t in threads: t.join()
print(applied)
ctypes.CDLL("libc.so.6").malloc_stats()
"""

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")


def _arenas(mode: str, env: dict | None = None) -> tuple[str, int]:
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"} | (env or {})
    out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True, env=env, check=True)
    return out.stdout.strip(), out.stderr.count("Arena ")


def test_cap_bounds_the_arenas_of_a_threaded_process():
    applied, capped = _arenas("cap")
    _, free = _arenas("none")
    assert applied == "True"
    assert capped <= 2
    assert free > 2  # without the cap glibc gives the threads their own arenas


def test_a_user_setting_wins():
    applied, arenas = _arenas("cap", {"MALLOC_ARENA_MAX": "1"})
    assert applied == "False" and arenas == 1


# A child that allocates, touches and frees blocks of 1-15 MB as a training step does (several alive
# at once, freed out of order), 30 times, and prints its minor page faults.
STEPS = """
import resource, sys
import numpy as np
from endomix.malloc import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else None
rng = np.random.default_rng(0)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for step in range(30):
    live = []
    for i in range(12):
        a = np.empty(int(rng.integers(1, 16)) << 20, np.uint8)
        a.fill(1)
        live.append(a)
        if i % 3 == 2:
            live.pop(int(rng.integers(0, len(live))))
    del live
print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def _faults(mode: str, env: dict | None = None) -> tuple[str, int]:
    names = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")
    env = {k: v for k, v in os.environ.items() if k not in names} | (env or {})
    out = subprocess.run([sys.executable, "-c", STEPS, mode], capture_output=True, text=True, env=env, check=True)
    applied, faults = out.stdout.split()
    return applied, int(faults)


def test_kept_memory_is_reused_instead_of_faulted_in_again():
    applied, kept = _faults("keep")
    _, default = _faults("none")
    assert applied == "True"
    # 30 steps of about 90 MB: glibc's default maps most of it afresh each step (115 K faults here),
    # kept memory is faulted in about once (6 K)
    assert default > 20_000
    assert kept < default / 5


def test_a_user_malloc_setting_wins_over_kept_memory():
    applied, _ = _faults("keep", {"MALLOC_TOP_PAD_": "0"})
    assert applied == "False"
