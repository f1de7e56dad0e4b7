"""Stage data: the datasets of a stage split by source sequence, the domain-balanced sampler and
the loaders.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import DataLoader

from endomix.errors import InputError
from endomix.shards import ShardDataset
from matcher.train.config import StageConfig, TrainConfig
from matcher.train.dataset import PairDataset, split_by_source
from matcher.train.distributed import DistContext
from matcher.train.samplers import DomainBalancedBatchSampler, ShardedSequentialSampler

log = logging.getLogger(__name__)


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
