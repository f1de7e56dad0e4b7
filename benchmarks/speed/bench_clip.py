"""`endomix clip` speed on the real surgery video: frames per second per stage, and peak RSS.

The input is ``../shared/data/surgery-video/short_source.mp4`` (20 frames at 10 fps, 1920x1080,
MPEG-4 Part 2): cut into 1 s clips at 30 fps (60 output frames, each source frame used 3 times),
the tail kept. Two measurements per output size (``--sizes``, default 384 and the native 1920x1080):

* end to end: ``python -m endomix clip`` in a child process, wall seconds, output frames per
  second and the child's peak RSS (``wait4``);
* per stage, in this process, with the clip writer's own functions: pass 1 (decode every frame for
  its timestamp and the FOV sample), FOV detection, pass 2 (decode the frames the clips use),
  resize, PNG encoding and file writes. Stage seconds are the median of ``--repeats`` runs; per
  second rates count output frames for the write stage and source frames for decode and resize.

Run: .venv/bin/python benchmarks/speed/bench_clip.py [--sizes 384,none] [--repeats 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from childrun import run_endomix  # noqa: E402

from endomix.ingest.clips import ClipConfig  # noqa: E402
from endomix.ingest.clips.config import output_size  # noqa: E402
from endomix.ingest.clips.timing import _scan_input, resample_plan  # noqa: E402
from endomix.ingest.clips.write import _png_bytes, _resize  # noqa: E402
from endomix.ingest.fov import FovParams, detect_fov  # noqa: E402

VIDEO = ROOT.parent / "shared" / "data" / "surgery-video" / "short_source.mp4"


def end_to_end(video: Path, size: str, out: Path) -> dict:
    """Run the CLI in a child; wall seconds, output frames and the child's peak RSS."""
    wall, usage, _ = run_endomix(["clip", str(video), "--out", str(out), "--seconds", "1", "--keep-tail", "-q"]
                              + ([] if size == "none" else ["--size", size]))
    frames = len(list(out.glob("*/frames/*.png")))
    return {"wall_s": wall, "frames": frames, "fps": frames / wall, "peak_rss_mb": usage.ru_maxrss / 1024}


def stages(video: Path, size: str) -> dict:
    """Seconds of each stage of one clip run, replayed with the writer's functions."""
    cfg = ClipConfig(seconds=1.0, size=None if size == "none" else int(size), keep_tail=True)
    sec: dict[str, float] = {}
    t = time.perf_counter()
    scan = _scan_input(video, cfg)
    sec["pass 1: decode all (timestamps, FOV sample)"] = time.perf_counter() - t
    t = time.perf_counter()
    detect_fov(scan.samples, FovParams(dark_threshold=cfg.fov_dark_threshold,
                                             static_std=cfg.fov_static_std))
    sec["FOV detection"] = time.perf_counter() - t
    out_size = output_size(scan.original_size, cfg.size)
    t = time.perf_counter()
    _, idx = resample_plan(scan.timestamps, cfg.fps)
    sec["resample plan"] = time.perf_counter() - t
    uses = {int(i): int(np.sum(idx == i)) for i in np.unique(idx)}
    dec = res = enc = wr = before = 0.0
    with tempfile.TemporaryDirectory() as d:
        frames = scan.source.frames(decode=lambda i: i in uses)
        t = time.perf_counter()
        for i, (_, frame) in enumerate(frames):
            t1 = time.perf_counter()
            dec += t1 - t
            if i in uses:
                small = _resize(frame, out_size)
                t2 = time.perf_counter()
                png = _png_bytes(small, cfg.png_compression)
                t3 = time.perf_counter()
                for k in range(uses[i]):
                    png.tofile(Path(d) / f"{i:06d}_{k}.png")
                t4 = time.perf_counter()
                for _ in range(uses[i]):  # the path before: one encoding per output frame
                    _png_bytes(small, cfg.png_compression)
                res, enc, wr = res + t2 - t1, enc + t3 - t2, wr + t4 - t3
                before += time.perf_counter() - t4
            if i >= max(uses):
                break
            t = time.perf_counter()
        frames.close()
    sec["pass 2: decode used frames"] = dec
    sec["resize"] = res
    sec["PNG encode (once per source frame)"] = enc
    sec["file writes"] = wr
    return {"seconds": sec, "png_before_s": before, "source_frames": int(len(scan.timestamps)),
            "output_frames": int(len(idx)), "size": list(out_size), "original": list(scan.original_size)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--video", type=Path, default=VIDEO)
    ap.add_argument("--sizes", default="384,none", help="output sizes: long side, or none (native)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if not args.video.is_file():
        raise SystemExit(f"{args.video} not found (see ../shared/data/README.md)")
    result: dict = {"video": str(args.video), "load": os.getloadavg(), "sizes": {}}
    for size in args.sizes.split(","):
        runs, parts = [], []
        for r in range(args.repeats):
            with tempfile.TemporaryDirectory() as d:
                runs.append(end_to_end(args.video, size, Path(d) / f"clips{r}"))
            parts.append(stages(args.video, size))
        p0 = parts[0]
        med = {k: float(np.median([p["seconds"][k] for p in parts])) for k in p0["seconds"]}
        e2e = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
        print(f"size {size}: {p0['original'][0]}x{p0['original'][1]} -> {p0['size'][0]}x{p0['size'][1]}, "
              f"{p0['source_frames']} source frames -> {p0['output_frames']} output frames")
        print(f"  end to end (CLI, child process): {e2e['wall_s']:.2f} s wall, {e2e['fps']:.1f} output frames/s, "
              f"peak RSS {e2e['peak_rss_mb']:.0f} MB")
        total = sum(med.values())
        for k, v in med.items():
            n = p0["output_frames"] if k == "file writes" else p0["source_frames"]
            rate = f"{n / v:8.1f} frames/s" if v > 0 and k not in ("resample plan", "FOV detection") else ""
            print(f"  {k:46s} {v:7.3f} s {100 * v / total:5.1f}%  {rate}")
        png_before = float(np.median([p["png_before_s"] for p in parts]))
        print(f"  (PNG encode once per output frame, the path before: {png_before:.3f} s; stages total "
              f"{total:.2f} s = {p0['output_frames'] / total:.1f} output frames/s)")
        result["sizes"][size] = {"end_to_end": e2e, "stages_s": med, "png_before_s": png_before, **{k: p0[k] for k in
                                 ("source_frames", "output_frames", "size", "original")}}
    result["load_end"] = os.getloadavg()
    print(f"load average {result['load'][0]:.1f} -> {result['load_end'][0]:.1f}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
