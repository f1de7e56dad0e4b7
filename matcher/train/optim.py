"""Optimiser and schedule: AdamW over the trainable parameters, warm-up and cosine decay, backbone
freezing.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from endomix.errors import InputError
from matcher.train.config import StageConfig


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
