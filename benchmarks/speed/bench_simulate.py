"""Time ``endomix simulate`` on a full clip (default 150 frames at 384 x 384, colon).

Usage: .venv/bin/python benchmarks/speed/bench_simulate.py [--frames 150] [--size 384] [--scene colon]
       [--threads N]
Prints build and total seconds, frames/s and the process's CPU time (a check on shared
machines). Target: 150 x 384 in under 60 s on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

from endomix.simulate import SimulateConfig, simulate
from endomix.simulate.api import default_threads


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--scene", default="colon")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    cfg = SimulateConfig(frames=args.frames, size=args.size, scene=args.scene)
    threads = args.threads or default_threads()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        summary = simulate(Path(tmp) / "clip", cfg, threads=threads)
        total = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    print(
        f"simulate {args.scene} {args.frames} frames {args.size}x{args.size}, {threads} threads "
        f"(cpus {len(os.sched_getaffinity(0))}, load {os.getloadavg()[0]:.1f}): "
        f"build {summary['build_seconds']:.2f} s, total {total:.2f} s, {args.frames / total:.2f} frames/s, "
        f"CPU time {cpu:.1f} s (on {threads} otherwise idle cores, wall ~ CPU time / {threads})"
    )


if __name__ == "__main__":
    main()
