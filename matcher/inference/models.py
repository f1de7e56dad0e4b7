"""Loading EndoMatcher for inference: checkpoint or preset, model input size (device choice:
:func:`endomix.features.device.resolve_device`, re-exported here)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from endomix.errors import InputError
from endomix.features.device import resolve_device
from matcher.inference.config import MatchConfig

__all__ = ["load_model", "model_input_size", "resolve_device"]

log = logging.getLogger(__name__)


def load_model(checkpoint: str | Path | None = None, preset: str | None = None, random_weights: bool = False,
               device: str = "auto", seed: int = 0) -> tuple[torch.nn.Module, dict[str, Any]]:
    """An EndoMatcher in eval mode, and a dict describing where its weights came from.

    ``checkpoint``: a file from `endomix train` (``matcher.checkpoint``). Without one,
    ``random_weights=True`` builds ``preset`` with seeded random weights: plumbing and speed tests
    only, logged as a warning, never for figures.
    """
    dev = resolve_device(device)
    if checkpoint is not None:
        model, info = _load_checkpoint(Path(checkpoint))
    elif random_weights:
        from matcher.model import build_model

        name = preset or "tiny"
        # Module init draws from torch's default generator: fork it so no global state leaks out.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = build_model(name)
        log.warning("EndoMatcher '%s' with RANDOM weights (seed %d): for plumbing and speed only; its "
                    "matches mean nothing", name, seed)
        info = {"source": "random", "preset": name, "seed": seed}
    else:
        raise InputError("EndoMatcher needs --checkpoint PATH (from `endomix train`); for plumbing only, "
                         "--preset tiny --random-weights")
    model = model.to(dev).eval()
    info["device"] = dev
    return model, info


def _load_checkpoint(path: Path) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The training contributor's loader: model state + ``model_config`` JSON, ``weights_only``."""
    from matcher.train import load_model_from_checkpoint

    model, state = load_model_from_checkpoint(path)
    info = {"source": "checkpoint", "path": str(path), "preset": getattr(model.cfg, "name", "?"),
            "img_size": int(getattr(model.cfg, "img_size", 0))}
    prog = state.get("progress") if isinstance(state, dict) else None
    if isinstance(prog, dict) and "global_step" in prog:
        info["global_step"] = int(prog["global_step"])
    return model, info


def model_input_size(model: torch.nn.Module, cfg: MatchConfig) -> int:
    """The square input size: ``cfg.input_size``, else the model config's ``img_size``, else 384."""
    if cfg.input_size is not None:
        return int(cfg.input_size)
    mcfg = getattr(model, "cfg", None)
    return int(getattr(mcfg, "img_size", 384) or 384)


def _sync_fn(model: torch.nn.Module):
    dev = next(model.parameters()).device
    if dev.type == "cuda":
        return lambda: torch.cuda.synchronize(dev)
    return lambda: None
