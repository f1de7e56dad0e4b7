"""Run an ``endomix`` command in a child process and measure it (shared by the benchmarks)."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_endomix(args: list[str]) -> tuple[float, resource.struct_rusage, str]:
    """``python -m endomix ARGS`` with this checkout first on the path: wall seconds, the child's
    rusage (CPU of it and its waited-for descendants, its peak RSS) and its log (stderr). Exits with
    the log's tail on failure."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "endomix", *args], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    err = proc.stderr.read().decode() if proc.stderr else ""  # read before waiting: a full pipe blocks
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"endomix {' '.join(args[:1])} failed ({code}): {err.strip()[-500:]}")
    return wall, usage, err
