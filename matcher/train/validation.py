"""Validation: PCK per domain over the validation pairs (sharded over ranks).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.utils.data import DataLoader

from matcher.metrics import PCKAccumulator, point_errors, predict_targets
from matcher.train.distributed import DistContext, all_reduce_sum
from matcher.train.step import _to_device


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
