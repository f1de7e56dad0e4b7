"""One optimiser step, with or without MGDA, in one pass or in micro-batches (:func:`train_step`); see the
package docstring and docs/training.md for how the per-task gradients are combined.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as tdist
from torch import Tensor, nn

from endomix.errors import EndomixError
from matcher.loss import LossConfig, clip_lowest, clipped_count, rmsr_loss, usable_points
from matcher.mgda import mgda_weights, task_gradients
from matcher.train.config import StageConfig
from matcher.train.distributed import DistContext, all_reduce_sum
from matcher.train.optim import trainable_parameters

log = logging.getLogger(__name__)


class NonFiniteError(EndomixError):
    """A loss, gradient or weight became NaN or infinite; raised before the optimiser applies it.

    ``component`` names what (``"loss"``, ``"gradient"``, ``"weights"``); ``domain`` is the domain index
    of a per-domain loss or gradient (None for the combined ones). The training loop adds the step.
    """

    def __init__(self, component: str, domain: int | None, value: float):
        super().__init__(f"the {component} is {value}")
        self.component, self.domain, self.value = component, domain, value


def _finite_or_raise(values: Tensor, component: str, domains: list[int] | None) -> None:
    """Raise :class:`NonFiniteError` for the first non-finite entry of ``values`` (one per domain or one)."""
    ok = torch.isfinite(values)
    if bool(ok.all()):
        return
    i = int(torch.nonzero(~ok).flatten()[0])
    raise NonFiniteError(component, domains[i] if domains is not None else None, float(values[i]))


def _grad_sums(params: list[nn.Parameter]) -> Tensor:
    # A sum is NaN or inf as soon as one entry is: one cheap reduction per parameter.
    sums = [p.grad.detach().sum(dtype=torch.float32) for p in params if p.grad is not None]
    return torch.stack(sums).sum().reshape(1) if sums else torch.zeros(1)


@dataclass
class MGDAState:
    """The last MGDA weights per domain (NaN = never solved), reused between solves."""

    weights: Tensor
    noted_single: bool = False

    @classmethod
    def fresh(cls, n_domains: int) -> MGDAState:
        return cls(torch.full((n_domains,), float("nan"), dtype=torch.float64))


@dataclass
class StepContext:
    """What :func:`train_step` needs besides the batch."""

    model: nn.Module  # the module itself (never the DDP wrapper)
    ddp: nn.Module | None  # the DDP wrapper, for ordinary steps of a distributed run
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    stage: StageConfig
    loss_cfg: LossConfig
    n_domains: int
    dist: DistContext
    bf16: bool = False


@dataclass
class StepResult:
    """Figures of one step (global over ranks)."""

    loss: float
    task_losses: dict[int, float]
    weights: dict[int, float]
    lr: float
    mgda_solved: bool
    points: int


def _to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, Tensor) else v) for k, v in batch.items()}


def _forward_loss(net: nn.Module, batch: dict[str, Any], ctx: StepContext, kept: Tensor | None = None):
    amp = torch.bfloat16 if ctx.bf16 else None
    # The source's full-resolution map is read only at pts_s: the model samples it there directly.
    desc_s, desc_t = net(batch["image_s"], batch["image_t"], amp_dtype=amp, pts_s=batch["pts_s"])
    return rmsr_loss(
        desc_s,
        desc_t,
        batch["pts_s"],
        batch["pts_t"],
        valid=batch["valid"],
        mask_t=batch["mask_t"],
        mask_s=batch["mask_s"],
        cfg=ctx.loss_cfg,
        groups=batch["domain"],
        n_groups=ctx.n_domains,
        kept=kept,
    )


def _task_sums(out, domains: Tensor, n_domains: int) -> tuple[Tensor, Tensor]:
    """Per domain: the sum of kept per-point losses (differentiable) and the number of kept points."""
    kept = out.kept.float()
    s = torch.zeros(n_domains, device=kept.device).index_add(0, domains, (out.per_point * kept).sum(1))
    n = torch.zeros(n_domains, device=kept.device).index_add(0, domains, kept.sum(1))
    return s, n


def _needs_solve(state: MGDAState, tasks: list[int], step: int, every: int) -> bool:
    if step % every == 0:
        return True
    w = state.weights[tasks]
    return bool(torch.isnan(w).any() or w.sum() <= 0)


def _combined_grad(grads: list[Tensor], w: Tensor, params: list[nn.Parameter]) -> None:
    """Write ``sum_d w_d g_d`` (flat per-task gradients) into the parameters' ``.grad``."""
    flat = torch.zeros_like(grads[0])
    for wi, g in zip(w.tolist(), grads, strict=False):
        flat.add_(g, alpha=wi)
    off = 0
    for p in params:
        n = p.numel()
        p.grad = flat[off : off + n].view_as(p).to(p.dtype)
        off += n


