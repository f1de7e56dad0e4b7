"""`build-sfm` across clips: wall time of 4 simulated clips with each way of using the cores.

Simulates ``--clips`` clips (default 4 of 60 frames at 256x256, simulator seeds 0, 1, ...), then
builds them with ``endomix build-sfm --matcher sift`` once per configuration, each in a fresh output
folder and its own child process (``--configs``, default all four):

* ``w1``: ``--workers 1`` (the clips one after the other in one process);
* ``w2``: ``--workers 2`` (two whole clips side by side, local processes);
* ``pipe2``: ``--workers 2 --pipeline`` (this process maps and labels clip i while a side process
  matches clip i+1 into its seed cache);
* ``ray2``: ``--executor ray --workers 2`` (a private local Ray with 2 CPUs, one task per clip).

Reported per configuration: wall seconds, CPU seconds of the child and of its waited-for
descendants (local pools; Ray's worker processes are not descendants, so ``ray2`` shows the
driver's only), the largest peak RSS of one process, the stage seconds each clip logged (summed;
with ``pipe2`` the matching there is the cache read, the matching itself ran in the side process)
and the shards' SHA-256 (every configuration must write the same bytes). On a shared machine
compare rows of one run only; the load average is printed at the start and end.

Run: .venv/bin/python benchmarks/speed/bench_sfm_clips.py [--clips 4] [--frames 60] [--size 256]
     [--configs w1,w2,pipe2,ray2] [--work DIR] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from childrun import run_endomix  # noqa: E402

STAGE_LINE = re.compile(r": load ([\d.]+) s, matching ([\d.]+) s, mapping ([\d.]+) s, "
                        r"(?:refinement ([\d.]+) s, completion ([\d.]+) s, )?labelling ([\d.]+) s")
STAGES = ("load", "matching", "mapping", "refinement", "completion", "labelling")
CONFIGS = {
    "w1": ["--workers", "1"],
    "w2": ["--workers", "2"],
    "pipe2": ["--workers", "2", "--pipeline"],
    "ray2": ["--executor", "ray", "--workers", "2"],
}


def make_clips(root: Path, n: int, frames: int, size: int) -> list[Path]:
    """``n`` simulated clips (simulator seeds 0..n-1) with distinct clip ids, reused when present."""
    from bench_sfm import make_clip

    clips = []
    for k in range(n):
        clip = root / f"clips/sim{k}_c0000"
        if not (clip / "clip.json").is_file():
            shutil.rmtree(clip, ignore_errors=True)
            make_clip(root / f"sim{k}", clip, frames, size, seed=k)
            meta = json.loads((clip / "clip.json").read_text())
            meta["clip_id"] = clip.name
            (clip / "clip.json").write_text(json.dumps(meta))
        clips.append(clip)
    return clips


def build(clips: list[Path], out: Path, flags: list[str]) -> dict:
    """One ``build-sfm`` in a child process: wall, CPU of the process tree, peak RSS, shard hashes."""
    shutil.rmtree(out, ignore_errors=True)
    wall, usage, log = run_endomix(["build-sfm", *map(str, clips), "--out", str(out), "--matcher", "sift", *flags])
    # per clip, as reconstruct_clip logs it in the process that maps the clip
    stages = [tuple(float(x or 0) for x in m) for m in STAGE_LINE.findall(log)]
    man = json.loads((out / "manifest.json").read_text())
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "peak_rss_mb": usage.ru_maxrss / 1024,
            "clips": man["totals"]["clips"], "pairs": man["totals"]["pairs"],
            "sha256": [s["sha256"] for s in man["shards"]],
            "stage_s": {k: float(sum(st[j] for st in stages))
                        for j, k in enumerate(STAGES)} if stages else {}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--work", type=Path, default=None, help="keep the clips here (default: a temporary folder)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    names = args.configs.split(",")
    unknown = [c for c in names if c not in CONFIGS]
    if unknown:
        raise SystemExit(f"unknown --configs {unknown}; choose from {list(CONFIGS)}")
    tmp = None
    if args.work is None:
        tmp = tempfile.TemporaryDirectory()
        work = Path(tmp.name)
    else:
        work = args.work
        work.mkdir(parents=True, exist_ok=True)
    result = {"clips": args.clips, "frames": args.frames, "size": args.size, "load": os.getloadavg(),
              "cpus": os.cpu_count(), "rows": {}}
    try:
        clips = make_clips(work, args.clips, args.frames, args.size)
        print(f"{args.clips} simulated clips of {args.frames} frames at {args.size}x{args.size}; "
              f"{os.cpu_count()} CPUs; load {os.getloadavg()[0]:.1f}")
        for name in names:
            row = build(clips, work / f"ds_{name}", CONFIGS[name])
            row["load_after"] = os.getloadavg()[0]
            result["rows"][name] = row
            print(f"{name:6s} {' '.join(CONFIGS[name]):32s} {row['wall_s']:7.1f} s wall  {row['cpu_s']:7.1f} s CPU  "
                  f"peak RSS {row['peak_rss_mb']:5.0f} MB  {row['clips']} clips {row['pairs']} pairs  "
                  f"load {row['load_after']:.1f}", flush=True)
            if row["stage_s"]:
                print("       stages summed over clips, in the mapping process: "
                      + ", ".join(f"{k} {v:.1f} s" for k, v in row["stage_s"].items()), flush=True)
    finally:
        if tmp is not None:
            tmp.cleanup()
    hashes = {tuple(r["sha256"]) for r in result["rows"].values()}
    result["same_bytes"] = len(hashes) == 1
    print("same shard bytes in every configuration:", result["same_bytes"])
    base = result["rows"].get("w1")
    if base:
        for name, r in result["rows"].items():
            print(f"  {name}: {base['wall_s'] / r['wall_s']:.2f}x the wall speed of --workers 1")
    result["load_end"] = os.getloadavg()
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
