"""Import the authors' released EndoMatcher checkpoint as an EndoMix checkpoint of the 'authors' preset.

Their file (README of github.com/Beryl2000/EndoMatcher: "Pretrained EndoMatcher Model", OneDrive or
Baidu Netdisk; their config.yaml names it ``checkpoint_model_epoch_10_<pck1>_<pck2>_<pck3>.pt``) is
what their ``utils.save_model`` writes: ``{'model': DataParallel state dict ('module.' prefix),
'optimizer', 'epoch', 'step', 'validation'}``. A raw state dict, ``{'state_dict': ...}`` and keys without
'module.' are read too. It is loaded with ``torch.load(weights_only=True)``; the only globals allowed
besides torch's are numpy's scalar and dtype constructors (their 'validation' is a numpy float64).
Anything else that needs unpickling code is refused with one line.

Every key is renamed by :data:`RULES` (prefixes) and :data:`FUSION_RULES` (inside fusion blocks), the
six copies their ``dual_interaction_blocks.k.block`` hold of ViT blocks 7-12 (the same modules,
saved twice) are checked equal and dropped, and the result is checked key by key and shape by shape
against ``EndoMatcher(PRESETS['authors'])`` before anything is written. See docs/model.md.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from endomix.errors import InputError
from matcher.checkpoint import save_checkpoint
from matcher.model import PRESETS, EndoMatcher, ModelConfig, config_dict

log = logging.getLogger(__name__)

#: Where users get the file (the authors' README, "Download Pretrained Model").
SOURCE = "https://github.com/Beryl2000/EndoMatcher (README: Pretrained EndoMatcher Model)"

#: (their prefix, our prefix), first match wins; dual-block keys are handled before these.
RULES: tuple[tuple[str, str], ...] = (
    ("pretrained.model.", "encoder.vit."),
    ("pretrained.act_postprocess3.0.project.", "decoder.reassemble16.readout."),
    ("pretrained.act_postprocess3.3.", "decoder.reassemble16.conv."),
    ("pretrained.act_postprocess4.0.project.", "decoder.reassemble32.readout."),
    ("pretrained.act_postprocess4.3.", "decoder.reassemble32.conv."),
    ("pretrained.act_postprocess4.4.", "decoder.reassemble32.down."),
    ("scratch.layer1_rn.", "decoder.rn4."),
    ("scratch.layer2_rn.", "decoder.rn8."),
    ("scratch.layer3_rn.", "decoder.reassemble16.out."),
    ("scratch.layer4_rn.", "decoder.reassemble32.out."),
    ("scratch.refinenet4.", "decoder.fuse32."),
    ("scratch.refinenet3.", "decoder.fuse16."),
    ("scratch.refinenet2.", "decoder.fuse8."),
    ("scratch.refinenet1.", "decoder.fuse4."),
    ("scratch.output_conv.", "decoder.head."),
)
#: Inside a fusion block: DPT's unit names -> ours (``out_conv`` is the same).
FUSION_RULES: tuple[tuple[str, str], ...] = (("resConfUnit1.", "rcu_skip."), ("resConfUnit2.", "rcu."))
_DUAL = re.compile(r"^pretrained\.model\.dual_interaction_blocks\.(\d+)\.(block|cross_attn)\.(.+)$")


@dataclass(frozen=True)
class ImportResult:
    """What :func:`import_authors_checkpoint` wrote."""

    out: Path
    tensors: int  # entries of the written state dict
    parameters: int  # distinct parameters (= the authors' model.parameters())
    duplicates_dropped: int  # their second copies of ViT blocks 7-12
    meta: dict[str, Any]  # epoch / step / validation of their file, where present


def _numpy_safe_globals() -> list:
    """numpy's scalar and dtype constructors: they build numbers, nothing else. numpy 1.x files name
    the scalar ``numpy.core.multiarray.scalar``; numpy 2 ``numpy._core...``; dtypes pickle by class."""
    import numpy as np

    core = getattr(np, "_core", None) or np.core
    scalar = core.multiarray.scalar
    dtype_classes = {type(np.dtype(c)) for c in ("f8", "f4", "f2", "i8", "i4", "i2", "i1", "u1", "b1")}
    return [
        (scalar, "numpy.core.multiarray.scalar"),
        (scalar, "numpy._core.multiarray.scalar"),
        np.dtype,
        *sorted(dtype_classes, key=lambda c: c.__name__),
    ]


def read_authors_file(path: str | Path) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Their checkpoint as (state dict without 'module.', meta), read with ``weights_only=True``."""
    from endomix.weights import kind_of, load_torch_file

    p = Path(path)
    if not p.is_file():
        raise InputError(
            f"{p} not found; download the authors' checkpoint ({SOURCE}) and pass its path"
        )
    obj = load_torch_file(
        p, "checkpoint", _numpy_safe_globals(),
        code_advice="on a machine you trust, re-save its tensors only: torch.save({'model': torch.load(PATH, "
                    "weights_only=False)['model']}, 'clean.pth'), then import clean.pth")
    meta: dict[str, Any] = {}
    held = kind_of(obj)
    if isinstance(obj, dict):
        for key in ("epoch", "step", "validation"):
            v = obj.get(key)  # numpy float64 is a float subclass
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                meta[key] = int(v) if isinstance(v, int) else float(v)
        for key in ("model", "state_dict"):
            if isinstance(obj.get(key), dict):
                held = f"{kind_of(obj[key])} in its {key!r} entry"
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, Tensor) for v in obj.values()):
        if isinstance(obj, dict) and obj:
            held += " that are not all tensors"
        raise InputError(f"{p} holds {held}, not a state dict (expected {{'model': state_dict}} or a state dict "
                         f"of tensors); pass the authors' checkpoint ({SOURCE})")
    sd = dict(obj)
    if all(k.startswith("module.") for k in sd):  # their DataParallel wrapper
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return sd, meta


