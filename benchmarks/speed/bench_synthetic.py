"""Throughput of synthetic pair generation at 384x384, on one core.

Measures (1) the producer: ``make_pair`` on a prepared 384x384 source (draw, checks, warp, mask,
2000 correspondences), without and with the elastic field; (2) the full ``build_synthetic`` with one
worker (reading sources, cropping, producing, PNG/JPEG encoding, HDF5 writing, checksums; the
one-off import of torch & co. by the manifest's version probe is done before timing). Target:
at least 100 pairs/s per core for (1). Prints one line per figure.

Run: .venv/bin/python benchmarks/speed/bench_synthetic.py [--pairs 300]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from endomix.labels.sources import collect_sources, load_source, square_crop_resize  # noqa: E402
from endomix.labels.synthetic import SyntheticConfig, build_synthetic, make_pair  # noqa: E402
from endomix.shards.builder import software_versions, unit_rng  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "bladder-cystoscopy"


def source_images(tmp: Path) -> list[Path]:
    """The real bladder frames, or (where they are absent) smooth random textures in a circle."""
    if DATA.is_dir():
        return sorted(DATA.glob("*.png"))
    rng = np.random.default_rng(0)
    out = []
    for i in range(11):
        img = cv2.GaussianBlur(rng.integers(0, 256, (350, 350, 3)).astype(np.uint8), (0, 0), 3)
        yy, xx = np.mgrid[0:350, 0:350]
        img[(xx - 175) ** 2 + (yy - 175) ** 2 > 170 ** 2] = 0
        p = tmp / f"tex_{i:02d}.png"
        cv2.imwrite(str(p), img)
        out.append(p)
    return out


def bench_producer(images: list[Path], n: int, elastic: bool) -> tuple[float, float]:
    """(pairs per wall second, pairs per CPU second of this process); the second is the per-core
    figure that holds on a shared, loaded machine."""
    cfg = SyntheticConfig(elastic=elastic)
    units = collect_sources(images[:1])
    img, mask, _ = load_source(units[0])
    src, smask = square_crop_resize(img, mask, cfg.size)
    rng = unit_rng(0, 0)
    make_pair(src, smask, rng, cfg)  # warm-up
    t, c = time.perf_counter(), time.process_time()
    done = 0
    for _ in range(n):
        pair, _info = make_pair(src, smask, rng, cfg)
        done += pair is not None
    return done / (time.perf_counter() - t), done / (time.process_time() - c)


def bench_build(images: list[Path], tmp: Path, pairs_per_image: int, encoding: str) -> tuple[float, int]:
    cfg = SyntheticConfig(pairs_per_image=pairs_per_image, encoding=encoding, images_per_shard=4, workers=1)
    t = time.perf_counter()
    man = build_synthetic(images, tmp / f"build_{encoding}", cfg)
    dt = time.perf_counter() - t
    return man["totals"]["pairs"] / dt, man["totals"]["pairs"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=300, help="pairs timed for the producer")
    ap.add_argument("--build-pairs-per-image", type=int, default=8)
    args = ap.parse_args()
    cv2.setNumThreads(1)  # per-core figures
    software_versions()  # the manifest's version probe imports torch etc. once; keep it out of the timing
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        images = source_images(tmp)
        print(f"sources: {len(images)} images from {images[0].parent}; 384x384, 2000 correspondences/pair, "
              f"1 thread (cv2.setNumThreads(1))")
        w, c = bench_producer(images, args.pairs, elastic=False)
        print(f"producer make_pair (homography):           {w:8.1f} pairs/s wall, {c:8.1f} pairs/CPU-s "
              "(target >= 100)")
        w, c = bench_producer(images, max(50, args.pairs // 3), elastic=True)
        print(f"producer make_pair (homography + elastic): {w:8.1f} pairs/s wall, {c:8.1f} pairs/CPU-s")
        for enc in ("png", "jpeg"):
            r, n = bench_build(images, tmp, args.build_pairs_per_image, enc)
            print(f"full build, 1 worker, {enc:4s} ({n} pairs):      {r:8.1f} pairs/s wall")


if __name__ == "__main__":
    main()
