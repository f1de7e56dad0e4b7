"""Training EndoMatcher: the progressive, multi-objective schedule of the paper (Sec. III-B2, IV-A).

The recipe is a TOML file (:class:`TrainConfig`): ``[model]``, ``[data]``, ``[loss]`` and a list of
``[[stages]]``, each with its own label types or domains, epochs, batch size, learning rate and
schedule, backbone freezing and MGDA settings. ``pipelines/train_paper.toml`` is the paper's.

Pieces, top to bottom: configs; distributed and device set-up; stage data (split by source
sequence, balanced sampler, loaders); optimiser and schedule; :class:`MGDAState` and
:func:`train_step` (one optimiser step, with or without MGDA); :func:`validate` (PCK per domain);
checkpoint state; :class:`Trainer` (the stage and epoch loops, resume, logging); :func:`train`.

MGDA (see docs/training.md): every domain in a (global) batch is a task. Per-task losses are the
means of the kept per-point losses of each domain; per-task gradients are taken over every trainable
parameter (encoder and decoder: EndoMatcher has no task-specific part, and the authors did the
same); Sener-Koltun min-norm weights every ``mgda_every`` steps, reused in between. The step's
gradient is then ``sum_d w_d g_d`` built from the per-task gradients already computed, so an MGDA
step costs one forward and T backward passes and no extra one. Under DDP the per-task gradients
are all-reduced (each rank's sum over its points, divided by the global point count), which gives
exactly the gradients of the global batch; ordinary steps go through DDP with the loss scaled so
that DDP's averaging also yields the global ``sum_d w_d L_d``.

Run with ``endomix train`` or, for several processes, ``torchrun --nproc_per_node N -m endomix train``
(same options). Randomness: the sampler and the items derive from ``(seed, epoch, ...)``, the global
torch generator is re-seeded from ``(seed, global step, rank)`` before every step; so a run resumed
from ``last.pt`` continues exactly as if it had never stopped.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.distributed as tdist
from torch import Tensor, nn
from torch.utils.data import DataLoader

from endomix.config import load_config, to_dict
from endomix.errors import InputError
from endomix.progress import progress
from endomix.shards import ShardDataset
from matcher.checkpoint import (  # noqa: F401 - load_model_from_checkpoint is re-exported
    init_from_checkpoint,
    load_checkpoint,
    load_model_from_checkpoint,
    load_weights,
    resolve_resume,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from matcher.data import (
    DataConfig,
    DomainBalancedBatchSampler,
    PairDataset,
    ShardedSequentialSampler,
    _torch_seed,
    split_by_source,
)
from matcher.loss import LossConfig, rmsr_loss
from matcher.metrics import PCKAccumulator, point_errors, predict_targets
from matcher.mgda import mgda_weights, task_gradients
from matcher.model import PRESETS, ModelConfig, build_model, config_dict, count_parameters, get_config

log = logging.getLogger(__name__)

SELECT_METRIC = "pck@10"


# --------------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class ModelSection:
    """``[model]``: a preset, the input size (0 = the preset's) and optional pretrained encoder weights."""

    preset: str = "base"
    img_size: int = 0
    pretrained: str | None = None

    def validate(self) -> None:
        if self.preset not in PRESETS:
            raise InputError(
                f"config key 'model.preset' must be one of {sorted(PRESETS)}, got {self.preset!r}"
            )
        if self.img_size < 0 or self.img_size % 32:
            raise InputError(
                f"config key 'model.img_size' must be 0 or a multiple of 32, got {self.img_size}"
            )


@dataclass(frozen=True)
class StageConfig:
    """One ``[[stages]]`` entry. Empty ``label_types``/``domains`` select everything."""

    name: str
    epochs: int
    label_types: tuple[str, ...] = ()
    domains: tuple[str, ...] = ()
    batch_size: int = 16
    lr: float = 5e-6
    weight_decay: float = 0.01
    warmup_epochs: float = 0.0
    schedule: Literal["constant", "cosine"] = "constant"
    min_lr_ratio: float = 0.0  # cosine floor, as a fraction of lr
    freeze_backbone: bool = False  # the ResNet-50 of the encoder (paper: frozen on real data)
    mgda: bool = True
    mgda_every: int = 1  # solve for new weights every N steps, reuse them in between
    mgda_normalization: Literal["none", "l2", "loss", "loss+"] = "loss+"
    max_steps_per_epoch: int = 0  # 0 = a full pass over the training pairs
    val_fraction: float = 0.1  # share of source sequences held out, per domain
    val_max_pairs: int = 0  # 0 = every validation pair
    sampling: Literal["balanced", "proportional"] = "balanced"
    domain_weights: dict[str, float] = field(default_factory=dict)  # balanced sampling; missing = 1
    grad_clip: float = 0.0  # max gradient norm; 0 = off
    required: bool = True  # false: skip the stage (with a warning) if no pair matches

    def validate(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise InputError(f"stage '{self.name}': epochs and batch_size must be at least 1")
        if self.lr <= 0 or self.weight_decay < 0:
            raise InputError(f"stage '{self.name}': lr must be > 0 and weight_decay >= 0")
        if self.warmup_epochs < 0 or self.warmup_epochs > self.epochs:
            raise InputError(f"stage '{self.name}': warmup_epochs must be in [0, epochs={self.epochs}]")
        if self.mgda_every < 1 or self.max_steps_per_epoch < 0 or self.val_max_pairs < 0:
            raise InputError(
                f"stage '{self.name}': mgda_every >= 1, max_steps_per_epoch and val_max_pairs >= 0"
            )
        if not 0.0 <= self.val_fraction < 1.0:
            raise InputError(f"stage '{self.name}': val_fraction must be in [0, 1)")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise InputError(f"stage '{self.name}': min_lr_ratio must be in [0, 1]")
        bad = {k: v for k, v in self.domain_weights.items() if not isinstance(v, (int, float)) or v < 0}
        if bad:
            raise InputError(f"stage '{self.name}': domain_weights must be numbers >= 0, got {bad}")


@dataclass(frozen=True)
class TrainConfig:
    """A training recipe (``pipelines/train_*.toml``)."""

    stages: tuple[StageConfig, ...]
    model: ModelSection = field(default_factory=ModelSection)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    seed: int = 0
    log_every: int = 10  # steps between TensorBoard/log lines
    checkpoint_every: int = 0  # steps between mid-epoch last.pt saves; 0 = epoch ends only
    tensorboard: bool = True

    def validate(self) -> None:
        if not self.stages:
            raise InputError("the recipe has no [[stages]]; add at least one")
        names = [s.name for s in self.stages]
        if len(set(names)) != len(names):
            raise InputError(f"stage names must be unique, got {names}")
        if self.log_every < 1 or self.checkpoint_every < 0:
            raise InputError("log_every must be >= 1 and checkpoint_every >= 0")

    @property
    def input_size(self) -> int:
        """The side of the square model input (``data.size``, else ``model.img_size``, else the preset's)."""
        return self.data.size or self.model.img_size or PRESETS[self.model.preset].img_size


def load_train_config(path: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Read a training recipe; ``overrides`` use dotted keys (e.g. ``{"seed": 3}``)."""
    cfg = load_config(TrainConfig, path, overrides)
    if cfg.input_size % 32:
        raise InputError(
            f"the input size {cfg.input_size} must be a multiple of 32 (data.size / model.img_size)"
        )
    return cfg


def config_json(cfg: TrainConfig) -> str:
    """The recipe as a canonical JSON string (stored in checkpoints, compared on resume)."""
    return json.dumps(to_dict(cfg), sort_keys=True)


def model_config(cfg: TrainConfig) -> ModelConfig:
    """The :class:`ModelConfig` a recipe builds: the preset with the input size set."""
    return dataclasses.replace(get_config(cfg.model.preset), img_size=cfg.input_size)


@dataclass(frozen=True)
class RunOptions:
    """How to run (not what to learn): device, precision, a step cap, resume, extra validation data."""

    device: Literal["auto", "cpu", "cuda"] = "auto"
    bf16: bool = False
    max_steps: int = 0  # stop after this many optimiser steps in total; 0 = no cap
    resume: bool = False
    val_data: tuple[Path, ...] = ()  # validate on these datasets instead of a held-out split
    init: Path | None = None  # start from this checkpoint's model weights (a new run, step 0)


# --------------------------------------------------------------------------------------------------
# Device and processes


@dataclass(frozen=True)
class DistContext:
    """This process's place in the run: rank, world size and device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """``auto`` picks CUDA when present; ``cuda`` without a GPU is a user error."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        if not torch.cuda.is_available():
            raise InputError("--device cuda but no CUDA GPU is visible; use --device cpu or auto")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    if device != "cpu":
        raise InputError(f"--device must be auto, cpu or cuda, got {device!r}")
    return torch.device("cpu")


def init_distributed(device: str) -> DistContext:
    """Read torchrun's RANK/WORLD_SIZE/LOCAL_RANK; start NCCL (CUDA) or gloo (CPU) when there are several."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local)
    if world > 1 and not tdist.is_initialized():
        tdist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return DistContext(rank=rank, world_size=world, local_rank=local, device=dev)


def all_reduce_sum(t: Tensor, ctx: DistContext) -> Tensor:
    """Sum a tensor over ranks (in place; a no-op in a single process)."""
    if ctx.distributed:
        tdist.all_reduce(t, op=tdist.ReduceOp.SUM)
    return t


# --------------------------------------------------------------------------------------------------
# Stage data


@dataclass
class StageData:
    """Datasets, loaders and sampler of one stage."""

    domain_names: list[str]
    train: PairDataset
    sampler: DomainBalancedBatchSampler
    loader: DataLoader
    val: PairDataset | None
    val_loader: DataLoader | None
    steps_per_epoch: int
    split: dict[str, Any]


def _filters(stage: StageConfig) -> dict[str, list[str] | None]:
    return {"domains": list(stage.domains) or None, "label_types": list(stage.label_types) or None}


def _describe_selection(stage: StageConfig) -> str:
    parts = []
    if stage.label_types:
        parts.append(f"label types {list(stage.label_types)}")
    if stage.domains:
        parts.append(f"domains {list(stage.domains)}")
    return " and ".join(parts) or "all pairs"


def build_stage_data(
    cfg: TrainConfig,
    stage: StageConfig,
    data: Sequence[Path],
    ctx: DistContext,
    val_data: Sequence[Path] = (),
) -> StageData | None:
    """Select the stage's pairs, split off validation by source sequence, and build the loaders.

    Returns None when nothing matches a stage marked ``required = false``.
    """
    shards = ShardDataset([str(d) for d in data], **_filters(stage))
    if len(shards) == 0:
        msg = (
            f"stage '{stage.name}' selects {_describe_selection(stage)} but the datasets hold no such pair; "
            "pass a dataset with them (--data) or change the stage in the recipe"
        )
        if stage.required:
            raise InputError(msg)
        log.warning("%s; skipping the stage (required = false)", msg)
        return None
    if val_data:
        val_shards = ShardDataset([str(d) for d in val_data], **_filters(stage))
        train_idx, val_idx = np.arange(len(shards)), np.arange(len(val_shards))
        split = {"val_datasets": [str(d) for d in val_data]}
    else:
        val_shards = shards
        # The split ignores --seed, so runs with different seeds validate on the same pairs.
        train_idx, val_idx, split = split_by_source(shards, stage.val_fraction, seed=0)
    if len(train_idx) == 0:
        raise InputError(f"stage '{stage.name}': every pair went to validation; lower val_fraction")
    names = sorted(set(shards.domains) | set(val_shards.domains))
    size, k = cfg.input_size, cfg.data.corr_per_pair
    train = PairDataset(shards, size, k, cfg.data.augment, cfg.seed, train_idx, names, cfg.data)
    steps = math.ceil(len(train_idx) / stage.batch_size)
    if stage.max_steps_per_epoch:
        steps = min(steps, stage.max_steps_per_epoch)
    weights = [float(stage.domain_weights.get(d, 1.0)) for d in names]
    unknown = sorted(set(stage.domain_weights) - set(names))
    if unknown:
        log.warning("stage %s: domain_weights for absent domains %s are ignored", stage.name, unknown)
    # The sampler needs an index for every domain name, even one present only in validation.
    sampler = DomainBalancedBatchSampler(
        train.domain_index,
        stage.batch_size,
        steps,
        cfg.seed,
        weights=_pad(weights, names, train.domain_index),
        mode=stage.sampling,
        rank=ctx.rank,
        world_size=ctx.world_size,
    )
    loader = _loader(train, sampler, cfg.data.workers, ctx)
    val = val_loader = None
    if len(val_idx):
        if stage.val_max_pairs and len(val_idx) > stage.val_max_pairs:
            val_idx = val_idx[np.linspace(0, len(val_idx) - 1, stage.val_max_pairs).round().astype(np.int64)]
        # Seed 0, not the run's: the validation points are the same for every --seed.
        val = PairDataset(val_shards, size, cfg.data.val_corr_per_pair or k, None, 0, val_idx, names, cfg.data)
        per_rank = max(1, stage.batch_size // ctx.world_size)
        val_loader = _loader(
            val, ShardedSequentialSampler(len(val), per_rank, ctx.rank, ctx.world_size), cfg.data.workers, ctx
        )
    return StageData(names, train, sampler, loader, val, val_loader, steps, split)


def _pad(weights: list[float], names: list[str], domain_index: np.ndarray) -> list[float]:
    n = int(domain_index.max()) + 1
    return weights[:n] + [0.0] * max(0, n - len(weights))


def _loader(ds: PairDataset, batch_sampler: Any, workers: int, ctx: DistContext) -> DataLoader:
    return DataLoader(
        ds,
        batch_sampler=batch_sampler,
        num_workers=workers,
        pin_memory=ctx.device.type == "cuda",
        persistent_workers=False,
    )


# --------------------------------------------------------------------------------------------------
# Optimiser and schedule


def trainable_parameters(model: nn.Module) -> list[nn.Parameter]:
    """Parameters that are trained in the current stage (after freezing)."""
    return [p for p in model.parameters() if p.requires_grad]


def build_optimizer(model: nn.Module, stage: StageConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters; no weight decay on biases, norms, tokens, position embeddings."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 or name.endswith(("pos_embed", "cls_token")) else decay).append(p)
    groups = [
        {"params": decay, "weight_decay": stage.weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=stage.lr)


def lr_factor(step: int, stage: StageConfig, steps_per_epoch: int) -> float:
    """The learning-rate multiplier at optimiser step ``step`` of a stage (linear warm-up, then schedule)."""
    total = max(1, stage.epochs * steps_per_epoch)
    warm = int(round(stage.warmup_epochs * steps_per_epoch))
    if step < warm:
        return (step + 1) / warm
    if stage.schedule == "constant":
        return 1.0
    t = min(1.0, (step - warm) / max(1, total - warm))
    return stage.min_lr_ratio + (1.0 - stage.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def build_scheduler(
    optimizer: torch.optim.Optimizer, stage: StageConfig, steps_per_epoch: int
) -> torch.optim.lr_scheduler.LambdaLR:
    """A per-step LambdaLR of :func:`lr_factor` (its state dict holds only numbers)."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, stage, steps_per_epoch))


def set_backbone_frozen(model: nn.Module, frozen: bool) -> None:
    """Freeze (or unfreeze) the encoder's ResNet."""
    fn = getattr(model, "set_backbone_trainable", None)
    if fn is None:
        if frozen:
            raise InputError("freeze_backbone = true needs a model with a ResNet backbone (EndoMatcher)")
        return
    fn(not frozen)


# --------------------------------------------------------------------------------------------------
# One step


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


def _forward_loss(net: nn.Module, batch: dict[str, Any], ctx: StepContext):
    amp = torch.bfloat16 if ctx.bf16 else None
    desc_s, desc_t = net(batch["image_s"], batch["image_t"], amp_dtype=amp)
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


def train_step(ctx: StepContext, batch: dict[str, Any], mgda: MGDAState, step_in_stage: int) -> StepResult:
    """One optimiser step on one (local share of a) batch; returns global figures.

    Task weights: MGDA on the domains present in the global batch (solved every ``mgda_every``
    steps, reused otherwise; weight 1 when a single domain is present), or, without MGDA, the plain
    mean over every kept point of the batch.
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
    ctx.optimizer.zero_grad(set_to_none=True)
    out = _forward_loss(net, batch, ctx)
    s_local, n_local = _task_sums(out, domains, ctx.n_domains)
    n_global = all_reduce_sum(n_local.detach().clone(), dist)
    s_global = all_reduce_sum(s_local.detach().clone(), dist)
    loss_d = s_global / n_global.clamp(min=1.0)
    if use_mgda:
        if solve:
            w_t = _solve_and_step_grads(ctx, s_local, n_local, n_global, loss_d, tasks, params, mgda)
        else:
            w_t = mgda.weights[tasks].float()
            w_t = w_t / w_t.sum()
        weights = dict(zip(tasks, w_t.tolist(), strict=False))
    else:
        weights = {t: 1.0 for t in tasks} if len(tasks) == 1 else {}
    if not (use_mgda and solve):
        if weights:
            w_full = torch.zeros(ctx.n_domains, device=dist.device)
            for t, wv in weights.items():
                w_full[t] = wv
            local = (w_full * s_local / n_global.clamp(min=1.0)).sum()
        else:  # plain mean over every kept point of the global batch
            local = s_local.sum() / n_global.sum().clamp(min=1.0)
        # DDP averages gradients over ranks; scaling by the world size makes that the global sum.
        (local * dist.world_size).backward()
    if ctx.stage.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(params, ctx.stage.grad_clip)
    ctx.optimizer.step()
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
        mgda_solved=bool(use_mgda and solve),
        points=int(n_global.sum()),
    )


def _solve_and_step_grads(
    ctx: StepContext,
    s_local: Tensor,
    n_local: Tensor,
    n_global: Tensor,
    loss_d: Tensor,
    tasks: list[int],
    params: list[nn.Parameter],
    mgda: MGDAState,
) -> Tensor:
    """Per-task gradients (all-reduced), MGDA weights, and the combined gradient in ``.grad``.

    Each rank differentiates its own sum of the task's kept losses divided by the global count of
    kept points, so the all-reduced sum is the gradient of the global task mean. Tasks absent from
    this rank contribute zeros without a backward pass.
    """
    dist = ctx.dist
    local_tasks = [t for t in tasks if float(n_local[t]) > 0]
    losses = [s_local[t] / n_global[t].clamp(min=1.0) for t in local_tasks]
    by_task = dict(
        zip(local_tasks, task_gradients(losses, params, retain_graph=False) if losses else [], strict=False)
    )
    numel = sum(p.numel() for p in params)
    grads = [
        all_reduce_sum(by_task[t] if t in by_task else torch.zeros(numel, device=dist.device), dist)
        for t in tasks
    ]
    w = mgda_weights(grads, losses=loss_d[tasks], normalization=ctx.stage.mgda_normalization)
    if dist.distributed:  # identical inputs give identical weights; broadcast anyway against float drift
        tdist.broadcast(w, src=0)
    mgda.weights[tasks] = w.double().cpu()
    _combined_grad(grads, w, params)
    return w


# --------------------------------------------------------------------------------------------------
# Validation


@torch.no_grad()
def validate(
    model: nn.Module, loader: DataLoader, domain_names: Sequence[str], dist: DistContext, bf16: bool = False
) -> dict[str, dict[str, float]]:
    """PCK@5/10/20 per domain (in percent, at the model input resolution) and their macro mean.

    Each rank evaluates its share of the validation pairs; the counts are summed over ranks.
    """
    was_training = model.training
    model.eval()
    acc = PCKAccumulator(domain_names)
    amp = torch.bfloat16 if bf16 else None
    for batch in loader:
        b = _to_device(batch, dist.device)
        desc_s, desc_t = model(b["image_s"], b["image_t"], amp_dtype=amp, scales=(1,))
        pred = predict_targets(desc_s[1], desc_t[1], b["pts_s"], b["mask_t"])
        acc.add(point_errors(pred, b["pts_t"]), b["valid"], b["domain"])
    if dist.distributed:
        table = acc.table.to(dist.device)
        all_reduce_sum(table, dist)
        acc.table = table.cpu()
    model.train(was_training)
    return acc.summary()


# --------------------------------------------------------------------------------------------------
# Checkpoint state


@dataclass
class Progress:
    """Where a run is: stage, epoch, batch within the epoch, total optimiser steps, best score."""

    stage: int = 0
    epoch: int = 0
    batch: int = 0
    global_step: int = 0
    best: float = -1.0

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def training_state(
    model: nn.Module,
    optimizer: torch.optim.Optimizer | None,
    scheduler: Any,
    progress_: Progress,
    cfg: TrainConfig,
    stage: StageConfig | None,
    domain_names: Sequence[str],
    mgda: MGDAState | None,
    metrics: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Everything a checkpoint holds (tensors and primitive containers only)."""
    return {
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else {},
        "scheduler": scheduler.state_dict() if scheduler is not None else {},
        "progress": progress_.as_dict(),
        "stage_name": stage.name if stage is not None else "",
        "domains": list(domain_names),
        "mgda_weights": (mgda.weights.clone() if mgda is not None else torch.zeros(0, dtype=torch.float64)),
        "rng": rng_state(),
        "config": config_json(cfg),
        "model_config": json.dumps(config_dict(model_config(cfg))),
        "metrics": json.dumps(metrics or {}),
    }


# --------------------------------------------------------------------------------------------------
# The run


@dataclass
class TrainResult:
    """What :func:`train` returns (on every rank; only rank 0 writes files)."""

    out: Path
    parameters: int
    trainable: dict[str, int]
    epochs: list[dict[str, Any]]
    global_step: int
    best: float  # best mean validation PCK@10 of the last stage that validated (-1: none)
    best_by_stage: dict[str, float]
    checkpoints: dict[str, str]
    stopped_early: bool
    validation: dict[str, dict[str, Any]] = field(default_factory=dict)  # per stage: how it was split


class Trainer:
    """Runs a recipe's stages and epochs on ``data`` into ``out`` (see :func:`train`)."""

    def __init__(
        self,
        cfg: TrainConfig,
        data: Sequence[Path],
        out: Path,
        options: RunOptions,
        model: nn.Module | None = None,
    ):
        self.cfg, self.data, self.out, self.opts = cfg, [Path(d) for d in data], Path(out), options
        self.dist = init_distributed(options.device)
        if not self.dist.main:
            logging.getLogger("endomix").setLevel(logging.WARNING)
            logging.getLogger("matcher").setLevel(logging.WARNING)
        if options.bf16 and self.dist.device.type == "cpu":
            log.info("bf16 autocast on CPU: supported, but often slower than float32 there")
        torch.manual_seed(cfg.seed)  # identical initial weights on every rank (DDP also broadcasts them)
        self.model = model if model is not None else build_model(model_config(cfg), cfg.model.pretrained)
        if options.init is not None:
            if options.resume:
                raise InputError("--init starts a new run from a checkpoint's weights and --resume continues "
                                 "one; pass only one of them")
            init_from_checkpoint(self.model, options.init)
            log.info("initialised the model from %s", options.init)
        self.model.to(self.dist.device)
        self.progress = Progress()
        self.resume_state: dict[str, Any] | None = None
        self.rows: list[dict[str, Any]] = []
        self.writer = None
        self.stopped = False
        self.best_by_stage: dict[str, float] = {}
        self.validation: dict[str, dict[str, Any]] = {}
        self._check_out()

    # ---- set-up ----
    def _check_out(self) -> None:
        last = self.out / "last.pt"
        if self.opts.resume:
            state = load_checkpoint(resolve_resume(self.out))
            if state.get("config") != config_json(self.cfg):
                old, new = json.loads(state.get("config") or "{}"), json.loads(config_json(self.cfg))
                diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
                raise InputError(
                    f"--resume: the recipe differs from the one {self.out} was trained with "
                    f"(keys {diff}); resume with the same recipe and --seed, or start a new --out"
                )
            load_weights(self.model, state["model"], resolve_resume(self.out))
            self.progress = Progress(**state["progress"])
            self.resume_state = state
            log.info(
                "resuming %s at stage %d, epoch %d, batch %d (step %d)",
                self.out,
                self.progress.stage,
                self.progress.epoch,
                self.progress.batch,
                self.progress.global_step,
            )
        elif last.exists():
            raise InputError(
                f"{self.out} already holds a run (last.pt); pass --resume to continue it or choose "
                "a new --out"
            )
        if self.dist.main:
            self.out.mkdir(parents=True, exist_ok=True)

    def _writer(self):
        if self.writer is None and self.dist.main and self.cfg.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.out / "tb"))
        return self.writer

    def _scalar(self, tag: str, value: float, step: int) -> None:
        w = self._writer()
        if w is not None and value == value:  # skip NaN
            w.add_scalar(tag, value, step)

    # ---- checkpoints ----
    def _save(
        self, name: str, sc: _StageRun, metrics: dict[str, Any] | None = None, mid_stage: bool = True
    ) -> None:
        """Write a checkpoint on rank 0. ``mid_stage`` False (a stage's end): no optimiser, schedule or
        MGDA state, as the next stage starts them afresh."""
        if self.dist.main:
            state = training_state(
                self.model,
                sc.optimizer if mid_stage else None,
                sc.scheduler if mid_stage else None,
                self.progress,
                self.cfg,
                sc.stage,
                sc.data.domain_names,
                sc.mgda if mid_stage else None,
                metrics,
            )
            save_checkpoint(self.out / name, state)
        if self.dist.distributed:
            tdist.barrier()

    # ---- loops ----
    def run(self) -> TrainResult:
        """Every remaining stage, then the result."""
        t0 = time.time()
        try:
            for si in range(self.progress.stage, len(self.cfg.stages)):
                if self.stopped:
                    break
                self.run_stage(si)
        finally:
            if self.writer is not None:
                self.writer.close()
        if self.dist.distributed:
            check_ranks_agree(self.model, self.dist)
        log.info("training finished in %.1f s (%d steps)", time.time() - t0, self.progress.global_step)
        ck = {k: str(self.out / f"{k}.pt") for k in ("last", "best") if (self.out / f"{k}.pt").exists()}
        return TrainResult(
            out=self.out,
            parameters=count_parameters(self.model),
            trainable={s.name: _trainable_count(self.model, s) for s in self.cfg.stages},
            epochs=self.rows,
            global_step=self.progress.global_step,
            best=next(reversed(self.best_by_stage.values()), -1.0),
            best_by_stage=dict(self.best_by_stage),
            checkpoints=ck,
            stopped_early=self.stopped,
            validation=dict(self.validation),
        )

    def run_stage(self, si: int) -> None:
        """Set up stage ``si`` (data, freezing, optimiser, DDP) and run its epochs."""
        stage = self.cfg.stages[si]
        if self.progress.stage != si:
            self.progress = Progress(stage=si, global_step=self.progress.global_step)
        data = build_stage_data(self.cfg, stage, self.data, self.dist, self.opts.val_data)
        if data is None:
            self.progress = Progress(stage=si + 1, global_step=self.progress.global_step)
            return
        self.validation[stage.name] = {**data.split, "val_pairs": len(data.val) if data.val is not None else 0}
        set_backbone_frozen(self.model, stage.freeze_backbone)
        sc = _StageRun(stage, data, self.model, self.dist, self.cfg.loss, self.opts.bf16)
        rs = self.resume_state
        if rs is not None and rs["progress"]["stage"] == si and rs.get("optimizer"):
            if rs.get("optimizer"):
                sc.optimizer.load_state_dict(rs["optimizer"])
            if rs.get("scheduler"):
                sc.scheduler.load_state_dict(rs["scheduler"])
            if len(rs.get("mgda_weights", [])) == len(data.domain_names):
                sc.mgda.weights = rs["mgda_weights"].clone().double()
            set_rng_state(rs.get("rng"))
        self.resume_state = None
        log.info(
            "stage %d/%d '%s': %d training pairs (%s), %d validation pairs, %d steps/epoch x %d epochs, "
            "%s trainable parameters",
            si + 1,
            len(self.cfg.stages),
            stage.name,
            len(data.train),
            ", ".join(data.domain_names),
            0 if data.val is None else len(data.val),
            data.steps_per_epoch,
            stage.epochs,
            f"{_trainable_count(self.model, stage):,}",
        )
        for epoch in range(self.progress.epoch, stage.epochs):
            self.progress.epoch = epoch
            self.run_epoch(sc)
            if self.stopped:
                return
        # The next stage validates on other domains: its best (and best.pt) starts afresh.
        self.progress = Progress(stage=si + 1, global_step=self.progress.global_step, best=-1.0)
        self._save("last.pt", sc, mid_stage=False)
        self._save(f"stage-{stage.name}.pt", sc, mid_stage=False)

    def run_epoch(self, sc: _StageRun) -> None:
        """One epoch (or its remainder after a resume), then validation and checkpoints."""
        stage, data, p = sc.stage, sc.data, self.progress
        if self.opts.max_steps and p.global_step >= self.opts.max_steps:
            self.stopped = True
            return
        data.train.set_epoch(p.epoch)
        data.sampler.set_epoch(p.epoch, start_batch=p.batch)
        t0 = time.time()
        losses: list[float] = []
        bar = progress(
            data.loader,
            desc=f"{stage.name} {p.epoch + 1}/{stage.epochs}",
            total=len(data.sampler),
            unit="step",
        )
        for batch in bar:
            step_in_stage = p.epoch * data.steps_per_epoch + p.batch
            torch.manual_seed(_torch_seed(self.cfg.seed, p.global_step, self.dist.rank))
            res = train_step(sc.ctx, batch, sc.mgda, step_in_stage)
            p.batch += 1
            p.global_step += 1
            losses.append(res.loss)
            self._log_step(res, data.domain_names, p.global_step)
            if hasattr(bar, "set_postfix"):
                bar.set_postfix(loss=f"{res.loss:.3f}", lr=f"{res.lr:.2e}")
            if getattr(bar, "disable", True) and p.global_step % self.cfg.log_every == 0:
                # No progress bar (no TTY: nohup, SLURM): a line every log_every steps instead.
                log.info("%s epoch %d/%d step %d/%d (global %d): loss %.4f, lr %.2e, %.2f s/step", stage.name,
                         p.epoch + 1, stage.epochs, p.batch, len(data.sampler), p.global_step, res.loss, res.lr,
                         (time.time() - t0) / max(1, len(losses)))
            if self.opts.max_steps and p.global_step >= self.opts.max_steps:
                break
            if self.cfg.checkpoint_every and p.global_step % self.cfg.checkpoint_every == 0:
                self._save("last.pt", sc)
        if hasattr(bar, "close"):
            bar.close()
        finished = p.batch >= data.steps_per_epoch
        if not finished:
            # Stopped by --max-steps: keep the exact position so --resume goes on from here.
            self.stopped = True
            self._save("last.pt", sc)
            log.info("stopped after %d steps (--max-steps); resume with --resume", p.global_step)
            self.rows.append(self._row(sc, p.epoch + 1, losses, None, time.time() - t0))
            return
        metrics = (
            validate(sc.model, data.val_loader, data.domain_names, self.dist, self.opts.bf16)
            if data.val_loader is not None
            else None
        )
        p.epoch += 1
        p.batch = 0
        improved = False
        if metrics and "mean" in metrics:
            score = metrics["mean"][SELECT_METRIC]
            for dom, row in metrics.items():
                for k, v in row.items():
                    if k.startswith("pck"):
                        self._scalar(f"val/{k}/{dom}", v, p.global_step)
            if score > p.best:
                p.best, improved = score, True
            self.best_by_stage[stage.name] = p.best
        self._save("last.pt", sc, metrics)
        if improved or not metrics:
            # Without validation pairs, best.pt is simply the latest weights (so it always exists).
            self._save("best.pt", sc, metrics)
        self.rows.append(self._row(sc, p.epoch, losses, metrics, time.time() - t0))
        if self.opts.max_steps and p.global_step >= self.opts.max_steps and not self._is_last_epoch(sc):
            self.stopped = True

    def _is_last_epoch(self, sc: _StageRun) -> bool:
        return (
            self.progress.epoch >= sc.stage.epochs
            and self.cfg.stages.index(sc.stage) == len(self.cfg.stages) - 1
        )

    def _log_step(self, res: StepResult, names: list[str], step: int) -> None:
        if step % self.cfg.log_every and step != 1:
            return
        self._scalar("train/loss", res.loss, step)
        self._scalar("train/lr", res.lr, step)
        for t, v in res.task_losses.items():
            self._scalar(f"train/loss/{names[t]}", v, step)
        for t, v in res.weights.items():
            self._scalar(f"mgda/{names[t]}", v, step)
        log.debug(
            "step %d loss %.4f lr %.3g weights %s",
            step,
            res.loss,
            res.lr,
            {names[t]: round(v, 3) for t, v in res.weights.items()},
        )

    def _row(
        self, sc: _StageRun, epoch: int, losses: list[float], metrics: dict[str, Any] | None, seconds: float
    ) -> dict[str, Any]:
        """One line of the epoch table; ``epoch`` counts from 1."""
        row: dict[str, Any] = {
            "stage": sc.stage.name,
            "epoch": epoch,
            "steps": len(losses),
            "loss": float(np.mean(losses)) if losses else float("nan"),
            "lr": float(sc.optimizer.param_groups[0]["lr"]),
        }
        mean = (metrics or {}).get("mean", {})
        for k in ("pck@5", "pck@10", "pck@20"):
            row[k] = mean.get(k, float("nan"))
        row["seconds"] = round(seconds, 1)
        return row


class _StageRun:
    """The per-stage objects: optimiser, schedule, DDP wrapper, MGDA state, step context."""

    def __init__(
        self,
        stage: StageConfig,
        data: StageData,
        model: nn.Module,
        dist: DistContext,
        loss_cfg: LossConfig | None = None,
        bf16: bool = False,
    ):
        self.stage, self.data, self.model = stage, data, model
        self.optimizer = build_optimizer(model, stage)
        self.scheduler = build_scheduler(self.optimizer, stage, data.steps_per_epoch)
        self.mgda = MGDAState.fresh(len(data.domain_names))
        ddp = None
        if dist.distributed:
            from torch.nn.parallel import DistributedDataParallel

            ddp = DistributedDataParallel(
                model, device_ids=[dist.local_rank] if dist.device.type == "cuda" else None
            )
        self.ctx = StepContext(
            model=model,
            ddp=ddp,
            optimizer=self.optimizer,
            scheduler=self.scheduler,
            stage=stage,
            loss_cfg=loss_cfg or LossConfig(),
            n_domains=len(data.domain_names),
            dist=dist,
            bf16=bf16,
        )


def parameter_fingerprint(model: nn.Module) -> Tensor:
    """(3,) float64 summary of every parameter (sum, sum of squares, position-weighted sum): equal
    parameters give bitwise-equal fingerprints."""
    acc = torch.zeros(3, dtype=torch.float64)
    for i, p in enumerate(model.parameters()):
        v = p.detach().double().cpu().flatten()
        acc += torch.stack([v.sum(), (v * v).sum(), (v * ((i % 7) + 1)).sum() / (1 + i)])
    return acc


def check_ranks_agree(model: nn.Module, dist: DistContext) -> None:
    """Raise if the ranks of a distributed run ended with different parameters (a broken sync)."""
    fp = parameter_fingerprint(model).to(dist.device)
    allfp = [torch.zeros_like(fp) for _ in range(dist.world_size)]
    tdist.all_gather(allfp, fp)
    if any(not torch.equal(allfp[0], f) for f in allfp[1:]):
        raise RuntimeError("the ranks ended with different parameters: gradient synchronisation failed")
    log.info("parameters identical on all %d ranks (fingerprint %.12g)", dist.world_size, float(allfp[0][0]))


def _trainable_count(model: nn.Module, stage: StageConfig) -> int:
    backbone = getattr(getattr(model, "encoder", None), "backbone", None)
    frozen = (
        sum(p.numel() for p in backbone.parameters())
        if (stage.freeze_backbone and backbone is not None)
        else 0
    )
    return count_parameters(model) - frozen


def train(
    cfg: TrainConfig,
    data: Sequence[str | Path],
    out: str | Path,
    options: RunOptions | None = None,
    model: nn.Module | None = None,
) -> TrainResult:
    """Train a model with recipe ``cfg`` on the datasets ``data``, writing checkpoints into ``out``.

    ``out`` gets ``last.pt`` (every epoch, and where --max-steps stopped), ``best.pt`` (best mean
    validation PCK@10 of the current stage), ``stage-<name>.pt`` (each stage's final weights) and
    ``tb/`` (TensorBoard). With ``options.resume`` it continues the run in ``out`` exactly.
    """
    if not data:
        raise InputError("no training data: pass one or more datasets with --data")
    trainer = Trainer(cfg, [Path(d) for d in data], Path(out), options or RunOptions(), model)
    return trainer.run()
