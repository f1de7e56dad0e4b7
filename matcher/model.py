"""EndoMatcher: a Siamese ResNet + ViT hybrid encoder with dual interaction blocks and a DPT-style
pyramid-fusion decoder that outputs L2-normalised dense descriptors at 1/8, 1/4, 1/2 and full resolution.

Read top to bottom: config and presets, the dual interaction block, the encoder, the decoder, the
model, then the public helpers (``build_model``, ``sample_descriptors``, ``count_parameters``).
Shapes: ``B`` pairs, ``2B`` images once both branches are stacked on the batch axis, ``N`` tokens
(``h * w`` patches plus the CLS token), ``D`` the ViT width, ``F`` the decoder width, ``C`` the
descriptor dimension. See docs/model.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from timm.layers import GroupNormAct, Mlp, StdConv2dSame, resample_abs_pos_embed
from timm.layers.hybrid_embed import HybridEmbed
from timm.models.resnetv2 import ResNetV2
from timm.models.vision_transformer import VisionTransformer
from torch import Tensor, nn
from torch.autograd.function import once_differentiable
from torch.utils.checkpoint import checkpoint

from endomix.errors import InputError

logger = logging.getLogger(__name__)

#: Downsampling factors of the descriptor maps the model returns, finest first.
SCALES: tuple[int, ...] = (1, 2, 4, 8)
#: Input height and width must be multiples of this (the coarsest decoder map is at 1/32).
INPUT_MULTIPLE = 32


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of an EndoMatcher. ``base`` is the paper's; ``tiny`` is for CPU tests and demos.

    The encoder is a timm ResNetV2 (``resnet_*``) feeding a timm ViT (``embed_dim``, ``depth``, ...)
    through a hybrid embedding (1 token per 1/16 cell); the last ``n_dual`` ViT blocks are dual
    interaction blocks. ``hook_blocks`` are the 0-based ViT block indices whose output tokens feed the
    decoder (the paper: 3rd and 6th dual block = blocks 9 and 12 = indices 8 and 11).
    """

    name: str = "base"
    img_size: int = 384  # nominal input size: sets the stored positional-embedding grid (img_size/16)
    resnet_layers: tuple[int, ...] = (3, 4, 9)
    resnet_channels: tuple[int, ...] = (256, 512, 1024)
    stem_chs: int = 64
    gn_groups: int = 32
    embed_dim: int = 768
    depth: int = 12
    num_heads: int = 12
    mlp_ratio: float = 4.0
    n_dual: int = 6
    cross_heads: int = 8  # the authors' code uses 8 heads for the cross-attention
    gate_ratio: float = 1.0  # gate hidden width = gate_ratio * embed_dim
    cross_mlp_ratio: float = (
        4.0  # MLP after the cross-attention (the paper's Eq. 4); 0 = none (authors' code)
    )
    gate_bias_init: float = -3.0  # sigmoid(-3) = 0.047: the cross branch starts almost closed
    hook_blocks: tuple[int, int] = (8, 11)
    features: int = 256
    desc_dim: int = 256
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)  # timm's config for vit_base_r50_s16_384
    std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    # Structural options that reproduce the authors' released model (preset 'authors', docs/model.md):
    cross_block: str = "paper"  # "paper": GatedCrossBlock; "authors": AuthorsCrossBlock (their dpt/vit.py)
    vit_head_classes: int = 0  # >0 keeps timm's (unused) ImageNet head, as their checkpoint holds it
    vit_final_norm: bool = False  # keep timm's (unused) final LayerNorm, as their checkpoint holds it
    fusion_skip_units: str = "used"  # "all": every fusion block builds its skip RCU, used or not (DPT)
    full_head: str = "conv"  # "conv": half-width conv head; "fusion": a fifth fusion block (DPT output_conv)
    align_corners: bool = False  # decoder upsampling; True is DPT's (and the authors')
    pos_embed_interpolation: str = "bicubic"  # resampling of the position grid; the authors' is "bilinear"

    def validate(self) -> None:
        """Raise InputError for inconsistent settings (called by ``endomix.config`` and ``build_model``)."""
        if len(self.resnet_layers) != 3 or len(self.resnet_channels) != 3:
            raise InputError(
                "resnet_layers and resnet_channels need 3 stages (1/4, 1/8, 1/16); fix the config"
            )
        if self.img_size % INPUT_MULTIPLE:
            raise InputError(f"img_size must be a multiple of {INPUT_MULTIPLE}, got {self.img_size}")
        if not 1 <= self.n_dual <= self.depth:
            raise InputError(f"n_dual must be in [1, depth={self.depth}], got {self.n_dual}")
        lo, hi = self.hook_blocks
        if not (0 <= lo < hi < self.depth):
            raise InputError(
                f"hook_blocks must be two increasing block indices below depth, got {self.hook_blocks}"
            )
        if self.embed_dim % self.num_heads or self.embed_dim % self.cross_heads:
            raise InputError("embed_dim must be divisible by num_heads and cross_heads")
        if min(self.resnet_channels) // 4 % self.gn_groups or self.stem_chs % self.gn_groups:
            raise InputError(
                "ResNet bottleneck widths (channels/4) and stem_chs must be divisible by gn_groups"
            )
        choices = {
            "cross_block": ("paper", "authors"),
            "fusion_skip_units": ("used", "all"),
            "full_head": ("conv", "fusion"),
            "pos_embed_interpolation": ("bicubic", "bilinear"),
        }
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise InputError(f"{key} must be one of {', '.join(allowed)}, got {getattr(self, key)!r}")
        if self.cross_block == "authors" and self.cross_mlp_ratio > 0:
            raise InputError("cross_block 'authors' has no MLP after the cross-attention; set cross_mlp_ratio = 0")
        if self.full_head == "fusion" and self.desc_dim != self.features:
            raise InputError("full_head 'fusion' outputs `features` channels; set desc_dim = features")
        if self.vit_head_classes < 0:
            raise InputError(f"vit_head_classes must be >= 0, got {self.vit_head_classes}")

    def __post_init__(self) -> None:
        self.validate()


