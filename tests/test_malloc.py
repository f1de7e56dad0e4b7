"""endomix.malloc: the arena cap the CLI applies before any thread starts."""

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