def _weighted_loss(s: Tensor, n_global: Tensor, weights: dict[int, float], ctx: StepContext) -> Tensor:
    """This rank's share of the step loss from per-domain sums ``s``: ``sum_d w_d s_d / N_d`` with the
    given weights, or, without weights, the plain mean over every kept point of the global batch."""
    if weights:
        w_full = torch.zeros(ctx.n_domains, device=ctx.dist.device)
        for t, wv in weights.items():
            w_full[t] = wv
        return (w_full * s / n_global.clamp(min=1.0)).sum()
    return s.sum() / n_global.sum().clamp(min=1.0)


def train_step(ctx: StepContext, batch: dict[str, Any], mgda: MGDAState, step_in_stage: int) -> StepResult:
    """One optimiser step on one (local share of a) batch; returns global figures.

    Task weights: MGDA on the domains present in the global batch (solved every ``mgda_every``
    steps, reused otherwise; weight 1 when a single domain is present), or, without MGDA, the plain
    mean over every kept point of the batch. With ``stage.accumulate`` > 1 the batch goes through the
    network in that many micro-batches (see :func:`_accumulate`); the gradient is the same.
    """
    dist = ctx.dist
    params = trainable_parameters(ctx.model)
    ctx.model.train()
    batch = _to_device(batch, dist.device)
    domains = batch["domain"].long()
    # Domains with labelled points in the global batch, known before the forward pass, so every
    # rank takes the same branch (MGDA solve or not) and runs the same collectives.
    present = torch.zeros(ctx.n_domains, device=dist.device).index_add(
        0, domains, batch["valid"].float().sum(1)
    )
    tasks = torch.nonzero(all_reduce_sum(present, dist) > 0).flatten().tolist()
    use_mgda = ctx.stage.mgda and len(tasks) > 1
    if ctx.stage.mgda and len(tasks) == 1 and not mgda.noted_single:
        log.debug("MGDA: a batch with a single domain (%d) trains with weight 1; noted once", tasks[0])
        mgda.noted_single = True
    solve = use_mgda and _needs_solve(mgda, tasks, step_in_stage, ctx.stage.mgda_every)
    net = ctx.model if (solve or ctx.ddp is None) else ctx.ddp
    # The weights of an ordinary step are known before the forward pass; a solve finds them below.
    weights: dict[int, float] = {}
    if use_mgda and not solve:
        w_t = mgda.weights[tasks].float()
        weights = dict(zip(tasks, (w_t / w_t.sum()).tolist(), strict=False))
    elif not use_mgda and len(tasks) == 1:
        weights = {tasks[0]: 1.0}
    ctx.optimizer.zero_grad(set_to_none=True)
    if solve:
        s_global, n_global, loss_d, w_solved = _solve_step(ctx, batch, domains, tasks, params, mgda)
    elif ctx.stage.accumulate > 1:
        s_global, n_global, loss_d = _accumulate(ctx, net, batch, domains, tasks, weights)
    else:
        out = _forward_loss(net, batch, ctx)
        s_local, n_local = _task_sums(out, domains, ctx.n_domains)
        n_global = all_reduce_sum(n_local.detach().clone(), dist)
        s_global = all_reduce_sum(s_local.detach().clone(), dist)
        loss_d = s_global / n_global.clamp(min=1.0)
        # A NaN loss makes NaN gradients and then NaN weights: stop before anything is applied.
        _finite_or_raise(loss_d[tasks], "loss", tasks)
        # DDP averages gradients over ranks; scaling by the world size makes that the global sum.
        (_weighted_loss(s_local, n_global, weights, ctx) * dist.world_size).backward()
    if solve:
        weights = dict(zip(tasks, w_solved.tolist(), strict=False))
    _finite_or_raise(_grad_sums(params), "gradient", None)
    if ctx.stage.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(params, ctx.stage.grad_clip)
    ctx.optimizer.step()
    # Finite gradients can still give non-finite weights (an lr or weight decay far too large).
    weight_sum = torch.stack([p.detach().sum(dtype=torch.float32) for p in params]).sum().reshape(1)
    _finite_or_raise(weight_sum, "weights", None)
    lr = float(ctx.optimizer.param_groups[0]["lr"])
    ctx.scheduler.step()
    if weights:
        total = sum(weights[t] * float(loss_d[t]) for t in tasks)
    else:
        total = float(s_global.sum() / n_global.sum().clamp(min=1.0))
    return StepResult(
        loss=total,
        task_losses={t: float(loss_d[t]) for t in tasks},
        weights=weights,
        lr=lr,
        mgda_solved=bool(solve),
        points=int(n_global.sum()),
    )


