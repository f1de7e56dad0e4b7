"""Train-step time and peak memory on CPU: tiny (batch 16) and base (batch 2).

Each configuration runs in its own subprocess, so the peak RSS (resource.getrusage) is its own.
A step is the real ``matcher.train.train_step``: forward of both images, RMSR loss, backward,
AdamW; ``--mgda`` adds the two-domain MGDA step (one forward, two per-task backward passes, the
min-norm solve). Inputs are random images with 10 labelled points per pair (no data loading).

    .venv/bin/python benchmarks/speed/bench_train.py    # tiny b16 @256, tiny b16 @256 + MGDA, base b2 @384
    .venv/bin/python benchmarks/speed/bench_train.py --only tiny --size 128 --batch 4
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CASES = [("tiny", 16, 256, False), ("tiny", 16, 256, True), ("base", 2, 384, False)]


def make_step(preset: str, batch: int, size: int, mgda: bool, device=None, bf16: bool = False,
              total_steps: int = 100):
    """The model, a :class:`matcher.train.StepContext` and one random batch for timing ``train_step``.

    Random images with 10 labelled points per pair on ``device`` (CPU by default), seeded; with
    ``mgda`` the pairs alternate between two domains. Shared by bench_train.py and gpu_train.py.
    """
    import dataclasses

    import torch

    from matcher.loss import LossConfig
    from matcher.model import PRESETS, build_model
    from matcher.train import DistContext, StageConfig, StepContext, build_optimizer, build_scheduler

    dev = torch.device("cpu") if device is None else torch.device(device)
    torch.manual_seed(0)
    model = build_model(dataclasses.replace(PRESETS[preset], img_size=size)).to(dev)
    stage = StageConfig(name="bench", epochs=1, batch_size=batch, lr=5e-6, mgda=mgda, mgda_every=1)
    opt = build_optimizer(model, stage)
    ctx = StepContext(
        model=model,
        ddp=None,
        optimizer=opt,
        scheduler=build_scheduler(opt, stage, total_steps),
        stage=stage,
        loss_cfg=LossConfig(),
        n_domains=2,
        dist=DistContext(device=dev),
        bf16=bf16,
    )
    batch_d = random_batch(batch, size, 2 if mgda else 1, dev)
    return model, ctx, batch_d


def random_batch(batch: int, size: int, domains: int, dev, k: int = 10) -> dict:
    """A seeded batch of random pairs with ``k`` labelled points each, samples spread over ``domains``
    (shared with bench_train_memory.py)."""
    import torch

    g = torch.Generator(device=dev).manual_seed(0)
    return {
        "image_s": torch.rand(batch, 3, size, size, generator=g, device=dev),
        "image_t": torch.rand(batch, 3, size, size, generator=g, device=dev),
        "mask_s": torch.ones(batch, size, size, dtype=torch.bool, device=dev),
        "mask_t": torch.ones(batch, size, size, dtype=torch.bool, device=dev),
        "pts_s": torch.rand(batch, k, 2, generator=g, device=dev) * (size - 1),
        "pts_t": torch.rand(batch, k, 2, generator=g, device=dev) * (size - 1),
        "valid": torch.ones(batch, k, dtype=torch.bool, device=dev),
        "domain": torch.arange(batch, device=dev) % max(1, domains),
    }


def one(preset: str, batch: int, size: int, mgda: bool, steps: int, threads: int) -> dict:
    """Time ``steps`` train steps after one warm-up step; returns the figures."""
    import torch

    from matcher.model import count_parameters
    from matcher.train import MGDAState, train_step

    torch.set_num_threads(threads)
    model, ctx, batch_d = make_step(preset, batch, size, mgda)
    state = MGDAState.fresh(2)
    train_step(ctx, batch_d, state, 0)  # warm-up
    times = []
    for i in range(steps):
        t0 = time.perf_counter()
        res = train_step(ctx, batch_d, state, i + 1)
        times.append(time.perf_counter() - t0)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "preset": preset,
        "batch": batch,
        "size": size,
        "mgda": mgda,
        "threads": threads,
        "parameters": count_parameters(model),
        "step_s_mean": sum(times) / len(times),
        "step_s_min": min(times),
        "pairs_per_s": batch / (sum(times) / len(times)),
        "peak_rss_gib": peak_kib / 2**20,
        "mgda_solved": res.mgda_solved,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=["tiny", "base"], help="Run one preset (with --batch/--size).")
    ap.add_argument("--batch", type=int)
    ap.add_argument("--size", type=int)
    ap.add_argument("--mgda", action="store_true")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    ap.add_argument("--glibc-malloc", action="store_true",
                    help="leave glibc's malloc as it is (endomix train keeps freed memory: endomix.malloc)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        if not a.glibc_malloc:
            from endomix.malloc import keep_freed_memory

            keep_freed_memory()  # as endomix train does
        print(json.dumps(one(a.only, a.batch, a.size, a.mgda, a.steps, a.threads)))
        return
    cases = (
        CASES
        if a.only is None
        else [
            (
                a.only,
                a.batch or (16 if a.only == "tiny" else 2),
                a.size or (256 if a.only == "tiny" else 384),
                a.mgda,
            )
        ]
    )
    rows = []
    for preset, batch, size, mgda in cases:
        cmd = [
            sys.executable,
            __file__,
            "--child",
            "--only",
            preset,
            "--batch",
            str(batch),
            "--size",
            str(size),
            "--steps",
            str(a.steps),
            "--threads",
            str(a.threads),
        ] + (["--mgda"] if mgda else []) + (["--glibc-malloc"] if a.glibc_malloc else [])
        out = subprocess.run(
            cmd, cwd=REPO, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}
        )
        if out.returncode != 0:
            print(f"{preset} b{batch}: failed\n{out.stderr[-2000:]}", file=sys.stderr)
            continue
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(
            f"{r['preset']:5s} batch {r['batch']:2d} @{r['size']} mgda={str(r['mgda']):5s} "
            f"threads {r['threads']}: {r['step_s_mean']:.2f} s/step (min {r['step_s_min']:.2f}), "
            f"{r['pairs_per_s']:.2f} pairs/s, peak RSS {r['peak_rss_gib']:.2f} GiB, "
            f"{r['parameters'] / 1e6:.1f} M parameters",
            flush=True,
        )
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
