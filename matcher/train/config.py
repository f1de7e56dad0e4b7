"""The training recipe: :class:`TrainConfig` (``[model]``, ``[data]``, ``[loss]``, ``[[stages]]``), its
loading from TOML, and the run options that are not part of the recipe (:class:`RunOptions`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from endomix.config import load_config, to_dict
from endomix.errors import InputError
from matcher.loss import LossConfig
from matcher.model import PRESETS, ModelConfig, get_config
from matcher.train.dataset import DataConfig

SELECT_METRIC = "pck@10"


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
    # Gradient accumulation: each optimiser step's batch (batch_size pairs, all ranks together) is split
    # into this many micro-batches, forward + backward one at a time; the gradient is that of the whole
    # batch (docs/training.md), only the peak memory shrinks. 1 = off.
    accumulate: int = 1

    def validate(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise InputError(f"stage '{self.name}': epochs and batch_size must be at least 1")
        if not 0 < self.lr <= 1 or not 0 <= self.weight_decay <= 10:
            raise InputError(f"stage '{self.name}': lr must be in (0, 1] and weight_decay in [0, 10], got "
                             f"{self.lr} and {self.weight_decay}")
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
        if self.grad_clip < 0:
            raise InputError(f"stage '{self.name}': grad_clip must be >= 0 (0 = off), got {self.grad_clip}")
        if isinstance(self.accumulate, bool) or not 1 <= self.accumulate <= self.batch_size:
            raise InputError(f"stage '{self.name}': accumulate (micro-batches per optimiser step) must be in "
                             f"[1, batch_size={self.batch_size}], got {self.accumulate}")
        bad = {k: v for k, v in self.domain_weights.items()
               if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0}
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
    # Activation checkpointing of the ViT blocks and the decoder (EndoMatcher.set_checkpointing): less
    # memory for about one more forward pass of those parts per step, the same gradients.
    checkpointing: bool = False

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


#: Recipe keys that trade memory for time without changing what is learnt: ``--resume`` ignores them, so
#: a run can continue with another setting (and runs saved before these keys existed still resume).
MEMORY_KEYS = ("checkpointing",)
MEMORY_STAGE_KEYS = ("accumulate",)


def resume_view(config: dict[str, Any]) -> dict[str, Any]:
    """A recipe dict (parsed :func:`config_json`) without :data:`MEMORY_KEYS`, as compared on resume."""
    out = {k: v for k, v in config.items() if k not in MEMORY_KEYS}
    if isinstance(out.get("stages"), list):
        out["stages"] = [
            {k: v for k, v in st.items() if k not in MEMORY_STAGE_KEYS} if isinstance(st, dict) else st
            for st in out["stages"]
        ]
    return out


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