PRESETS: dict[str, ModelConfig] = {
    "base": ModelConfig(),
    # Same structure, CPU-sized: ResNetV2 with one bottleneck per stage, a 192-wide 4-block ViT
    # (2 self-attention + 2 dual interaction blocks), 64-channel decoder and descriptors.
    "tiny": ModelConfig(
        name="tiny",
        img_size=256,
        resnet_layers=(1, 1, 1),
        resnet_channels=(64, 128, 256),
        stem_chs=32,
        gn_groups=8,
        embed_dim=192,
        depth=4,
        num_heads=3,
        mlp_ratio=4.0,
        n_dual=2,
        cross_heads=3,
        hook_blocks=(2, 3),
        features=64,
        desc_dim=64,
    ),
    # The authors' released model (github.com/Beryl2000/EndoMatcher, dpt/vit.py + dpt/blocks.py), key for
    # key: their gated cross-attention without an MLP, timm's unused head and final norm, DPT fusion
    # blocks that all hold a skip unit, a fifth fusion block as the full-resolution head, DPT's
    # align_corners=True and a bilinear position grid. `endomix import-weights` loads their checkpoint.
    "authors": ModelConfig(
        name="authors",
        cross_mlp_ratio=0.0,
        cross_block="authors",
        vit_head_classes=1000,
        vit_final_norm=True,
        fusion_skip_units="all",
        full_head="fusion",
        align_corners=True,
        pos_embed_interpolation="bilinear",
    ),
}


def get_config(preset: str | ModelConfig) -> ModelConfig:
    """A preset by name ('base', 'tiny', 'authors'), or the config itself."""
    if isinstance(preset, ModelConfig):
        return preset
    if preset not in PRESETS:
        raise InputError(f"unknown model preset '{preset}'; choose one of {', '.join(PRESETS)}")
    return PRESETS[preset]


def _segment(owner: nn.Module, fn: Callable[..., Tensor], *args) -> Tensor:
    """``fn(*args)``; under activation checkpointing when ``owner.checkpointing`` is on and a training
    graph is being built: the segment's inner activations are dropped and recomputed in the backward
    pass. Non-reentrant checkpointing restores the RNG and autocast state for the recomputation, so
    the numbers are those of the plain forward."""
    if owner.checkpointing and owner.training and torch.is_grad_enabled():
        return checkpoint(fn, *args, use_reentrant=False)
    return fn(*args)


# ----------------------------------------------------------------------------------------------
# Dual interaction block
# ----------------------------------------------------------------------------------------------


def swap_branches(x: Tensor) -> Tensor:
    """(2B, ...) stacked [source; target] -> [target; source]."""
    b = x.shape[0] // 2
    return torch.cat([x[b:], x[:b]], dim=0)