def looks_like(keys: list[str]) -> str:
    """What a state dict's keys look like, for error messages."""
    ks = set(keys)
    if any(k.startswith(("encoder.", "decoder.")) for k in ks):
        return "an EndoMix checkpoint or state dict (pass it to --checkpoint as it is)"
    if any("dual_interaction_blocks." in k for k in ks):
        return "the authors' EndoMatcher"
    if any(k.startswith("scratch.refinenet") for k in ks):
        return "a DPT model without dual interaction blocks (not EndoMatcher)"
    if any(k.startswith("patch_embed.backbone.") for k in ks):
        return "timm vit_base_r50_s16_384 encoder weights (use them as [model] pretrained in a recipe)"
    return "an unknown model"


def expected_state(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Key -> shape of our model's state dict, built on the meta device (no memory, no init)."""
    with torch.device("meta"):
        model = EndoMatcher(cfg)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def _rename(key: str, first_dual: int) -> tuple[str | None, str | None]:
    """(our key, their twin key): the twin is set for a dual block's copy of a ViT block."""
    m = _DUAL.match(key)
    if m:
        k, part, rest = int(m.group(1)), m.group(2), m.group(3)
        if part == "block":
            return None, f"pretrained.model.blocks.{first_dual + k}.{rest}"
        return f"encoder.cross.{k}.{rest}", None
    for theirs, ours in RULES:
        if key.startswith(theirs):
            new = ours + key[len(theirs):]
            if theirs.startswith("scratch.refinenet") or theirs == "scratch.output_conv.":
                for a, b in FUSION_RULES:
                    new = new.replace(ours + a, ours + b, 1)
            return new, None
    return None, None


def their_key(ours: str) -> str:
    """The authors' name for one of our keys (for messages): :func:`_rename` backwards."""
    m = re.match(r"^encoder\.cross\.(\d+)\.(.+)$", ours)
    if m:
        return f"pretrained.model.dual_interaction_blocks.{m.group(1)}.cross_attn.{m.group(2)}"
    for theirs, prefix in RULES:
        if ours.startswith(prefix):
            rest = ours[len(prefix):]
            for a, b in FUSION_RULES:
                if prefix.startswith(("decoder.fuse", "decoder.head")) and rest.startswith(b):
                    rest = a + rest[len(b):]
            return theirs + rest
    return ours


def _same_tensor(a: Tensor, b: Tensor) -> bool:
    """Equal values; a saved shared storage (their case) is recognised without comparing."""
    if a.shape != b.shape:
        return False
    if a is b or (a.device == b.device and a.data_ptr() == b.data_ptr() and a.stride() == b.stride()):
        return True
    return torch.equal(a, b)


def convert_state_dict(
    sd: dict[str, Tensor], cfg: ModelConfig | None = None, name: str = "the file"
) -> tuple[dict[str, Tensor], int]:
    """Their state dict (no 'module.') -> ours for ``cfg`` (default: the 'authors' preset), checked.

    Returns (state dict, number of duplicate tensors dropped). Raises InputError with one line naming
    the first missing, unexpected or mis-shaped keys, and what the file looks like.
    """
    cfg = cfg or PRESETS["authors"]
    first_dual = cfg.depth - cfg.n_dual
    want = expected_state(cfg)
    out: dict[str, Tensor] = {}
    unexpected: list[str] = []
    twins: list[tuple[str, str]] = []
    for key in sd:
        ours, twin = _rename(key, first_dual)
        if twin is not None:
            twins.append((key, twin))
        elif ours is None or ours not in want:
            unexpected.append(key)
        else:
            out[ours] = sd[key]
    differing = []
    for key, twin in twins:
        if twin not in sd:
            unexpected.append(key)  # a copy without its original: not their layout
        elif not _same_tensor(sd[key], sd[twin]):
            differing.append(key)
    missing = [k for k in want if k not in out]
    bad = [k for k in out if tuple(out[k].shape) != want[k]]
    if missing or unexpected or bad or differing:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (first: {', '.join(their_key(k) for k in missing[:3])})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (first: {', '.join(unexpected[:3])})")
        if bad:
            k = bad[0]
            parts.append(
                f"{len(bad)} mis-shaped (first: {their_key(k)} {tuple(out[k].shape)}, expected {want[k]})"
            )
        if differing:
            parts.append(f"{len(differing)} dual-block copies differ from their ViT block (first: {differing[0]})")
        raise InputError(
            f"{name} does not match the '{cfg.name}' EndoMatcher: {'; '.join(parts)}; it looks like "
            f"{looks_like(list(sd))}"
        )
    return {k: out[k].contiguous() for k in want}, len(twins)


def import_authors_checkpoint(src: str | Path, out: str | Path) -> ImportResult:
    """Read the authors' checkpoint ``src``, convert and check it, write an EndoMix checkpoint ``out``
    (atomically) that ``endomix match``, ``eval --checkpoint`` and ``train --init`` load."""
    src, out = Path(src), Path(out)
    if out.resolve() == src.resolve():
        raise InputError(f"--out {out} is the input file; write the EndoMix checkpoint to another path")
    sd, meta = read_authors_file(src)
    cfg = PRESETS["authors"]
    ours, dropped = convert_state_dict(sd, cfg, name=str(src))
    with torch.device("meta"):
        names = {n for n, _ in EndoMatcher(cfg).named_parameters()}
    params = sum(v.numel() for k, v in ours.items() if k in names)
    imported = {"source": SOURCE, "file": src.name, **meta}
    save_checkpoint(
        out,
        {
            "model": ours,
            "model_config": json.dumps(config_dict(cfg)),
            "config": "{}",  # no training recipe: these weights were not trained here
            "imported_from": json.dumps(imported),
        },
    )
    log.info("imported %s: %d tensors, %d parameters -> %s", src, len(ours), params, out)
    return ImportResult(out=out, tensors=len(ours), parameters=params, duplicates_dropped=dropped, meta=meta)