def _micro_batches(batch: dict[str, Any], n: int) -> list[dict[str, Any]]:
    """The batch in ``n`` consecutive slices of near-equal size (empty ones left out)."""
    size = batch["image_s"].shape[0]
    bounds = [round(i * size / n) for i in range(n + 1)]
    return [
        {k: (v[a:b] if isinstance(v, Tensor) else v) for k, v in batch.items()}
        for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        if b > a
    ]


def _batch_kept(ctx: StepContext, parts: list[dict[str, Any]], batch: dict[str, Any], domains: Tensor) -> Tensor:
    """The (B, K) kept points of the whole local batch, as one forward pass of it would keep them.

    Residual clipping drops the lowest losses of each domain over the whole batch, so with
    ``clip_fraction`` > 0 a forward pass without gradients (no activations kept) over the
    micro-batches finds them first. It runs in a forked RNG, so the forward passes with gradients see
    the random state they would have seen without it.
    """
    h, w = batch["image_s"].shape[-2:]
    ok = usable_points(batch["pts_s"], batch["pts_t"], (h, w), batch["valid"], batch["mask_s"], batch["mask_t"])
    if ctx.loss_cfg.clip_fraction <= 0:
        return ok
    devices = [ctx.dist.device] if ctx.dist.device.type == "cuda" else []
    with torch.no_grad(), torch.random.fork_rng(devices=devices):
        per_point = torch.cat([_forward_loss(ctx.model, p, ctx).per_point for p in parts])
    return clip_lowest(per_point, ok, ctx.loss_cfg.clip_fraction, domains)


def _accumulate(
    ctx: StepContext,
    net: nn.Module,
    batch: dict[str, Any],
    domains: Tensor,
    tasks: list[int],
    weights: dict[int, float],
) -> tuple[Tensor, Tensor, Tensor]:
    """Forward and backward of the batch in ``stage.accumulate`` micro-batches, with the gradient of
    one pass over the whole batch in ``.grad``; returns (s_global, n_global, loss_d). Ordinary steps
    only (an MGDA solve goes by domain, :func:`_solve_step`).

    Exact because the step loss is linear in the per-point losses once the kept points and their
    global counts ``N_d`` are fixed: both are found before any backward pass (:func:`_batch_kept`), so
    each micro-batch adds its own ``sum_d w_d s_d / N_d``.
    """
    dist = ctx.dist
    parts = _micro_batches(batch, ctx.stage.accumulate)
    kept = _batch_kept(ctx, parts, batch, domains)
    n_local = torch.zeros(ctx.n_domains, device=dist.device).index_add(0, domains, kept.float().sum(1))
    n_global = all_reduce_sum(n_local.clone(), dist)
    s_local = torch.zeros(ctx.n_domains, device=dist.device)
    lo = 0
    for i, part in enumerate(parts):
        hi = lo + part["image_s"].shape[0]
        # Under DDP only the last micro-batch's backward all-reduces (the summed) gradients.
        sync = i == len(parts) - 1 or net is ctx.model
        with contextlib.nullcontext() if sync else net.no_sync():
            out = _forward_loss(net, part, ctx, kept=kept[lo:hi])
            s, _ = _task_sums(out, domains[lo:hi], ctx.n_domains)
            s_local += s.detach()
            (_weighted_loss(s, n_global, weights, ctx) * dist.world_size).backward()
        lo = hi
    s_global = all_reduce_sum(s_local.clone(), dist)
    loss_d = s_global / n_global.clamp(min=1.0)
    # Nothing is applied before the optimiser step, so checking the loss here still stops in time.
    _finite_or_raise(loss_d[tasks], "loss", tasks)
    return s_global, n_global, loss_d


def _select(batch: dict[str, Any], idx: Tensor) -> dict[str, Any]:
    """The samples ``idx`` of the batch (other entries as they are, as in :func:`_micro_batches`)."""
    return {k: (v.index_select(0, idx) if isinstance(v, Tensor) else v) for k, v in batch.items()}


def _domain_parts(domains: Tensor, tasks: list[int], limit: int) -> list[tuple[int, Tensor]]:
    """(task, sample indices) of this rank's samples of each task, in slices of at most ``limit``."""
    parts = []
    for t in tasks:
        idx = torch.nonzero(domains == t).flatten()
        parts += [(t, idx[i : i + limit]) for i in range(0, idx.numel(), limit)]
    return parts


