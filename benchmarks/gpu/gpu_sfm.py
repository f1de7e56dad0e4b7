"""build-sfm on a GPU machine: the 150-frame 384 px simulated clip with the SIFT seed and with
ALIKED+LightGlue, seconds per stage (the seed matching and the track refinement / completion
alignment run on CUDA there; mapping and bundle adjustment stay on the CPU).

    python benchmarks/gpu/gpu_sfm.py [--frames 150] [--size 384] [--work /tmp/gpu_sfm]   # JSON rows on stdout

Without CUDA it prints one line and exits with status 2. Needs pycolmap on the machine
(benchmarks/gpu/gpu_prepare.sh fetches its wheel into .gpu/whl).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
STAGE_LINE = re.compile(r": load ([\d.]+) s, matching ([\d.]+) s, mapping ([\d.]+) s, "
                        r"(?:refinement ([\d.]+) s, completion ([\d.]+) s, )?labelling ([\d.]+) s")
STAGES = ("load", "matching", "mapping", "refinement", "completion", "labelling")


def endomix(args: list[str]) -> tuple[float, str]:
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "endomix", *args], capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise SystemExit(f"endomix {args[0]} failed: {r.stderr.strip()[-600:]}")
    return time.perf_counter() - t, r.stderr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--matchers", default="sift,aliked-lightglue")
    ap.add_argument("--work", default="/tmp/gpu_sfm")
    args = ap.parse_args()
    import torch

    if not torch.cuda.is_available():
        print("gpu_sfm.py: no CUDA GPU on this machine; run it on the GPU machine (benchmarks/gpu/gpu_all.sh)",
              file=sys.stderr)
        raise SystemExit(2)
    work = Path(args.work)
    sim, clips = work / "sim", work / "clips"
    if not (clips / "clips.json").exists():
        endomix(["simulate", "--out", str(sim), "--frames", str(args.frames), "--size", str(args.size),
                 "--seed", "5", "--overwrite", "-q"])
        endomix(["clip", str(sim / "video.mp4"), "--out", str(clips), "--seconds", str(args.frames / 30),
                 "--size", str(args.size), "-q"])
    for m in args.matchers.split(","):
        out = work / f"sfm_{m}"
        subprocess.run(["rm", "-rf", str(out)], check=True)
        wall, log = endomix(["build-sfm", str(clips), "--out", str(out), "--matcher", m, "--max-gap", "20",
                             "--device", "cuda", "--verbose"])
        st = STAGE_LINE.search(log)
        man = json.loads((out / "manifest.json").read_text())
        print(json.dumps({"matcher": m, "device": torch.cuda.get_device_name(0), "wall_s": round(wall, 1),
                          "stage_s": dict(zip(STAGES, (float(x or 0) for x in st.groups()), strict=True)) if st
                          else {}, "pairs": man["totals"]["pairs"]}), flush=True)


if __name__ == "__main__":
    main()
