"""Training checkpoints: atomic writes, ``weights_only`` loads, and the RNG state for exact resume.

A checkpoint is a plain dict of tensors and primitive containers (so ``torch.load(weights_only=True)``
reads it without running any pickled code): ``model``, ``optimizer`` and ``scheduler`` state dicts,
``progress`` (stage index, epoch, batch within the epoch, global step, best PCK), ``rng`` (torch CPU
and CUDA generator states), ``mgda_weights``, ``config`` (the training config as a JSON string) and
``format`` (this module's version). It is written to ``<name>.tmp``, flushed, then renamed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from endomix.errors import InputError
from endomix.weights import load_torch_file

CHECKPOINT_FORMAT = 1


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (tmp + fsync + rename); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save({"format": CHECKPOINT_FORMAT, **state}, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint with :func:`endomix.weights.load_torch_file` (``weights_only``); a clear error
    for missing or foreign files."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint {path} not found; pass a run folder holding last.pt or a .pt file")
    state = load_torch_file(path, "checkpoint", code_advice="pass a checkpoint written by `endomix train` or "
                            "`endomix import-weights`", map_location=map_location)
    if not isinstance(state, dict) or "model" not in state:
        raise InputError(f"{path} is not an EndoMatcher training checkpoint (no 'model' entry)")
    if int(state.get("format", 0)) > CHECKPOINT_FORMAT:
        raise InputError(
            f"{path} was written by a newer EndoMix (format {state.get('format')}); upgrade endomix"
        )
    return state


def checkpoint_config(state: dict[str, Any]) -> dict[str, Any]:
    """The training config stored in a checkpoint, as a dict."""
    raw = state.get("config")
    return json.loads(raw) if isinstance(raw, str) else {}


def rng_state() -> dict[str, Any]:
    """The torch generator states that affect training (CPU, and every CUDA device if any)."""
    out: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = list(torch.cuda.get_rng_state_all())
    return out


def set_rng_state(state: dict[str, Any] | None) -> None:
    """Restore what :func:`rng_state` saved (CUDA states only where the devices exist)."""
    if not state:
        return
    if "torch" in state:
        torch.set_rng_state(state["torch"].cpu())
    if "cuda" in state and torch.cuda.is_available():
        states = [s.cpu() for s in state["cuda"]][: torch.cuda.device_count()]
        for i, s in enumerate(states):
            torch.cuda.set_rng_state(s, i)


def load_model_from_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[Any, dict]:
    """An EndoMatcher in eval mode from a training checkpoint (best.pt, last.pt, stage-*.pt) and the
    checkpoint dict; the architecture comes from the checkpoint's ``model_config``."""
    from matcher.model import EndoMatcher, config_from_dict

    state = load_checkpoint(path, map_location="cpu")
    try:
        mcfg = config_from_dict(json.loads(state["model_config"]))
    except (KeyError, TypeError, json.JSONDecodeError):
        raise InputError(f"{path} has no model config; it is not an `endomix train` checkpoint") from None
    model = EndoMatcher(mcfg)
    load_weights(model, state["model"], path)
    return model.to(device).eval(), state


def init_from_checkpoint(model: Any, path: str | Path) -> dict[str, Any]:
    """Load a checkpoint's model weights into ``model`` to start a new run (``endomix train --init``).

    Any checkpoint with a ``model_config`` works (``endomix train``, ``endomix import-weights``); its
    architecture must equal the model's except ``img_size``, whose position embedding is resampled.
    Optimiser, schedule and progress are not taken: the run starts at step 0. Returns the checkpoint's
    ``imported_from`` / ``progress`` info for the log.
    """
    from matcher.model import config_dict, config_from_dict

    state = load_checkpoint(path, map_location="cpu")
    try:
        theirs = config_dict(config_from_dict(json.loads(state["model_config"])))
    except (KeyError, TypeError, json.JSONDecodeError):
        raise InputError(f"--init {path} has no model config; pass a checkpoint from `endomix train` "
                         "or `endomix import-weights`") from None
    ours = config_dict(model.cfg)
    diff = sorted(k for k in ours if k not in ("img_size", "name") and ours[k] != theirs[k])
    if diff:
        raise InputError(
            f"--init {path} holds a '{theirs['name']}' model but the recipe builds '{ours['name']}' "
            f"(they differ in {', '.join(diff[:4])}); set [model] preset = \"{theirs['name']}\" in the recipe"
        )
    sd = dict(state["model"])
    key = "encoder.vit.pos_embed"
    if key in sd and sd[key].shape != model.encoder.vit.pos_embed.shape:
        sd[key] = model.fit_pos_embed(sd[key])
    load_weights(model, sd, path)
    info = state.get("imported_from") or ""
    return {"path": str(path), "imported_from": info, "progress": state.get("progress", {})}


def load_weights(model: torch.nn.Module, weights: Any, path: str | Path) -> None:
    """``model.load_state_dict(weights)``, or one line saying what does not fit and which preset it looks like."""
    if not isinstance(weights, dict):
        raise InputError(f"{path}: its 'model' entry is not a state dict; it is not an `endomix train` checkpoint")
    mismatch = _mismatch(model.state_dict(), weights)
    if mismatch is None:
        model.load_state_dict(weights)
        return
    like = _closest_preset(weights)
    raise InputError(f"{path}: the weights do not fit the model ({mismatch}); they look like "
                     f"{like}; pass a checkpoint of that model, or the matching --preset/recipe")


def _mismatch(expected: dict[str, Any], got: dict[str, Any]) -> str | None:
    missing = [k for k in expected if k not in got]
    extra = [k for k in got if k not in expected]
    shapes = [k for k in expected if k in got and tuple(getattr(got[k], "shape", ())) != tuple(expected[k].shape)]
    if not (missing or extra or shapes):
        return None
    parts = [f"{len(v)} {what}, e.g. {v[0]}" for v, what in ((missing, "missing"), (extra, "unexpected"),
                                                              (shapes, "with other shapes")) if v]
    return "; ".join(parts)


def _closest_preset(weights: dict[str, Any]) -> str:
    """The preset whose parameter names and shapes agree with most of ``weights`` (built on the meta device)."""
    from matcher.model import PRESETS, EndoMatcher

    best, best_score = None, 0.0
    for name, cfg in PRESETS.items():
        with torch.device("meta"):
            sd = EndoMatcher(cfg).state_dict()
        same = sum(1 for k, v in sd.items() if k in weights and tuple(getattr(weights[k], "shape", ())) ==
                   tuple(v.shape))
        score = same / max(len(sd), len(weights))
        if score > best_score:
            best, best_score = name, score
    if best is None or best_score < 0.5:
        return "no EndoMatcher preset (another model's weights?)"
    return f"preset '{best}' ({100 * best_score:.0f}% of its tensors agree)"


def resolve_resume(path: str | Path) -> Path:
    """A run folder (its last.pt) or a checkpoint file."""
    p = Path(path)
    if p.is_dir():
        p = p / "last.pt"
    if not p.is_file():
        raise InputError(f"nothing to resume: {p} does not exist (train into the run folder first)")
    return p
