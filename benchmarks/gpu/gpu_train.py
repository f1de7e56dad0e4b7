"""GPU training benchmark: base EndoMatcher, batch 16, 384x384, bf16 autocast.

Prints steps/s, pairs/s and ``torch.cuda.max_memory_allocated`` for the plain step and the
two-domain MGDA step (``matcher.train.train_step``: forward, RMSR loss, backward, AdamW; the MGDA
step adds one per-task backward and the min-norm solve). Random inputs, 10 points per pair, no
data loading. Exits with a message (code 2) on a machine without CUDA.

    python benchmarks/gpu/gpu_train.py                      # base, batch 16, bf16, 10 timed steps
    python benchmarks/gpu/gpu_train.py --batch 8 --no-bf16 --steps 20
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def bench(preset: str, batch: int, size: int, bf16: bool, mgda: bool, steps: int, warmup: int) -> dict:
    import torch

    from matcher.model import count_parameters
    from matcher.train import MGDAState, train_step

    # The model, step context and random batch are bench_train.py's (benchmarks/speed/).
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "speed"))
    from bench_train import make_step

    dev = torch.device("cuda", 0)
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    model, ctx, b = make_step(preset, batch, size, mgda, device=dev, bf16=bf16, total_steps=1000)
    state = MGDAState.fresh(2)
    for i in range(warmup):
        train_step(ctx, b, state, i)
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for i in range(steps):
        train_step(ctx, b, state, warmup + i)
    torch.cuda.synchronize()
    dt = (time.perf_counter() - t0) / steps
    return {
        "preset": preset,
        "batch": batch,
        "size": size,
        "bf16": bf16,
        "mgda": mgda,
        "parameters": count_parameters(model),
        "steps_per_s": 1.0 / dt,
        "pairs_per_s": batch / dt,
        "step_ms": 1000.0 * dt,
        "max_memory_allocated_gib": torch.cuda.max_memory_allocated() / 2**30,
        "device": torch.cuda.get_device_name(0),
        "torch": torch.__version__,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="base", choices=["base", "tiny"])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--no-bf16", action="store_true")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--skip-mgda", action="store_true")
    a = ap.parse_args()
    import torch

    if not torch.cuda.is_available():
        print(
            "gpu_train.py: no CUDA GPU visible (torch.cuda.is_available() is False); run it on a GPU machine",
            file=sys.stderr,
        )
        sys.exit(2)
    rows = []
    for mgda in [False] if a.skip_mgda else [False, True]:
        r = bench(a.preset, a.batch, a.size, not a.no_bf16, mgda, a.steps, a.warmup)
        rows.append(r)
        print(
            f"{r['device']}: {r['preset']} batch {r['batch']} @{r['size']} "
            f"bf16={r['bf16']} mgda={r['mgda']}: "
            f"{r['steps_per_s']:.2f} steps/s ({r['pairs_per_s']:.1f} pairs/s, {r['step_ms']:.0f} ms/step), "
            f"max allocated {r['max_memory_allocated_gib']:.2f} GiB",
            flush=True,
        )
        torch.cuda.empty_cache()
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