class CrossAttention(nn.Module):
    """Multi-head attention with queries from one branch and keys/values from the other."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, ctx: Tensor) -> Tensor:
        b, n, d = x.shape
        h = self.num_heads
        q = self.q(x).reshape(b, n, h, d // h).transpose(1, 2)
        k, v = self.kv(ctx).reshape(b, ctx.shape[1], 2, h, d // h).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class GatedCrossBlock(nn.Module):
    """The part of a dual interaction block after the ViT block (paper Eqs. 3-4).

    With ``x1`` the output of the unchanged timm ViT block (Eqs. 1-2) for both branches stacked on
    the batch axis, and ``n = LN(x1)``::

        x2  = x1 + G * CrossMHA(n_self, n_other),   G = sigmoid(W2 ReLU(W1 n_self))
        out = x2 + MLP2(LN(x2))

    Both directions read the other branch's *pre-update* ``x1``, so the block is order-independent:
    swapping source and target swaps the outputs exactly (the authors' code updates A, then B from
    the updated A). Init: W2's bias at ``gate_bias_init`` (gate about 0.05) and MLP2's last layer at
    zero, so a pretrained ViT is almost unchanged at the start of training, while every new weight
    still gets a gradient from the first step (MLP2's first layer from the second step).
    """

    def __init__(self, dim: int, num_heads: int, gate_ratio: float, mlp_ratio: float, gate_bias_init: float):
        super().__init__()
        self.norm_cross = nn.LayerNorm(dim, eps=1e-6)
        self.cross_attn = CrossAttention(dim, num_heads)
        hidden = max(1, round(dim * gate_ratio))
        self.gate = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, dim))
        if mlp_ratio > 0:
            self.norm_mlp = nn.LayerNorm(dim, eps=1e-6)
            self.mlp = Mlp(dim, hidden_features=round(dim * mlp_ratio), act_layer=nn.GELU)
        else:
            self.norm_mlp = None
            self.mlp = None
        self._init(gate_bias_init)

    def _init(self, gate_bias_init: float) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
        nn.init.constant_(self.gate[2].bias, gate_bias_init)
        if self.mlp is not None:
            nn.init.zeros_(self.mlp.fc2.weight)
            nn.init.zeros_(self.mlp.fc2.bias)

    def forward(self, x1: Tensor) -> Tensor:
        n = self.norm_cross(x1)
        g = torch.sigmoid(self.gate(n))
        x2 = x1 + g * self.cross_attn(n, swap_branches(n))
        if self.mlp is None:
            return x2
        return x2 + self.mlp(self.norm_mlp(x2))


class AuthorsCrossBlock(nn.Module):
    """The authors' gated cross-attention (``GatedCrossAttentionBlock`` in their dpt/vit.py), with their
    module names so their checkpoint maps one to one::

        out_s = x_s + G * MHA(q = LN_q(x_s), k = v = LN_kv(x_t)),   G = sigmoid(W2 ReLU(W1 LN_g(x_s)))

    ``torch.nn.MultiheadAttention`` (fused q/k/v projection), three LayerNorms with torch's default
    eps 1e-5, the gate reading the un-normalised tokens through its own LayerNorm, no MLP after it, the
    CLS token included. Order as theirs: the source is updated from the target first, then the target
    from the *updated* source (so swapping the pair does not swap the outputs exactly). New weights:
    the gate layers as in :class:`GatedCrossBlock` (last bias at ``gate_bias_init``); the attention
    keeps torch's init.
    """

    def __init__(self, dim: int, num_heads: int, gate_ratio: float, gate_bias_init: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        hidden = max(1, round(dim * gate_ratio))
        self.gate_mlp = nn.Sequential(
            nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, dim), nn.Sigmoid()
        )
        for m in (self.gate_mlp[1], self.gate_mlp[3]):
            nn.init.trunc_normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)
        nn.init.constant_(self.gate_mlp[3].bias, gate_bias_init)

    def attend(self, x: Tensor, ctx: Tensor) -> Tensor:
        """``x`` updated from ``ctx`` (one direction)."""
        kv = self.norm_kv(ctx)
        delta = self.cross_attn(self.norm_q(x), kv, kv, need_weights=False)[0]
        return x + self.gate_mlp(x) * delta

    def forward(self, x1: Tensor) -> Tensor:
        b = x1.shape[0] // 2
        src = self.attend(x1[:b], x1[b:])
        tgt = self.attend(x1[b:], src)
        return torch.cat([src, tgt], dim=0)


def _make_cross_block(cfg: ModelConfig) -> nn.Module:
    if cfg.cross_block == "authors":
        return AuthorsCrossBlock(cfg.embed_dim, cfg.cross_heads, cfg.gate_ratio, cfg.gate_bias_init)
    return GatedCrossBlock(cfg.embed_dim, cfg.cross_heads, cfg.gate_ratio, cfg.cross_mlp_ratio, cfg.gate_bias_init)


# ----------------------------------------------------------------------------------------------
# Encoder
# ----------------------------------------------------------------------------------------------


def _make_vit(cfg: ModelConfig) -> VisionTransformer:
    """The timm hybrid ViT; for ``base`` it equals ``timm.create_model('vit_base_r50_s16_384')``
    (same modules, same state-dict keys), without its classifier head and final norm."""
    backbone = ResNetV2(
        layers=cfg.resnet_layers,
        channels=cfg.resnet_channels,
        stem_chs=cfg.stem_chs,
        num_classes=0,
        global_pool="",
        preact=False,
        stem_type="same",
        conv_layer=partial(StdConv2dSame, eps=1e-8),
        norm_layer=partial(GroupNormAct, num_groups=cfg.gn_groups),
    )
    vit = VisionTransformer(
        img_size=cfg.img_size,
        patch_size=1,
        embed_dim=cfg.embed_dim,
        depth=cfg.depth,
        num_heads=cfg.num_heads,
        mlp_ratio=cfg.mlp_ratio,
        num_classes=cfg.vit_head_classes,
        embed_layer=partial(HybridEmbed, backbone=backbone),
    )
    # The decoder reads block outputs directly (as DPT does): the final norm would be an unused
    # parameter (a problem for DDP) and the head is gone with num_classes=0. The 'authors' preset keeps
    # both, unused and frozen, because their checkpoint holds them (EndoMatcher.unused_parameters).
    if not cfg.vit_final_norm:
        vit.norm = nn.Identity()
    return vit


class Encoder(nn.Module):
    """Hybrid-attention encoder: shared ResNetV2 + ViT for both images, dual interaction blocks last.

    ``forward(x)`` takes both branches stacked, ``x = cat([src, tgt])`` of shape (2B, 3, H, W),
    normalised, and returns ``(res4, res8, hooked_tokens, (h, w))``: the ResNet stage-1 and stage-2
    maps (1/4 and 1/8), the tokens (2B, 1 + h*w, D) after each of ``cfg.hook_blocks``, and the token
    grid (H/16, W/16).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.vit = _make_vit(cfg)
        self.first_dual = cfg.depth - cfg.n_dual
        self.cross = nn.ModuleList(_make_cross_block(cfg) for _ in range(cfg.n_dual))
        self.checkpointing = False  # per ViT block (with its cross block); EndoMatcher.set_checkpointing

    @property
    def backbone(self) -> ResNetV2:
        """The ResNetV2 (frozen in the paper's real-data stage)."""
        return self.vit.patch_embed.backbone

    def _pos_embed(self, grid: tuple[int, int], dtype: torch.dtype) -> Tensor:
        stored = self.vit.patch_embed.grid_size
        pos = self.vit.pos_embed
        if tuple(grid) != tuple(stored):
            # Other input sizes: resample the stored grid (cfg.pos_embed_interpolation, CLS kept as is).
            pos = resample_abs_pos_embed(
                pos,
                new_size=list(grid),
                old_size=list(stored),
                num_prefix_tokens=1,
                interpolation=self.cfg.pos_embed_interpolation,
                # The authors' F.interpolate(mode='bilinear') does not antialias.
                antialias=self.cfg.pos_embed_interpolation == "bicubic",
            )
        return pos.to(dtype)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, list[Tensor], tuple[int, int]]:
        if x.shape[0] % 2:
            raise ValueError("Encoder expects source and target stacked on the batch axis (even batch size)")
        bb = self.backbone
        f = bb.stem(x)
        res4 = bb.stages[0](f)
        res8 = bb.stages[1](res4)
        f = bb.norm(bb.stages[2](res8))
        f = self.vit.patch_embed.proj(f)  # (2B, D, h, w)
        grid = (f.shape[2], f.shape[3])
        tok = f.flatten(2).transpose(1, 2)
        tok = torch.cat([self.vit.cls_token.expand(tok.shape[0], -1, -1).to(tok.dtype), tok], dim=1)
        tok = self.vit.pos_drop(tok + self._pos_embed(grid, tok.dtype))
        tok = self.vit.norm_pre(tok)
        hooked = []
        for i in range(len(self.vit.blocks)):
            tok = _segment(self, self._block, i, tok)
            if i in self.cfg.hook_blocks:
                hooked.append(tok)
        return res4, res8, hooked, grid

    def _block(self, i: int, tok: Tensor) -> Tensor:
        tok = self.vit.blocks[i](tok)  # Eqs. 1-2: the unchanged timm block (self-attention + MLP)
        if i >= self.first_dual:
            tok = self.cross[i - self.first_dual](tok)  # Eqs. 3-4
        return tok


# ----------------------------------------------------------------------------------------------
# Decoder
# ----------------------------------------------------------------------------------------------