def _task_grads_by_domain(
    ctx: StepContext, batch: dict[str, Any], domains: Tensor, tasks: list[int], params: list[nn.Parameter]
) -> tuple[dict[int, Tensor], Tensor, Tensor]:
    """Each task's flat gradient of ``s_d / N_d`` on this rank (``s_d``: the sum of the kept per-point
    losses of domain d here, ``N_d``: its global count of kept points), from a forward and a backward
    pass of each domain's own samples; returns (gradients by task, s_local, n_global).

    Exact, and as one pass over the whole batch with one backward pass per task would give it: a
    sample's loss depends on that sample alone (GroupNorm, weight-standardised convolutions and
    attention within a pair; no batch statistics), and residual clipping acts within each domain. So
    task d's gradient is that of its own samples, and together the passes cost about one ordinary
    step instead of one forward and T backward passes of the whole batch. The counts ``N_d`` follow
    from the usable points before any pass (clipping drops ``floor(fraction * n)`` of a domain's
    ``n``), so each gradient is taken as soon as its domain's pass is done, and one domain's graph is
    held at a time. With ``stage.accumulate`` > 1 a domain's samples go in slices of at most the
    micro-batch size; when that splits a domain, its kept points are fixed over the whole batch
    first (:func:`_batch_kept`).
    """
    dist = ctx.dist
    size = batch["image_s"].shape[0]
    limit = -(-size // ctx.stage.accumulate)
    parts = _domain_parts(domains, tasks, limit)
    split = any(int((domains == t).sum()) > limit for t in tasks)
    kept = _batch_kept(ctx, _micro_batches(batch, ctx.stage.accumulate), batch, domains) if split else None
    if kept is None:
        h, w = batch["image_s"].shape[-2:]
        ok = usable_points(batch["pts_s"], batch["pts_t"], (h, w), batch["valid"], batch["mask_s"], batch["mask_t"])
        n_ok = torch.zeros(ctx.n_domains, device=dist.device).index_add(0, domains, ok.float().sum(1))
        counts = [int(n) - clipped_count(int(n), ctx.loss_cfg.clip_fraction) for n in n_ok.tolist()]
        n_local = torch.tensor(counts, dtype=torch.float32, device=dist.device)
    else:
        n_local = torch.zeros(ctx.n_domains, device=dist.device).index_add(0, domains, kept.float().sum(1))
    n_global = all_reduce_sum(n_local.clone(), dist)
    s_local = torch.zeros(ctx.n_domains, device=dist.device)
    by_task: dict[int, Tensor] = {}
    for t, idx in parts:
        part_kept = None if kept is None else kept.index_select(0, idx)
        if float(n_local[t] if part_kept is None else part_kept.sum()) == 0:
            continue  # no kept point of the task here: its gradient is zero
        out = _forward_loss(ctx.model, _select(batch, idx), ctx, kept=part_kept)
        if part_kept is None and int(out.kept.sum()) != int(n_local[t]):
            raise RuntimeError(f"domain {t}: the loss kept {int(out.kept.sum())} points, {int(n_local[t])} counted")
        s = (out.per_point * out.kept.float()).sum()
        s_local[t] += s.detach()
        g = task_gradients([s / n_global[t].clamp(min=1.0)], params, retain_graph=False)[0]
        by_task[t] = by_task[t].add_(g) if t in by_task else g
    return by_task, s_local, n_global


def _solve_step(
    ctx: StepContext,
    batch: dict[str, Any],
    domains: Tensor,
    tasks: list[int],
    params: list[nn.Parameter],
    mgda: MGDAState,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """An MGDA solve: per-task gradients (:func:`_task_grads_by_domain`), the weights, and the
    combined gradient in ``.grad``; returns (s_global, n_global, loss_d, weights)."""
    by_task, s_local, n_global = _task_grads_by_domain(ctx, batch, domains, tasks, params)
    s_global = all_reduce_sum(s_local.clone(), ctx.dist)
    loss_d = s_global / n_global.clamp(min=1.0)
    # Nothing is applied before the optimiser step, so checking the loss here still stops in time.
    _finite_or_raise(loss_d[tasks], "loss", tasks)
    w = _solve_and_set_grads(ctx, by_task, loss_d, tasks, params, mgda)
    return s_global, n_global, loss_d, w


def _solve_and_set_grads(
    ctx: StepContext,
    by_task: dict[int, Tensor],
    loss_d: Tensor,
    tasks: list[int],
    params: list[nn.Parameter],
    mgda: MGDAState,
) -> Tensor:
    """Per-task gradients all-reduced, MGDA weights, and the combined gradient in ``.grad``.

    Tasks absent from this rank contribute zeros without a backward pass.
    """
    dist = ctx.dist
    numel = sum(p.numel() for p in params)
    grads = [
        all_reduce_sum(by_task[t] if t in by_task else torch.zeros(numel, device=dist.device), dist)
        for t in tasks
    ]
    _finite_or_raise(torch.stack([g.sum(dtype=torch.float32) for g in grads]), "gradient", tasks)
    w = mgda_weights(grads, losses=loss_d[tasks], normalization=ctx.stage.mgda_normalization)
    if dist.distributed:  # identical inputs give identical weights; broadcast anyway against float drift
        tdist.broadcast(w, src=0)
    mgda.weights[tasks] = w.double().cpu()
    _combined_grad(grads, w, params)
    return w
