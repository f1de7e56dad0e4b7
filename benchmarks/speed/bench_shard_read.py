"""Random-access pair reads from shards (decode included), per frame encoding, in one process.

Builds a dataset of 384x384 synthetic pairs (default 200: 10 source frames x 20 warps) once per
encoding (png, jpeg, raw) in a temporary folder, then reads pairs in a seeded random order through
``ShardDataset`` (both frames decoded, both FOV masks, correspondences, H) and prints pairs/s, wall
and per CPU-second of the process (the steadier figure on a shared machine). JPEG is also read the
way the reader did before issue 11 (h5py slicing, BGR decode + BGR->RGB), the configurations
alternating round by round so that load changes hit them alike. Then the JPEG decode alone, per
frame, for the candidate decoders (PIL, OpenCV with and without its BGR->RGB pass, torchvision one
frame or both frames of a pair per call, OpenCV's DCT half-size decode), each checked against the
reader's pixels. Target: at least 500 pairs/s.

Run: .venv/bin/python benchmarks/speed/bench_shard_read.py [--reads 600] [--rounds 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import h5py  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks" / "speed"))

from bench_synthetic import source_images  # noqa: E402

from endomix.labels.synthetic import SyntheticConfig, build_synthetic  # noqa: E402
from endomix.shards.reader import ShardDataset, decode_frame  # noqa: E402


class BeforeReader(ShardDataset):
    """The reader as it was before issue 11, for the side-by-side figure: h5py slicing for frames
    and masks, OpenCV's BGR decode and a BGR->RGB pass."""

    @staticmethod
    def _frame(oc, i: int, encoding: str) -> np.ndarray:
        data = oc.frames[i]
        if encoding == "raw":
            return np.asarray(data)
        return cv2.cvtColor(cv2.imdecode(np.asarray(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def _clip(self, ci: int):
        oc = super()._clip(ci)
        oc.mask = lambda i, oc=oc: oc.masks[i].astype(bool)
        return oc


def time_reads(ds: ShardDataset, reads: int, seed: int = 0) -> tuple[float, float]:
    """(pairs per wall second, pairs per CPU second) for ``reads`` seeded random-access reads."""
    order = np.random.default_rng(seed).integers(0, len(ds), reads)
    for i in range(min(len(ds), 8)):  # untimed: opens the handles
        ds[i]
    t, c = time.perf_counter(), time.process_time()
    n = 0
    for i in order:
        p = ds[int(i)]
        n += len(p.corr) > 0
    return n / (time.perf_counter() - t), n / max(time.process_time() - c, 1e-9)


def _pil(b: np.ndarray) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(b.tobytes())).convert("RGB"))


def decode_only(shard: Path, rounds: int) -> list[dict]:
    """CPU ms per frame of each candidate JPEG decoder on one shard's stored frames."""
    from torchvision.io import ImageReadMode, decode_jpeg

    with h5py.File(shard, "r") as f:
        bufs = [np.asarray(g["frames"][i]) for g in f["clips"].values() for i in range(len(g["frames"]))]
    pairs = [bufs[i: i + 2] for i in range(0, len(bufs) - 1, 2)]
    ref = [decode_frame(b) for b in bufs]
    cands = {
        "PIL (libjpeg-turbo), .convert('RGB')": lambda: [_pil(b) for b in bufs],
        "OpenCV imdecode BGR + cvtColor (the path before)":
            lambda: [cv2.cvtColor(cv2.imdecode(b, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for b in bufs],
        "OpenCV imdecode IMREAD_COLOR_RGB (the reader)":
            lambda: [cv2.imdecode(b, cv2.IMREAD_COLOR_RGB) for b in bufs],
        "torchvision decode_jpeg, one frame a call":
            lambda: [decode_jpeg(torch.from_numpy(b), mode=ImageReadMode.RGB).permute(1, 2, 0).numpy()
                     for b in bufs],
        "torchvision decode_jpeg, both frames of a pair in one call":
            lambda: [t.permute(1, 2, 0).numpy() for pr in pairs
                     for t in decode_jpeg([torch.from_numpy(b) for b in pr], mode=ImageReadMode.RGB)],
        "OpenCV IMREAD_REDUCED_COLOR_2 (192x192: DCT half size)":
            lambda: [cv2.imdecode(b, cv2.IMREAD_REDUCED_COLOR_2) for b in bufs],
    }
    n = {k: len(bufs) if "both" not in k else 2 * len(pairs) for k in cands}
    times: dict[str, list[float]] = {k: [] for k in cands}
    same: dict[str, str] = {}
    for r in range(rounds):
        for k, fn in cands.items():
            c = time.thread_time()
            out = fn()
            times[k].append((time.thread_time() - c) / n[k])
            if r == 0:
                full = [o for o in out if o.shape == ref[0].shape]
                same[k] = ("identical" if len(full) == len(out) and all(np.array_equal(o, q) for o, q in
                                                                          zip(out, ref, strict=False))
                           else "other size" if not full else "differs")
    return [{"decoder": k, "ms_per_frame_cpu": 1e3 * float(np.median(v)), "pixels": same[k]}
            for k, v in times.items()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=10)
    ap.add_argument("--pairs-per-image", type=int, default=20)
    ap.add_argument("--reads", type=int, default=600)
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds per configuration (median kept)")
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (1 = per-core figure)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    torch.set_num_threads(args.threads)
    result: dict = {"load": os.getloadavg(), "reads": args.reads, "rounds": args.rounds, "reader": [], "decode": []}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        images = source_images(tmp)[: args.images]
        print(f"{len(images) * args.pairs_per_image} pairs of 384x384 from {len(images)} frames; "
              f"{args.reads} random reads x {args.rounds} rounds; threads {args.threads}; "
              f"load {os.getloadavg()[0]:.1f}")
        configs = []
        for enc in ("png", "jpeg", "raw"):
            out = tmp / enc
            build_synthetic(images, out, SyntheticConfig(pairs_per_image=args.pairs_per_image, encoding=enc,
                                                         images_per_shard=5))
            size_mb = sum(p.stat().st_size for p in out.glob("shard-*.h5")) / 1e6
            configs.append((enc, out, ShardDataset, size_mb))
            if enc == "jpeg":
                configs.append(("jpeg (before)", out, BeforeReader, size_mb))
        rates: dict[str, list[tuple[float, float]]] = {c[0]: [] for c in configs}
        for r in range(args.rounds):
            for name, out, reader, _ in configs:
                ds = reader(out)
                rates[name].append(time_reads(ds, args.reads, seed=r))
                ds.close()
        for name, _, _, size_mb in configs:
            wall = float(np.median([w for w, _ in rates[name]]))
            cpu = float(np.median([c for _, c in rates[name]]))
            verdict = "meets" if wall >= 500 else "below"
            print(f"{name:18s}: {wall:8.1f} pairs/s wall, {cpu:8.1f} per CPU-second  ({verdict} the 500 pairs/s "
                  f"target; {size_mb:.1f} MB on disk)")
            result["reader"].append({"config": name, "pairs_per_s": wall, "pairs_per_cpu_s": cpu, "mb": size_mb})
        print("JPEG decode alone (CPU ms per 384x384 frame, median of rounds; pixels vs the reader's):")
        for row in decode_only(tmp / "jpeg" / "shard-00000.h5", max(5, 5 * args.rounds)):
            print(f"  {row['ms_per_frame_cpu']:6.3f}  {row['pixels']:10s}  {row['decoder']}")
            result["decode"].append(row)
    result["load_end"] = os.getloadavg()
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