class Reassemble(nn.Module):
    """DPT Reassemble: tokens -> image-like map at 1/16 (or 1/32), projected to ``features`` channels.

    Readout: concat(patch token, CLS) -> Linear(2D, D) + GELU; reshape to the grid; 1x1 conv;
    optional stride-2 3x3 conv (the last hook, to 1/32); 3x3 conv to ``features``.
    """

    def __init__(self, dim: int, features: int, downsample: bool) -> None:
        super().__init__()
        self.readout = nn.Sequential(nn.Linear(2 * dim, dim), nn.GELU())
        self.conv = nn.Conv2d(dim, dim, 1)
        self.down = nn.Conv2d(dim, dim, 3, stride=2, padding=1) if downsample else nn.Identity()
        self.out = nn.Conv2d(dim, features, 3, padding=1, bias=False)

    def forward(self, tokens: Tensor, grid: tuple[int, int]) -> Tensor:
        cls, patches = tokens[:, :1], tokens[:, 1:]
        x = self.readout(torch.cat([patches, cls.expand_as(patches)], dim=-1))
        x = x.transpose(1, 2).reshape(x.shape[0], x.shape[2], grid[0], grid[1])
        return self.out(self.down(self.conv(x)))


class ResidualConvUnit(nn.Module):
    """RefineNet residual conv unit: x + conv(relu(conv(relu(x))))."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


def _identity(x: Tensor) -> Tensor:
    return x


class _L2Normalize(torch.autograd.Function):
    """``F.normalize(x, dim=dim, eps=eps)``, ``y = x / max(||x||, eps)``, with a shorter backward:
    ``(g - y <g, y>) / max(||x||, eps)``, and ``g / eps`` where ``||x|| < eps`` (where F.normalize's
    clamp stops the gradient through the norm). Autograd's backward of F.normalize goes through the
    division, the expanded denominator and the norm: about twice the full-size passes and
    temporaries, and it keeps ``x`` as well as ``y``; this keeps only ``y`` (which the next op holds
    anyway) and the per-pixel denominators."""

    @staticmethod
    def forward(ctx, x: Tensor, dim: int, eps: float) -> Tensor:
        norm = torch.linalg.vector_norm(x, 2, dim=dim, keepdim=True)
        denom = norm.clamp_min(eps)
        y = x / denom
        ctx.dim = dim
        ctx.save_for_backward(y, denom, norm < eps)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor) -> tuple[Tensor, None, None]:
        y, denom, small = ctx.saved_tensors
        dot = (g * y).sum(ctx.dim, keepdim=True).masked_fill_(small, 0.0)
        return torch.addcmul(g, y, dot, value=-1.0).div_(denom), None, None


def l2_normalize(x: Tensor, dim: int = 1, eps: float = 1e-12) -> Tensor:
    """``F.normalize(x, dim=dim, eps=eps)`` (the same values) with a cheaper backward (:class:`_L2Normalize`)."""
    return _L2Normalize.apply(x, dim, eps)


def _unit_descriptors(x: Tensor) -> Tensor:
    """A descriptor map in float32, L2-normalised over its channels (outside any autocast)."""
    with torch.autocast(device_type=x.device.type, enabled=False):
        return l2_normalize(x.float(), dim=1)


def is_channels_last(x: Tensor) -> bool:
    """A 4-D tensor laid out channels-last and not also NCHW (the decoder's maps: they follow
    Reassemble's transposed tokens)."""
    return x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()


def _pointwise(conv: nn.Conv2d, x: Tensor) -> Tensor:
    """``conv(x)`` for a 1x1 convolution; a matrix product over the channels where ``x`` is
    channels-last (:func:`is_channels_last`), so that the output stays channels-last: at full
    resolution the convolution itself converts that layout back and forth in its backward (with the
    loss's product in the same layout, the head's forward and backward went from 117 to 84 ms at
    128 px, batch 4, one thread)."""
    if not is_channels_last(x):
        return conv(x)
    return F.linear(x.permute(0, 2, 3, 1), conv.weight.flatten(1), conv.bias).permute(0, 3, 1, 2)


def _upsample(x: Tensor, size: tuple[int, int], align_corners: bool = False) -> Tensor:
    # align_corners=False keeps the half-pixel geometry that sample_descriptors assumes at every scale;
    # True only where a model was trained with it (DPT, the authors' weights).
    return F.interpolate(x, size=size, mode="bilinear", align_corners=align_corners)


def _upsampling_matrix(n_in: int, n_out: int, align_corners: bool, device: torch.device) -> Tensor:
    """(n_out, n_in): the weights with which :func:`_upsample` blends input rows into each output row
    (bilinear is separable), taken from ``F.interpolate`` itself on the identity."""
    eye = torch.eye(n_in, device=device)[None, None]
    return F.interpolate(eye, size=(n_out, n_in), mode="bilinear", align_corners=align_corners)[0, 0]


def _windows(x: Tensor, row0: Tensor, col0: Tensor, size: int) -> Tensor:
    """(B, C, H, W) -> (B, K, C, size, size): the windows with top-left pixels ``(row0, col0)`` (B, K),
    which lie inside ``x``. Differentiable (overlapping windows add up their gradients)."""
    b = torch.arange(x.shape[0], device=x.device)[:, None, None, None]
    offsets = torch.arange(size, device=x.device)
    rows = (row0[..., None] + offsets)[..., :, None]
    cols = (col0[..., None] + offsets)[..., None, :]
    return x.permute(0, 2, 3, 1)[b, rows, cols].permute(0, 1, 4, 2, 3)


@dataclass
class _HeadWindows:
    """Where the full-resolution head is needed for bilinear samples at points (B, K):
    ``row0``/``col0``: top-left of the 4 x 4 window of the 1/2 map; ``rows``/``cols`` (B, K, 4, 4): the
    upsampling weights from that window to the 4 full-resolution rows/columns around the point
    (zero outside the image: the head's padding); ``weights`` (B, K, 4): the sample's bilinear weights
    of its pixels nw, ne, sw, se (the centre 2 x 2 of the 4 x 4)."""

    row0: Tensor
    col0: Tensor
    rows: Tensor
    cols: Tensor
    weights: Tensor


def _axis_windows(i0: Tensor, n: int, n_half: int, align_corners: bool) -> tuple[Tensor, Tensor]:
    """Along one axis: the start of the 4-wide window of the 1/2 map and the (..., 4, 4) upsampling
    weights from it to full-resolution indices ``i0 - 1 .. i0 + 2`` (rows outside [0, n) are zero)."""
    m = _upsampling_matrix(n_half, n, align_corners, i0.device)  # (n, n_half)
    first = (m > 0).float().argmax(1)  # first 1/2-map index each output index reads
    # Four consecutive output indices read at most four consecutive inputs (the scale is 2).
    start = first[(i0 - 1).clamp(min=0)].clamp(max=n_half - 4)
    padded = F.pad(m, (0, 0, 1, 2))  # output indices -1, n and n + 1: zero rows
    offsets = torch.arange(4, device=i0.device)
    out_idx = (i0[..., None] + offsets)[..., :, None]  # i0 - 1 + offsets, shifted by the one pad row
    in_idx = (start[..., None] + offsets)[..., None, :]
    return start, padded[out_idx, in_idx]


@torch.no_grad()
def _head_windows(pts: Tensor, hw: tuple[int, int], half_hw: tuple[int, int], align_corners: bool) -> _HeadWindows:
    """The windows and weights of :meth:`Decoder._full_at` for samples at ``pts`` (B, K, 2), with
    ``grid_sample``'s arithmetic (as :func:`sample_descriptors` calls it at n = 1): the coordinate
    clamped to the map (border padding), the pixels at its floor and floor + 1."""
    h, w = hw
    g = _sample_grid(pts, 1, h, w, torch.float32)
    ix = (((g[..., 0] + 1) * w - 1) / 2).clamp(0, w - 1)
    iy = (((g[..., 1] + 1) * h - 1) / 2).clamp(0, h - 1)
    x0, y0 = torch.floor(ix), torch.floor(iy)
    x1, y1 = x0 + 1, y0 + 1
    wx0, wx1, wy0, wy1 = x1 - ix, ix - x0, y1 - iy, iy - y0
    weights = torch.stack([wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1], -1)
    row0, rows = _axis_windows(y0.long(), h, half_hw[0], align_corners)
    col0, cols = _axis_windows(x0.long(), w, half_hw[1], align_corners)
    return _HeadWindows(row0, col0, rows[:, :, None], cols[:, :, None], weights)


class FusionBlock(nn.Module):
    """RefineNet-style fusion: (x + RCU(skip)) -> RCU -> bilinear upsampling -> 1x1 conv.

    ``has_skip`` builds the skip unit; DPT builds it in every block, used or not (``fusion_skip_units =
    "all"``), which is why the authors' checkpoint holds it for blocks fed by one input.
    """

    def __init__(self, c: int, has_skip: bool, align_corners: bool = False) -> None:
        super().__init__()
        self.rcu_skip = ResidualConvUnit(c) if has_skip else None
        self.rcu = ResidualConvUnit(c)
        self.out_conv = nn.Conv2d(c, c, 1)
        self.align_corners = align_corners

    def forward(self, x: Tensor, skip: Tensor | None, size: tuple[int, int]) -> Tensor:
        if skip is not None:
            x = x + self.rcu_skip(skip)
        return self.out_conv(_upsample(self.rcu(x), size, self.align_corners))


class Decoder(nn.Module):
    """Pyramid-fusion decoder (DPT-style) -> unnormalised descriptor maps {8, 4, 2, 1}.

    Inputs: ResNet maps at 1/4 and 1/8, hooked tokens (1/16, and 1/32 after downsampling), each to
    ``features`` channels, fused coarse to fine: 1/32 -> 1/16 -> 1/8 (out) -> 1/4 (out) -> 1/2
    (out); a head upsamples 1/2 to full resolution (``full_head``: a half-width conv head, or a fifth
    fusion block as DPT's ``output_conv``). A 1x1 conv maps ``features`` to ``desc_dim`` where they
    differ.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        fc = cfg.features
        self.align_corners = cfg.align_corners
        every = cfg.fusion_skip_units == "all"
        fuse = partial(FusionBlock, fc, align_corners=cfg.align_corners)
        self.rn4 = nn.Conv2d(cfg.resnet_channels[0], fc, 3, padding=1, bias=False)
        self.rn8 = nn.Conv2d(cfg.resnet_channels[1], fc, 3, padding=1, bias=False)
        self.reassemble16 = Reassemble(cfg.embed_dim, fc, downsample=False)
        self.reassemble32 = Reassemble(cfg.embed_dim, fc, downsample=True)
        self.fuse32 = fuse(has_skip=every)
        self.fuse16 = fuse(has_skip=True)
        self.fuse8 = fuse(has_skip=True)
        self.fuse4 = fuse(has_skip=True)
        if cfg.full_head == "fusion":
            self.head = fuse(has_skip=every)
        else:
            half = max(1, fc // 2)
            # Full-resolution head at half width: full-res activations dominate training memory.
            self.head_pre = nn.Conv2d(fc, half, 3, padding=1)
            self.head_post = nn.Sequential(
                nn.Conv2d(half, half, 3, padding=1), nn.ReLU(), nn.Conv2d(half, cfg.desc_dim, 1)
            )
        same = cfg.desc_dim == fc
        self.out = nn.ModuleDict(
            {str(n): nn.Identity() if same else nn.Conv2d(fc, cfg.desc_dim, 1) for n in (2, 4, 8)}
        )
        self.checkpointing = False  # per reassemble, fusion and output stage; EndoMatcher.set_checkpointing

    def forward(
        self,
        res4: Tensor,
        res8: Tensor,
        hooked: list[Tensor],
        grid: tuple[int, int],
        image_hw: tuple[int, int],
        scales: tuple[int, ...] = SCALES,
        finish: Callable[[Tensor], Tensor] | None = None,
        points: Tensor | None = None,
    ) -> dict[int, Tensor | tuple[Tensor, Tensor]]:
        """The maps of ``scales``, each passed through ``finish`` (EndoMatcher's L2 normalisation),
        which runs inside the map's checkpoint segment so that its float32 copy is not kept.

        ``points`` (B, K, 2), for a batch of 2B images (B sources, then B targets): the full-resolution
        entry is then ``(the sources' descriptors sampled at the points (B, K, C), the targets' map)``,
        the sources' map computed only where the samples read it (:meth:`_full_at`)."""
        finish = finish or _identity
        h, w = image_hw
        l4 = self.rn4(res4)
        l8 = self.rn8(res8)
        l16 = _segment(self, self.reassemble16, hooked[0], grid)
        l32 = _segment(self, self.reassemble32, hooked[1], grid)
        p16 = _segment(self, self.fuse32, l32, None, l16.shape[-2:])
        p8 = _segment(self, self.fuse16, p16, l16, l8.shape[-2:])
        p4 = _segment(self, self.fuse8, p8, l8, l4.shape[-2:])
        p2 = _segment(self, self.fuse4, p4, l4, (h // 2, w // 2))
        fused = {8: p8, 4: p4, 2: p2}
        out = {n: _segment(self, self._coarse, n, fused[n], finish) for n in (8, 4, 2) if n in scales}
        if 1 in scales and points is not None:
            # split, not two slices: its backward is one concatenation, where each slice's backward
            # writes a zero map of the whole batch and the two are then added
            p2_s, p2_t = p2.split(p2.shape[0] // 2)
            out[1] = (_segment(self, self._full_at, p2_s, points, (h, w), finish),
                      _segment(self, self._full, p2_t, (h, w), finish))
        elif 1 in scales:
            # The full-resolution head: its activations dominate training memory.
            out[1] = _segment(self, self._full, p2, (h, w), finish)
        return out

    def _coarse(self, n: int, p: Tensor, finish: Callable[[Tensor], Tensor]) -> Tensor:
        return finish(self.out[str(n)](p))

    def _full(self, p2: Tensor, hw: tuple[int, int], finish: Callable[[Tensor], Tensor]) -> Tensor:
        if hasattr(self, "head"):
            return finish(self.head(p2, None, hw))
        conv, act, last = self.head_post
        return finish(_pointwise(last, act(conv(_upsample(self.head_pre(p2), hw, self.align_corners)))))

    def _full_at(self, p2: Tensor, pts: Tensor, hw: tuple[int, int], finish: Callable[[Tensor], Tensor]) -> Tensor:
        """``sample_descriptors(self._full(p2, hw, finish), pts, 1)``, (B, K, C), computed on the windows
        that the samples read instead of the whole full-resolution map.

        A bilinear sample reads 2 x 2 pixels of the map; each is the head's last layers over a 3 x 3
        window of the upsampled 1/2 map (4 x 4 around the point, zero outside the image as the dense
        conv pads), whose pixels blend a 4 x 4 window of the 1/2 map by the upsampling's own weights
        (:func:`_head_windows`). The conv head's 3x3 conv at 1/2 resolution also runs on 6 x 6 windows
        of ``p2`` when those are fewer pixels than a quarter of the map, else on the whole map; the
        fusion head's residual unit always runs on the whole 1/2 map. Equal to the dense path to float
        rounding (tested), gradients included.
        """
        bsz, k = pts.shape[:2]
        win = _head_windows(pts, hw, p2.shape[-2:], self.align_corners)
        if hasattr(self, "head"):
            p = _windows(self.head.rcu(p2), win.row0, win.col0, 4)
        elif 4 * 16 * k <= p2.shape[-2] * p2.shape[-1]:
            # head_pre pads p2 with zeros by one pixel: the padded map's 6 x 6 windows, convolved unpadded.
            x = _windows(F.pad(p2, (1, 1, 1, 1)), win.row0, win.col0, 6).flatten(0, 1)
            p = F.conv2d(x, self.head_pre.weight, self.head_pre.bias).unflatten(0, (bsz, k))
        else:
            p = _windows(self.head_pre(p2), win.row0, win.col0, 4)
        # In float32 as F.interpolate blends (under autocast the next conv rounds it, as it does the map).
        with torch.autocast(device_type=p.device.type, enabled=False):
            up = (win.rows @ p.float() @ win.cols.transpose(-1, -2)).flatten(0, 1)  # (BK, F', 4, 4)
        if hasattr(self, "head"):
            d = self.head.out_conv(up[..., 1:3, 1:3])
        else:
            conv, act, last = self.head_post
            d = last(act(F.conv2d(up, conv.weight, conv.bias)))  # the 3x3 conv, unpadded: 2 x 2 pixels
        d = finish(d).unflatten(0, (bsz, k)).flatten(-2)  # (B, K, C, 4): pixels nw, ne, sw, se
        # grid_sample's blend, in its order: nw, ne, sw, se.
        f = d[..., 0] * win.weights[..., 0:1]
        for i in (1, 2, 3):
            f = f + d[..., i] * win.weights[..., i : i + 1]
        return F.normalize(f, dim=-1)

    def unused_parameters(self) -> list[nn.Parameter]:
        """Skip units of blocks fed by one input (built only with ``fusion_skip_units = "all"``)."""
        blocks = [self.fuse32] + ([self.head] if hasattr(self, "head") else [])
        return [p for b in blocks if b.rcu_skip is not None for p in b.rcu_skip.parameters()]


# ----------------------------------------------------------------------------------------------
# The model
# ----------------------------------------------------------------------------------------------


class EndoMatcher(nn.Module):
    """EndoMatcher: ``forward(img_s, img_t) -> (desc_s, desc_t)``.

    Images: float (B, 3, H, W) RGB in [0, 1] (H, W multiples of 32; any size, 384 is the paper's),
    normalised inside with ``cfg.mean``/``cfg.std``. Each output is ``{n: (B, C, H/n, W/n)}`` for
    n in (1, 2, 4, 8), float32 and L2-normalised over C. The source and target images go through
    the same weights, stacked on the batch axis.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.register_buffer("mean", torch.tensor(cfg.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(cfg.std).view(1, 3, 1, 1), persistent=False)
        # Held only so a checkpoint that has them (the authors') loads key for key; never trained.
        for p in self.unused_parameters():
            p.requires_grad_(False)

    def unused_parameters(self) -> list[nn.Parameter]:
        """Parameters the forward pass never reads (timm's head and final norm, idle fusion skip units);
        empty for 'base' and 'tiny'."""
        vit = self.encoder.vit
        extra = [m for m in (vit.head, vit.norm) if not isinstance(m, nn.Identity)]
        return [p for m in extra for p in m.parameters()] + self.decoder.unused_parameters()

    @property
    def desc_dim(self) -> int:
        """Descriptor dimension C."""
        return self.cfg.desc_dim

    def check_input(self, img_s: Tensor, img_t: Tensor) -> None:
        """Raise InputError unless both are (B, 3, H, W) float with equal shapes and H, W multiples of 32."""
        if img_s.shape != img_t.shape or img_s.dim() != 4 or img_s.shape[1] != 3:
            raise InputError(
                f"EndoMatcher needs two (B, 3, H, W) images of the same shape, got {tuple(img_s.shape)} "
                f"and {tuple(img_t.shape)}; resize the pair to one size"
            )
        h, w = img_s.shape[-2:]
        if h % INPUT_MULTIPLE or w % INPUT_MULTIPLE:
            raise InputError(
                f"image size {h}x{w} is not a multiple of {INPUT_MULTIPLE}; resize (e.g. to 384x384)"
            )
        if not img_s.is_floating_point():
            raise InputError("EndoMatcher needs float images in [0, 1]; divide uint8 images by 255")

    def forward(
        self,
        img_s: Tensor,
        img_t: Tensor,
        amp_dtype: torch.dtype | None = None,
        scales: tuple[int, ...] = SCALES,
        pts_s: Tensor | None = None,
    ) -> tuple[dict[int, Tensor], dict[int, Tensor]]:
        """Dense descriptors for a batch of pairs.

        ``amp_dtype`` (e.g. ``torch.bfloat16``) runs the network under ``torch.autocast``; a caller's
        own autocast context works too. Outputs are float32 either way. ``scales`` picks the maps
        returned (leaving out 1 skips the full-resolution head, the costliest part).

        ``pts_s`` (B, K, 2) full-resolution source pixels (training: the loss reads the source's
        full-resolution map only there): the source's scale-1 entry is then the (B, K, C)
        descriptors ``sample_descriptors(desc_s[1], pts_s, 1)``, computed only where that sample
        reads the map (about 16 pixels a point instead of H x W); ``rmsr_loss`` takes it as it is.
        NaN points are sampled at pixel (0, 0).
        """
        self.check_input(img_s, img_t)
        bad = set(scales) - set(SCALES)
        if bad:
            raise InputError(f"unknown descriptor scales {sorted(bad)}; choose from {SCALES}")
        b = img_s.shape[0]
        h, w = img_s.shape[-2:]
        ctx = (
            torch.autocast(device_type=img_s.device.type, dtype=amp_dtype)
            if amp_dtype is not None
            else contextlib.nullcontext()
        )
        with ctx:
            x = (torch.cat([img_s, img_t], dim=0).float() - self.mean) / self.std
            res4, res8, hooked, grid = self.encoder(x)
            points = None
            if pts_s is not None:
                if pts_s.dim() != 3 or pts_s.shape[0] != b or pts_s.shape[-1] != 2:
                    raise ValueError(f"pts_s must be (B, K, 2) with B={b}, got {tuple(pts_s.shape)}")
                points = torch.nan_to_num(pts_s.float(), nan=0.0)
            maps = self.decoder(res4, res8, hooked, grid, (h, w), scales=scales, finish=_unit_descriptors,
                                points=points)
        desc_s, desc_t = {}, {}
        for n in sorted(scales):
            if n == 1 and points is not None:
                desc_s[n], desc_t[n] = maps[n]
            else:
                desc_s[n], desc_t[n] = maps[n].split(b)  # one concatenation in the backward (Decoder)
        return desc_s, desc_t

    @property
    def checkpointing(self) -> bool:
        """Whether activation checkpointing is on (see :meth:`set_checkpointing`)."""
        return bool(self.encoder.checkpointing)

    def set_checkpointing(self, enabled: bool = True) -> None:
        """Activation (gradient) checkpointing of each ViT block (with its cross block) and each decoder
        stage, only while training with gradients: their inner activations are recomputed in the
        backward pass instead of kept (less memory, about one more forward pass of those parts per
        step; the ResNet is not checkpointed). The gradients are those of the plain model."""
        self.encoder.checkpointing = self.decoder.checkpointing = bool(enabled)

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters by part: 'resnet' (frozen in the real-data stage), 'vit' (embedding projection,
        tokens, blocks), 'cross' (the dual-interaction additions), 'decoder'."""
        resnet = list(self.encoder.backbone.parameters())
        ids = {id(p) for p in resnet}
        vit = [p for p in self.encoder.vit.parameters() if id(p) not in ids]
        return {
            "resnet": resnet,
            "vit": vit,
            "cross": list(self.encoder.cross.parameters()),
            "decoder": list(self.decoder.parameters()),
        }

    def set_backbone_trainable(self, trainable: bool) -> None:
        """Freeze or unfreeze the ResNet (GroupNorm only: no running statistics to worry about)."""
        for p in self.encoder.backbone.parameters():
            p.requires_grad_(trainable)

    def fit_pos_embed(self, pos: Tensor) -> Tensor:
        """A stored square (1, 1 + s*s, D) position embedding resampled to this model's grid
        (``cfg.pos_embed_interpolation``, CLS entry kept), for weights saved at another ``img_size``."""
        grid = list(self.encoder.vit.patch_embed.grid_size)
        side = int(round((pos.shape[1] - 1) ** 0.5))
        if side * side + 1 != pos.shape[1]:
            raise InputError(f"pos_embed of shape {tuple(pos.shape)} is not a square grid plus CLS")
        interp = self.cfg.pos_embed_interpolation
        out = resample_abs_pos_embed(
            pos.float(), new_size=grid, old_size=[side, side], num_prefix_tokens=1,
            interpolation=interp, antialias=interp == "bicubic",
        )
        logger.info("resampled pos_embed from %dx%d to %dx%d (%s)", side, side, grid[0], grid[1], interp)
        return out.to(pos.dtype)

    def load_pretrained(self, path: str | Path) -> tuple[list[str], list[str]]:
        """Load a timm ``vit_base_r50_s16_384`` state dict (.pth/.pt/.bin/.safetensors) into the encoder.

        Returns (missing, unexpected) keys, both also logged. Head and final-norm keys are expected to
        be unused and only logged at debug level. A positional embedding of another grid is resampled.
        """
        sd = read_state_dict(path)
        for prefix in ("module.", "encoder.vit."):
            if sd and all(k.startswith(prefix) for k in sd):
                sd = {k[len(prefix) :]: v for k, v in sd.items()}
        target = self.encoder.vit
        own = target.state_dict()
        # Unused by the decoder; loaded where the config keeps them ('authors'), else dropped.
        unused_ok = [k for k in sd if k.startswith(("head.", "norm.", "fc_norm.")) and k not in own]
        for k in unused_ok:
            sd.pop(k)
        if "pos_embed" in sd and sd["pos_embed"].shape != target.pos_embed.shape:
            sd["pos_embed"] = self.fit_pos_embed(sd["pos_embed"])
        bad_shape = [k for k, v in sd.items() if k in own and own[k].shape != v.shape]
        if bad_shape:
            raise InputError(
                f"{path}: {len(bad_shape)} tensors have the wrong shape (e.g. {bad_shape[0]}: "
                f"{tuple(sd[bad_shape[0]].shape)} vs {tuple(own[bad_shape[0]].shape)}); "
                f"pass vit_base_r50_s16_384 weights for the base preset"
            )
        result = target.load_state_dict(sd, strict=False)
        missing, unexpected = list(result.missing_keys), list(result.unexpected_keys)
        logger.debug("ignored %d head/norm keys from %s", len(unused_ok), path)
        if missing:
            logger.warning(
                "pretrained %s: %d missing keys (left at init), e.g. %s", path, len(missing), missing[:5]
            )
        if unexpected:
            logger.warning(
                "pretrained %s: %d unexpected keys (ignored), e.g. %s", path, len(unexpected), unexpected[:5]
            )
        if not missing and not unexpected:
            logger.info(
                "loaded pretrained encoder weights from %s (%d tensors, all keys matched)", path, len(sd)
            )
        if len(missing) == len(own):
            raise InputError(
                f"{path}: no key matches the encoder; pass a timm vit_base_r50_s16_384 state dict"
            )
        return missing, unexpected


# ----------------------------------------------------------------------------------------------
# Public helpers
# ----------------------------------------------------------------------------------------------


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """A state dict from .safetensors or a torch file (unwrapping {'state_dict': ...}/{'model': ...})."""
    p = Path(path)
    if not p.is_file():
        raise InputError(
            f"pretrained weights {p} not found; download vit_base_r50_s16_384 weights on a connected machine "
            f"and pass --pretrained PATH, or train from scratch"
        )
    if p.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file
        except ImportError as exc:  # pragma: no cover - safetensors ships with timm
            raise InputError(
                "reading .safetensors needs the safetensors package; pip install safetensors"
            ) from exc
        return dict(load_file(str(p)))
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a user error here
        raise InputError(f"cannot read weights file {p}: {exc}") from None
    for key in ("state_dict", "model", "model_state"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise InputError(f"{p} does not hold a state dict")
    return obj


def build_model(preset: str | ModelConfig = "base", pretrained_path: str | Path | None = None,
                seed: int | None = None) -> EndoMatcher:
    """Build an EndoMatcher from a preset name or config; never downloads anything.

    ``pretrained_path``: a local timm ``vit_base_r50_s16_384`` state dict to initialise the encoder
    (ResNet + ViT blocks); the dual-interaction additions and the decoder start from their init.
    ``seed``: initialise from this seed, inside a forked RNG so the caller's global torch state is
    left untouched (same seed, same weights).
    """
    cfg = get_config(preset)
    if pretrained_path is not None and not Path(pretrained_path).is_file():
        read_state_dict(pretrained_path)  # raises the InputError with the what-to-do message
    if seed is None:
        model = EndoMatcher(cfg)
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            model = EndoMatcher(cfg)
    if pretrained_path is not None:
        model.load_pretrained(pretrained_path)
    return model


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (each shared tensor counted once)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def _sample_grid(xy: Tensor, n: int, h: int, w: int, dtype: torch.dtype) -> Tensor:
    """(B, K, 2) full-resolution pixels of an h x w input -> ``grid_sample`` coordinates on its 1/n map."""
    size = torch.tensor([w, h], dtype=dtype, device=xy.device)
    return 2.0 * (xy.to(dtype) + 0.5) / size - 1.0


def sample_descriptors(desc_map: Tensor, xy: Tensor, n: int, normalize: bool = True) -> Tensor:
    """Bilinearly sample a 1/n descriptor map at full-resolution pixel coordinates.

    ``desc_map`` (B, C, Hn, Wn); ``xy`` (B, K, 2) as (x, y) pixels of the full-resolution input
    (integer pixel centres). Pixel x lies at ``(x + 0.5) / n - 0.5`` on the 1/n map, which is
    ``grid_sample(align_corners=False)`` with ``g = 2 (x + 0.5) / (n Wn) - 1``. Outside the map the
    border value is used. With ``normalize`` the result is re-normalised to unit length (bilinear
    blends of unit vectors are shorter than 1), so dot products stay cosines. Returns (B, K, C).
    """
    if xy.dim() != 3 or xy.shape[-1] != 2 or xy.shape[0] != desc_map.shape[0]:
        raise ValueError(f"xy must be (B, K, 2) with B={desc_map.shape[0]}, got {tuple(xy.shape)}")
    if desc_map.dtype not in (torch.float32, torch.float64):
        desc_map = desc_map.float()  # coordinates are never half precision: bf16 is ~1 px off at x = 300
    hn, wn = desc_map.shape[-2:]
    grid = _sample_grid(xy, n, hn * n, wn * n, desc_map.dtype).unsqueeze(1)  # (B, 1, K, 2)
    out = F.grid_sample(desc_map, grid, mode="bilinear", padding_mode="border", align_corners=False)
    out = out[:, :, 0].transpose(1, 2)  # (B, K, C)
    return F.normalize(out, dim=-1) if normalize else out


def images_to_tensor(images: np.ndarray | list[np.ndarray], device: str | torch.device = "cpu") -> Tensor:
    """RGB uint8 (H, W, 3) image(s) -> float (B, 3, H, W) in [0, 1], the model's input."""
    arr = np.stack(images) if isinstance(images, list) else np.asarray(images)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise InputError(f"expected RGB uint8 images (H, W, 3), got {arr.dtype} {arr.shape}")
    t = torch.from_numpy(np.ascontiguousarray(arr)).to(device)
    return t.permute(0, 3, 1, 2).float().div_(255.0)


def config_dict(cfg: ModelConfig) -> dict:
    """The config as a JSON-able dict (for checkpoints); ``ModelConfig(**d)`` rebuilds it."""
    return {
        f.name: (list(v) if isinstance(v := getattr(cfg, f.name), tuple) else v)
        for f in dataclasses.fields(cfg)
    }


def config_from_dict(d: dict) -> ModelConfig:
    """Inverse of :func:`config_dict` (lists back to tuples)."""
    return ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
