"""Where one training step's time goes (issue 21 §2): data loading, forward, loss, backward, optimiser.

    python benchmarks/speed/profile_train_step.py --config pipelines/experiment_b.toml \
        --data D/synthetic-real D/synthetic-sim D/sfm D/depth --steps 12 [--no-mgda] [--ops 25]

Runs ``--steps`` real steps of the recipe's first stage through the trainer's own objects (the
first two are warm-up, not counted) and prints mean seconds per part, then torch.profiler's top ops
of one step. The parts are timed by wall clock around each call (CPU: synchronous), so they add up
to the step. MGDA solve steps (a forward and backward pass per domain) are reported apart from ordinary steps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--data", type=Path, nargs="+", required=True)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    ap.add_argument("--no-mgda", action="store_true", help="plain mean of the domains (no per-domain backward)")
    ap.add_argument("--ops", type=int, default=20, help="top ops of torch.profiler to print (0: none)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--losses", type=Path, help="also write every step's loss and seconds (JSON), to compare "
                    "two code trees' loss curves (benchmarks/speed/plot_step_losses.py)")
    ap.add_argument("--glibc-malloc", action="store_true",
                    help="leave glibc's malloc as it is (endomix train keeps freed memory: endomix.malloc)")
    a = ap.parse_args(argv)
    if not a.glibc_malloc:
        from endomix.malloc import keep_freed_memory

        keep_freed_memory()

    import dataclasses

    import torch

    from matcher.train.config import RunOptions, load_train_config
    from matcher.train.data import build_stage_data
    from matcher.train.loop import Trainer, _StageRun
    from matcher.train.step import _to_device, train_step

    torch.set_num_threads(a.threads)
    cfg = load_train_config(a.config, {})
    stage = cfg.stages[0]
    if a.no_mgda:
        stage = dataclasses.replace(stage, mgda=False)
    tr = Trainer(cfg, a.data, Path("/tmp/profile_train_step"), RunOptions(device="cpu"))
    data = build_stage_data(cfg, stage, tr.data, tr.dist)
    sc = _StageRun(stage, data, tr.model, tr.dist, cfg.loss)
    data.train.set_epoch(0)
    data.sampler.set_epoch(0, start_batch=0)
    def batches():
        # Epochs are short (max_steps_per_epoch): go on into the next one rather than stop.
        epoch = 0
        while True:
            data.train.set_epoch(epoch)
            data.sampler.set_epoch(epoch, start_batch=0)
            yield from data.loader
            epoch += 1

    it = batches()
    parts: dict[str, list[float]] = {"data": [], "step": [], "solve_step": []}
    per_step: list[dict] = []
    for i in range(a.steps + 2):
        t0 = time.perf_counter()
        batch = next(it)
        t1 = time.perf_counter()
        res = train_step(sc.ctx, batch, sc.mgda, i)
        t2 = time.perf_counter()
        per_step.append({"step": i + 1, "loss": res.loss, "seconds": t2 - t1, "solve": res.mgda_solved})
        if i >= 2:
            parts["data"].append(t1 - t0)
            parts["solve_step" if res.mgda_solved else "step"].append(t2 - t1)
    # One ordinary step split into forward+loss / backward / optimiser.
    batch = _to_device(next(it), tr.dist.device)
    sc.ctx.optimizer.zero_grad(set_to_none=True)
    t0 = time.perf_counter()
    amp = None
    desc_s, desc_t = sc.ctx.model(batch["image_s"], batch["image_t"], amp_dtype=amp, pts_s=batch["pts_s"])
    t1 = time.perf_counter()
    from matcher.loss import rmsr_loss

    out = rmsr_loss(desc_s, desc_t, batch["pts_s"], batch["pts_t"], valid=batch["valid"], mask_t=batch["mask_t"],
                    mask_s=batch["mask_s"], cfg=sc.ctx.loss_cfg, groups=batch["domain"], n_groups=sc.ctx.n_domains)
    loss = (out.per_point * out.kept.float()).sum() / out.kept.float().sum().clamp(min=1)
    t2 = time.perf_counter()
    loss.backward()
    t3 = time.perf_counter()
    sc.ctx.optimizer.step()
    t4 = time.perf_counter()
    split = {"forward": t1 - t0, "loss": t2 - t1, "backward": t3 - t2, "optimiser": t4 - t3}

    def mean(v: list[float]) -> float | None:
        return sum(v) / len(v) if v else None

    result = {"threads": a.threads, "batch": stage.batch_size, "size": cfg.input_size, "preset": cfg.model.preset,
              "mgda": stage.mgda, "mean_s": {k: mean(v) for k, v in parts.items()},
              "counts": {k: len(v) for k, v in parts.items()}, "one_step_split_s": split}
    if a.losses is not None:
        a.losses.write_text(json.dumps({"config": str(a.config), "threads": a.threads, "steps": per_step}) + "\n")
    if a.ops:
        from torch.profiler import ProfilerActivity, profile

        batch = next(it)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            train_step(sc.ctx, batch, sc.mgda, 1)
        table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=a.ops)
    if a.json:
        print(json.dumps(result, indent=1))
    else:
        print(json.dumps(result, indent=1))
        if a.ops:
            print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
