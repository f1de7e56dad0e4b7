"""Held-out scoring shared by the learning tests: a model's and the identity matcher's PCK.

A plain helper module (tests/ is on sys.path under pytest's rootdir-based imports). Precision here
is scored directly from exact labels: the share of labelled source points whose predicted match
(the heatmap argmax at full resolution) lies within t px of the label, at the model's input size.
The identity matcher predicts that nothing moved (x_t = x_s).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from matcher.metrics import pck, point_errors, predict_targets


@torch.no_grad()
def model_and_identity_pck(model, loader, thresholds: Sequence[float]) -> tuple[dict[str, float], dict[str, float]]:
    """(model, identity) PCK in percent at ``thresholds`` over every valid point of ``loader``."""
    was_training = model.training
    model.eval()
    err_m, err_i, valid = [], [], []
    for b in loader:
        desc_s, desc_t = model(b["image_s"], b["image_t"], scales=(1,))
        pred = predict_targets(desc_s[1], desc_t[1], b["pts_s"], b["mask_t"])
        err_m.append(point_errors(pred, b["pts_t"]))
        err_i.append(point_errors(b["pts_s"], b["pts_t"]))
        valid.append(b["valid"])
    model.train(was_training)
    v = torch.cat(valid)
    return tuple({k: 100 * x for k, x in pck(torch.cat(e), v, thresholds).items()} for e in (err_m, err_i))


def fmt(d: dict[str, float]) -> str:
    """'a / b / c' of a PCK dict's values, one decimal."""
    return " / ".join(f"{x:.1f}" for x in d.values())
