"""Activation memory of one training step per sample, with and without activation checkpointing, and
the projected peak of a batch-16 bf16 step (issue 21: the base model on a 24 GB GPU).

Each (checkpointing, batch) case is one real ``matcher.train.train_step`` (forward of both images,
RMSR loss, backward, AdamW) on random images with 10 labelled points per pair, in a fresh child
process so that peaks do not mix. In the child, the model and AdamW are created and the optimiser
state is allocated (one step on zero gradients); then the step is measured:

- CPU: peak RSS of the step (VmHWM after resetting it, Linux; else ``getrusage`` ru_maxrss) minus the
  RSS before it, minus the gradients (4 B per trainable parameter, allocated by the step);
- CUDA: ``torch.cuda.max_memory_allocated`` of the step minus the allocated memory before it, minus
  the gradients; the absolute peaks (allocated and reserved) are reported as well.

``activation = fixed + per_sample * batch`` is fitted by least squares over the batches, and the
peak of a ``--target-batch`` step in bf16 projected as ``16 B/param`` (fp32 weights, gradients and
AdamW's two moments) ``+ 0.5 * (fixed + per_sample * target)``, assuming activations halve in bf16
(GroupNorm and the loss stay float32 under autocast, so this is a lower bound; measure on the GPU).
MGDA with T domains adds about (T + 1) * 4 B/param of float32 per-task gradients.

    python benchmarks/speed/bench_train_memory.py          # base @384, batches 1,2,4, CPU: ~12 GB, minutes
    python benchmarks/speed/bench_train_memory.py --preset tiny --size 64 --batches 1,2
    python benchmarks/speed/bench_train_memory.py --device cuda --bf16 --batches 16 --checkpointing on \
        --domains 2 --accumulate 1,2,4       # the GPU check (benchmarks/gpu_all.sh): measured, not projected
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
GIB = 2**30
CUDA_CONTEXT_GIB = 1.0  # the CUDA context and allocator slack, outside torch's own accounting


# --------------------------------------------------------------------------------------------------
# The child: one measured step


def _status_kib(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux): ru_maxrss would also hold peaks from before the step
    (and, across exec, the parent's)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return _status_kib("VmHWM") is not None


def measure(preset: str, size: int, batch: int, checkpointing: bool, device: str, bf16: bool, domains: int,
            accumulate: int) -> dict:
    import dataclasses
    import gc

    import torch

    from matcher.loss import LossConfig
    from matcher.model import PRESETS, build_model, count_parameters
    from matcher.train import (
        DistContext,
        MGDAState,
        StageConfig,
        StepContext,
        build_optimizer,
        build_scheduler,
        train_step,
    )

    dev = torch.device(device)
    model = build_model(dataclasses.replace(PRESETS[preset], img_size=size), seed=0).to(dev)
    model.set_checkpointing(checkpointing)
    stage = StageConfig(name="bench", epochs=1, batch_size=batch, lr=5e-6, mgda=domains > 1, accumulate=accumulate)
    opt = build_optimizer(model, stage)
    ctx = StepContext(model=model, ddp=None, optimizer=opt, scheduler=build_scheduler(opt, stage, 100), stage=stage,
                      loss_cfg=LossConfig(), n_domains=max(1, domains), dist=DistContext(device=dev), bf16=bf16)
    params = [p for p in model.parameters() if p.requires_grad]
    # Allocate AdamW's moments now, so that the step's growth is its activations and gradients.
    for p in params:
        p.grad = torch.zeros_like(p)
    opt.step()
    opt.zero_grad(set_to_none=True)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_train import random_batch

    b = random_batch(batch, size, domains, dev)
    grad_bytes = 4 * sum(p.numel() for p in params)
    gc.collect()
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
        source = "torch.cuda.max_memory_allocated"
    else:
        source = "VmHWM" if _reset_peak_rss() else "ru_maxrss"
        before = (_status_kib("VmRSS") or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024
    t0 = time.perf_counter()
    res = train_step(ctx, b, MGDAState.fresh(max(1, domains)), 0)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    row = {"preset": preset, "size": size, "batch": batch, "checkpointing": checkpointing, "device": device,
           "bf16": bf16, "domains": domains, "accumulate": accumulate, "mgda_solved": res.mgda_solved,
           "parameters": count_parameters(model), "trainable": sum(p.numel() for p in params),
           "step_s": seconds, "peak_source": source, "before_gib": before / GIB, "grads_gib": grad_bytes / GIB}
    if dev.type == "cuda":
        peak = torch.cuda.max_memory_allocated()
        row |= {"peak_allocated_gib": peak / GIB, "peak_reserved_gib": torch.cuda.max_memory_reserved() / GIB,
                "device_name": torch.cuda.get_device_name(dev)}
    else:
        peak = (_status_kib("VmHWM") if source == "VmHWM" else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
        peak *= 1024
        row["peak_rss_gib"] = peak / GIB
    row["activation_gib"] = (peak - before - grad_bytes) / GIB
    return row


# --------------------------------------------------------------------------------------------------
# The parent: cases, fit, projection


def fit_line(batches: list[int], values: list[float]) -> tuple[float, float]:
    """Least-squares (fixed, per_sample) of ``value = fixed + per_sample * batch``."""
    n = len(batches)
    mb, mv = sum(batches) / n, sum(values) / n
    sxx = sum((b - mb) ** 2 for b in batches)
    slope = sum((b - mb) * (v - mv) for b, v in zip(batches, values, strict=True)) / sxx
    return mv - slope * mb, slope


def project(fixed: float, per_sample: float, params: int, target: int) -> dict:
    """The peak of a ``target``-batch bf16 step (GiB): 16 B/param plus half the fp32 activations."""
    state = 16 * params / GIB
    act = 0.5 * (fixed + per_sample * target)
    return {"params_state_gib": state, "activation_bf16_gib": act, "peak_gib": state + act}


def _run_child(a: argparse.Namespace, batch: int, ck: bool, acc: int) -> dict:
    cmd = [sys.executable, __file__, "--child", "--preset", a.preset, "--size", str(a.size), "--batches", str(batch),
           "--checkpointing", "on" if ck else "off", "--device", a.device, "--domains", str(a.domains),
           "--accumulate", str(acc)] + (["--bf16"] if a.bf16 else [])
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    if out.returncode != 0:
        raise SystemExit(f"batch {batch}, checkpointing {ck}: the child failed\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="base", choices=["base", "tiny"])
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--batches", default="1,2,4", help="Comma-separated batch sizes (pairs), one child each.")
    ap.add_argument("--checkpointing", default="both", choices=["both", "on", "off"])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--bf16", action="store_true", help="Measure under bf16 autocast (on CPU: usually slower).")
    ap.add_argument("--domains", type=int, default=1, help="Domains in the batch; > 1 measures the MGDA step.")
    ap.add_argument("--accumulate", default="1",
                    help="Micro-batches per step (a stage's accumulate); comma-separated: one case each.")
    ap.add_argument("--target-batch", type=int, default=16, help="Batch of the projection.")
    ap.add_argument("--fits-gib", type=float, default=24.0, help="GPU memory to check the peak against.")
    ap.add_argument("--json", action="store_true", help="Print the result as JSON only.")
    ap.add_argument("--json-out", type=Path, help="Also write the result as JSON to this file.")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    batches = [int(x) for x in a.batches.split(",") if x.strip()]
    accs = [int(x) for x in a.accumulate.split(",") if x.strip()]
    if a.child:
        print(json.dumps(measure(a.preset, a.size, batches[0], a.checkpointing == "on", a.device, a.bf16, a.domains,
                                 accs[0])))
        return
    if a.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            print("bench_train_memory.py: no CUDA GPU visible (torch.cuda.is_available() is False); run it on a GPU "
                  "machine or with --device cpu", file=sys.stderr)
            sys.exit(2)
    modes = {"both": [False, True], "on": [True], "off": [False]}[a.checkpointing]
    rows = []
    for ck in modes:
        for acc in accs:
            for batch in batches:
                rows.append(_run_child(a, batch, ck, acc))
                if not a.json:
                    r = rows[-1]
                    peak = r.get("peak_rss_gib", r.get("peak_allocated_gib"))
                    print(f"checkpointing {'on ' if ck else 'off'} accumulate {acc} batch {batch:3d}: activations "
                          f"{r['activation_gib']:7.3f} GiB ({r['activation_gib'] / batch:6.3f} per pair), peak "
                          f"{peak:7.3f} GiB, step {r['step_s']:.1f} s", flush=True)
    result: dict = {"preset": a.preset, "size": a.size, "device": a.device, "bf16": a.bf16, "domains": a.domains,
                    "parameters": rows[0]["parameters"], "rows": rows, "fit": {}, "projection": {},
                    "fits_gib": a.fits_gib}
    params = rows[0]["parameters"]
    for ck, acc in [(ck, acc) for ck in modes for acc in accs]:
        mine = [r for r in rows if r["checkpointing"] == ck and r["accumulate"] == acc]
        key = ("on" if ck else "off") + (f"/accumulate {acc}" if acc > 1 else "")
        if len({r["batch"] for r in mine}) >= 2:
            fixed, per = fit_line([r["batch"] for r in mine], [r["activation_gib"] for r in mine])
            result["fit"][key] = {"fixed_gib": fixed, "per_sample_gib": per}
            if not a.bf16:  # the halving assumption projects fp32 measurements only
                p = project(fixed, per, params, a.target_batch)
                p["fits"] = p["peak_gib"] + CUDA_CONTEXT_GIB <= a.fits_gib
                result["projection"][key] = p
        if a.device == "cuda":
            for r in mine:
                r["fits"] = r["peak_reserved_gib"] + CUDA_CONTEXT_GIB <= a.fits_gib
    if a.json_out is not None:
        a.json_out.write_text(json.dumps(result, indent=1))
    if a.json:
        print(json.dumps(result, indent=1))
        return
    print(f"\n{a.preset} @{a.size}, {a.device}{' bf16' if a.bf16 else ''}, {params / 1e6:.1f} M parameters "
          f"(weights + gradients + AdamW = {16 * params / GIB:.2f} GiB), peaks from {rows[0]['peak_source']}")
    print("checkpointing            fixed GiB   per pair GiB")
    for key, f in result["fit"].items():
        print(f"{key:22s}   {f['fixed_gib']:9.3f}   {f['per_sample_gib']:12.3f}")
    for key, p in result["projection"].items():
        print(f"projected batch {a.target_batch} bf16, checkpointing {key}: {p['peak_gib']:.2f} GiB "
              f"({p['params_state_gib']:.2f} state + {p['activation_bf16_gib']:.2f} activations) -> "
              f"{'fits' if p['fits'] else 'does not fit'} {a.fits_gib:g} GiB with {CUDA_CONTEXT_GIB:g} GiB for the "
              f"CUDA context (assumes activations halve in bf16)")
    if a.domains <= 1 and result["projection"]:
        print(f"MGDA with T domains adds about (T + 1) x 4 B/param = {(3 * 4 * params) / GIB:.2f} GiB for T = 2")
    for r in rows:
        if a.device == "cuda":
            verdict = "FITS" if r["fits"] else "DOES NOT FIT"
            print(f"measured batch {r['batch']}, checkpointing {'on' if r['checkpointing'] else 'off'}, accumulate "
                  f"{r['accumulate']}: peak allocated "
                  f"{r['peak_allocated_gib']:.2f} GiB, reserved {r['peak_reserved_gib']:.2f} GiB -> {verdict} "
                  f"{a.fits_gib:g} GiB (with {CUDA_CONTEXT_GIB:g} GiB context) on {r['device_name']}")


if __name__ == "__main__":
    main()
