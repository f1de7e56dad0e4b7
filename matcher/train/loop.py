"""The run: checkpoint state, :class:`Trainer` (the stage and epoch loops, resume, logging), :func:`train`."""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as tdist
from torch import nn

from endomix.errors import InputError
from endomix.progress import progress
from matcher.checkpoint import (
    init_from_checkpoint,
    load_checkpoint,
    load_weights,
    resolve_resume,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from matcher.loss import LossConfig
from matcher.model import build_model, config_dict, count_parameters
from matcher.train.config import (
    SELECT_METRIC,
    RunOptions,
    StageConfig,
    TrainConfig,
    config_json,
    model_config,
    resume_view,
)
from matcher.train.data import StageData, build_stage_data
from matcher.train.distributed import DistContext, check_ranks_agree, init_distributed, shutdown_distributed
from matcher.train.history import HISTORY_NAME, append_history
from matcher.train.optim import build_optimizer, build_scheduler, set_backbone_frozen
from matcher.train.samplers import torch_seed
from matcher.train.step import MGDAState, NonFiniteError, StepContext, StepResult, train_step
from matcher.train.validation import validate

log = logging.getLogger(__name__)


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
        _set_checkpointing(self.model, cfg.checkpointing)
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
        if not options.resume and self.dist.main:
            (self.out / HISTORY_NAME).unlink(missing_ok=True)  # a new run's curve starts empty

    # ---- set-up ----
    def _check_out(self) -> None:
        last = self.out / "last.pt"
        if self.opts.resume:
            state = load_checkpoint(resolve_resume(self.out))
            old = resume_view(json.loads(state.get("config") or "{}"))
            new = resume_view(json.loads(config_json(self.cfg)))
            if old != new:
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
            shutdown_distributed(self.dist)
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
            # the domains of the training pairs only: domain_names also indexes the validation domains
            ", ".join(data.domain_names[i] for i in sorted(set(data.train.domain_index.tolist()))),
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
            torch.manual_seed(torch_seed(self.cfg.seed, p.global_step, self.dist.rank))
            try:
                res = train_step(sc.ctx, batch, sc.mgda, step_in_stage)
            except NonFiniteError as exc:
                raise _non_finite_stop(exc, p.global_step + 1, stage.name, data.domain_names, self.out) from None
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
        self._append_history(sc, metrics)
        if improved or not metrics:
            # Without validation pairs, best.pt is simply the latest weights (so it always exists).
            self._save("best.pt", sc, metrics)
        self.rows.append(self._row(sc, p.epoch, losses, metrics, time.time() - t0))
        if self.opts.max_steps and p.global_step >= self.opts.max_steps and not self._is_last_epoch(sc):
            self.stopped = True

    def _append_history(self, sc: _StageRun, metrics: dict[str, Any] | None) -> None:
        if self.dist.main:
            p = self.progress
            append_history(self.out / HISTORY_NAME, sc.stage.name, p.epoch, p.global_step, metrics)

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


def _non_finite_stop(exc: NonFiniteError, step: int, stage: str, names: list[str], out: Path) -> InputError:
    """The one line for a loss, gradient or weights that went NaN/inf at ``step``; nothing was saved."""
    what = exc.component
    if exc.domain is not None:
        name = names[exc.domain] if exc.domain < len(names) else str(exc.domain)
        what = f"{exc.component} of domain '{name}'"
    kept = (f"{out / 'last.pt'} keeps the last good weights" if (out / "last.pt").exists()
            else "no checkpoint was written")
    verb = "became" if exc.component == "weights" else "is"
    return InputError(f"training stopped at step {step} (stage '{stage}'): the {what} {verb} {exc.value} (not "
                      f"finite); {kept}; lower the stage's lr or set grad_clip, and check the data")


def _set_checkpointing(model: nn.Module, enabled: bool) -> None:
    """Switch the model's activation checkpointing to the recipe's ``checkpointing``."""
    fn = getattr(model, "set_checkpointing", None)
    if fn is None:
        if enabled:
            raise InputError(f"checkpointing = true needs a model with set_checkpointing (EndoMatcher), got "
                             f"{type(model).__name__}; set checkpointing = false")
        return
    fn(enabled)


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
