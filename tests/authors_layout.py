"""The state-dict layout of the authors' released EndoMatcher, key by key, written from their code
(github.com/Beryl2000/EndoMatcher), never from ours:

- dpt/models.py: ``DPT(features=256, backbone="vitb_rn50_384", readout="project")`` -> ``pretrained``
  (the encoder) and ``scratch`` (layer1_rn..layer4_rn, refinenet1..4, output_conv, all
  ``FeatureFusionBlock_custom``);
- dpt/blocks.py: ``_make_scratch([256, 512, 768, 768], 256)`` (3x3 convs, no bias);
  ``FeatureFusionBlock_custom`` = out_conv (1x1, bias) + resConfUnit1 + resConfUnit2, each
  ``ResidualConvUnit_custom`` = conv1, conv2 (3x3, bias, no BN), built in every block;
- dpt/vit.py: ``create_model("vit_base_resnet50_384")`` (their vendored timm: vit_base_r50_s16_384,
  ResNetV2 (3, 4, 9) with StdConv2dSame (no bias) and GroupNormAct, ViT-B at 384 with its ImageNet
  head and final norm); ``dual_interaction_blocks`` = ``ViTBlockWithCrossAttn(blocks[i],
  GatedCrossAttentionBlock(768, heads=8))`` for i in 6..11, so blocks 6..11 are saved twice;
  ``GatedCrossAttentionBlock`` = norm_q, norm_kv (LayerNorm), cross_attn (nn.MultiheadAttention),
  gate_mlp = [LayerNorm, Linear, ReLU, Linear, Sigmoid]; act_postprocess1/2 are Identity (ResNet maps),
  act_postprocess3 = [ProjectReadout (project.0: Linear 1536->768), Transpose, Unflatten, Conv 1x1],
  act_postprocess4 = the same + Conv 3x3 stride 2;
- their utils.save_model: ``{'model': DataParallel(model).state_dict(), 'optimizer', 'epoch', 'step',
  'validation'}``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

Entry = tuple[str, tuple[int, ...], "str | None"]  # key, shape, the key it is a second copy of


@dataclass(frozen=True)
class Dims:
    """The sizes their code hard-codes (``FULL``); ``SMALL`` keeps every layer, narrower, for a fast
    forward-pass comparison."""

    d: int = 768  # ViT width
    mlp: int = 3072
    classes: int = 1000  # timm's ImageNet head
    grid: int = 24  # 384 / 16
    feat: int = 256  # DPT features
    resnet: tuple[tuple[int, int], ...] = ((3, 256), (4, 512), (9, 1024))  # (blocks, channels) per stage
    stem: int = 64
    depth: int = 12
    n_dual: int = 6  # their blocks 6..11
    vit_heads: int = 12
    cross_heads: int = 8
    gn_groups: int = 32
    hooks: tuple[int, int] = (2, 5)  # dual blocks whose outputs feed the decoder (their hooks 8, 11)


FULL = Dims()
SMALL = Dims(d=64, mlp=256, classes=10, grid=4, feat=32, resnet=((1, 64), (1, 128), (1, 256)), stem=32,
             depth=4, n_dual=2, vit_heads=4, cross_heads=8, gn_groups=8, hooks=(0, 1))


def _norm(p: str, c: int) -> Iterator[Entry]:
    yield p + "weight", (c,), None
    yield p + "bias", (c,), None


def _linear(p: str, i: int, o: int) -> Iterator[Entry]:
    yield p + "weight", (o, i), None
    yield p + "bias", (o,), None


def _conv(p: str, i: int, o: int, k: int, bias: bool = True) -> Iterator[Entry]:
    yield p + "weight", (o, i, k, k), None
    if bias:
        yield p + "bias", (o,), None


def _vit_block(p: str, z: Dims) -> Iterator[Entry]:
    yield from _norm(p + "norm1.", z.d)
    yield from _linear(p + "attn.qkv.", z.d, 3 * z.d)
    yield from _linear(p + "attn.proj.", z.d, z.d)
    yield from _norm(p + "norm2.", z.d)
    yield from _linear(p + "mlp.fc1.", z.d, z.mlp)
    yield from _linear(p + "mlp.fc2.", z.mlp, z.d)


def _fusion(p: str, f: int) -> Iterator[Entry]:
    yield from _conv(p + "out_conv.", f, f, 1)
    for unit in ("resConfUnit1.", "resConfUnit2."):
        yield from _conv(p + unit + "conv1.", f, f, 3)
        yield from _conv(p + unit + "conv2.", f, f, 3)


def authors_layout(z: Dims = FULL) -> Iterator[Entry]:
    """Every entry of their ``model.state_dict()`` (without DataParallel's 'module.')."""
    m = "pretrained.model."
    d = z.d
    yield m + "cls_token", (1, 1, d), None
    yield m + "pos_embed", (1, 1 + z.grid * z.grid, d), None
    bb = m + "patch_embed.backbone."
    yield from _conv(bb + "stem.conv.", 3, z.stem, 7, bias=False)
    yield from _norm(bb + "stem.norm.", z.stem)
    cin = z.stem
    for s, (depth, cout) in enumerate(z.resnet):
        mid = cout // 4
        for b in range(depth):
            p = f"{bb}stages.{s}.blocks.{b}."
            if b == 0:
                yield from _conv(p + "downsample.conv.", cin, cout, 1, bias=False)
                yield from _norm(p + "downsample.norm.", cout)
            yield from _conv(p + "conv1.", cin if b == 0 else cout, mid, 1, bias=False)
            yield from _norm(p + "norm1.", mid)
            yield from _conv(p + "conv2.", mid, mid, 3, bias=False)
            yield from _norm(p + "norm2.", mid)
            yield from _conv(p + "conv3.", mid, cout, 1, bias=False)
            yield from _norm(p + "norm3.", cout)
        cin = cout
    yield from _conv(m + "patch_embed.proj.", z.resnet[-1][1], d, 1)
    for i in range(z.depth):
        yield from _vit_block(f"{m}blocks.{i}.", z)
    yield from _norm(m + "norm.", d)
    yield from _linear(m + "head.", d, z.classes)
    first = z.depth - z.n_dual
    for k in range(z.n_dual):
        p = f"{m}dual_interaction_blocks.{k}."
        for key, shape, _ in _vit_block(p + "block.", z):
            yield key, shape, f"{m}blocks.{first + k}." + key[len(p + "block."):]
        c = p + "cross_attn."
        yield from _norm(c + "norm_q.", d)
        yield from _norm(c + "norm_kv.", d)
        yield c + "cross_attn.in_proj_weight", (3 * d, d), None
        yield c + "cross_attn.in_proj_bias", (3 * d,), None
        yield from _linear(c + "cross_attn.out_proj.", d, d)
        yield from _norm(c + "gate_mlp.0.", d)
        yield from _linear(c + "gate_mlp.1.", d, d)
        yield from _linear(c + "gate_mlp.3.", d, d)
    for n in (3, 4):
        p = f"pretrained.act_postprocess{n}."
        yield from _linear(p + "0.project.0.", 2 * d, d)
        yield from _conv(p + "3.", d, d, 1)
        if n == 4:
            yield from _conv(p + "4.", d, d, 3)
    for i, cin in enumerate((z.resnet[0][1], z.resnet[1][1], d, d), start=1):
        yield from _conv(f"scratch.layer{i}_rn.", cin, z.feat, 3, bias=False)
    for name in ("refinenet1", "refinenet2", "refinenet3", "refinenet4", "output_conv"):
        yield from _fusion(f"scratch.{name}.", z.feat)


def authors_parameter_count(z: Dims = FULL) -> int:
    """Their ``sum(p.numel() for p in model.parameters())``: shared modules count once."""
    return sum(math.prod(shape) for _, shape, twin in authors_layout(z) if twin is None)


def authors_state_dict(seed: int = 0, z: Dims = FULL) -> dict[str, Tensor]:
    """Random float32 values for every entry (seeded); second copies share their original's tensor,
    as in the real file (torch.save keeps the shared storage). Norm weights near 1 so that a forward
    pass stays well scaled."""
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, Tensor] = {}
    for key, shape, twin in authors_layout(z):
        if twin is not None:
            sd[key] = sd[twin]
            continue
        t = torch.randn(shape, generator=g).mul_(0.02)
        sd[key] = t.add_(1.0) if len(shape) == 1 and key.endswith("weight") else t  # 1-D weights: norms
    return sd


def authors_file_dict(sd: dict[str, Tensor]) -> dict:
    """What their utils.save_model writes around the state dict (numpy float64 'validation' included)."""
    return {
        "model": {"module." + k: v for k, v in sd.items()},
        "optimizer": {"state": {}, "param_groups": [{"lr": 5e-6, "betas": (0.9, 0.999), "eps": 1e-8,
                                                     "weight_decay": 0.01, "amsgrad": False, "params": [0, 1]}]},
        "epoch": 11,
        "step": 61230,
        "validation": np.float64(0.6996509413769908),
    }


# --- Their forward pass (dpt/models.py DPT.forward, dpt/vit.py forward_vit), on their keys ---------


def _ln(x: Tensor, sd: dict, p: str, eps: float) -> Tensor:
    return F.layer_norm(x, x.shape[-1:], sd[p + "weight"], sd[p + "bias"], eps)


def _lin(x: Tensor, sd: dict, p: str) -> Tensor:
    return F.linear(x, sd[p + "weight"], sd[p + "bias"])


def _heads(x: Tensor, h: int) -> Tensor:
    b, n, d = x.shape
    return x.reshape(b, n, h, d // h).transpose(1, 2)


def _attention(q: Tensor, k: Tensor, v: Tensor, h: int) -> Tensor:
    q, k, v = _heads(q, h), _heads(k, h), _heads(v, h)
    a = (q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])).softmax(-1) @ v
    return a.transpose(1, 2).flatten(2)


def _timm_block(x: Tensor, sd: dict, p: str, z: Dims) -> Tensor:
    q, k, v = _lin(_ln(x, sd, p + "norm1.", 1e-6), sd, p + "attn.qkv.").chunk(3, dim=-1)
    x = x + _lin(_attention(q, k, v, z.vit_heads), sd, p + "attn.proj.")
    return x + _lin(F.gelu(_lin(_ln(x, sd, p + "norm2.", 1e-6), sd, p + "mlp.fc1.")), sd, p + "mlp.fc2.")


def _gated_cross(q: Tensor, kv: Tensor, sd: dict, p: str, z: Dims) -> Tensor:
    qn, kvn = _ln(q, sd, p + "norm_q.", 1e-5), _ln(kv, sd, p + "norm_kv.", 1e-5)
    wq, wk, wv = sd[p + "cross_attn.in_proj_weight"].chunk(3)
    bq, bk, bv = sd[p + "cross_attn.in_proj_bias"].chunk(3)
    delta = _attention(F.linear(qn, wq, bq), F.linear(kvn, wk, bk), F.linear(kvn, wv, bv), z.cross_heads)
    delta = _lin(delta, sd, p + "cross_attn.out_proj.")
    gate = torch.sigmoid(_lin(F.relu(_lin(_ln(q, sd, p + "gate_mlp.0.", 1e-5), sd, p + "gate_mlp.1.")),
                              sd, p + "gate_mlp.3."))
    return q + gate * delta


def _rcu(x: Tensor, sd: dict, p: str) -> Tensor:
    out = F.conv2d(F.relu(x), sd[p + "conv1.weight"], sd[p + "conv1.bias"], padding=1)
    return F.conv2d(F.relu(out), sd[p + "conv2.weight"], sd[p + "conv2.bias"], padding=1) + x


def _fuse(sd: dict, p: str, x: Tensor, skip: Tensor | None = None) -> Tensor:
    if skip is not None:
        x = x + _rcu(skip, sd, p + "resConfUnit1.")
    x = F.interpolate(_rcu(x, sd, p + "resConfUnit2."), scale_factor=2, mode="bilinear", align_corners=True)
    return F.conv2d(x, sd[p + "out_conv.weight"], sd[p + "out_conv.bias"])


def _postprocess(tok: Tensor, sd: dict, p: str, hw: tuple[int, int]) -> Tensor:
    x = F.gelu(_lin(torch.cat([tok[:, 1:], tok[:, :1].expand_as(tok[:, 1:])], -1), sd, p + "0.project.0."))
    x = x.transpose(1, 2).unflatten(2, hw)
    x = F.conv2d(x, sd[p + "3.weight"], sd[p + "3.bias"])
    if p + "4.weight" in sd:
        x = F.conv2d(x, sd[p + "4.weight"], sd[p + "4.bias"], stride=2, padding=1)
    return x


def reference_forward(sd: dict[str, Tensor], img_s: Tensor, img_t: Tensor, z: Dims) -> list[dict[int, Tensor]]:
    """Their forward, written from their code, on normalised images (their input is 2x - 1): one
    {8, 4, 2, 1} dict of L2-normalised maps per branch. The ResNet is timm's (theirs is timm's too)."""
    from timm.layers import GroupNormAct, StdConv2dSame
    from timm.models.resnetv2 import ResNetV2

    m = "pretrained.model."
    bb = ResNetV2(layers=[n for n, _ in z.resnet], channels=[c for _, c in z.resnet], stem_chs=z.stem,
                  num_classes=0, global_pool="", preact=False, stem_type="same",
                  conv_layer=partial(StdConv2dSame, eps=1e-8), norm_layer=partial(GroupNormAct, num_groups=z.gn_groups))
    pre = m + "patch_embed.backbone."
    bb.load_state_dict({k[len(pre):]: v for k, v in sd.items() if k.startswith(pre)})
    x = torch.cat([img_s, img_t])
    b = img_s.shape[0]
    hw = (x.shape[2] // 16, x.shape[3] // 16)
    layer_1 = bb.stages[0](bb.stem(x))
    layer_2 = bb.stages[1](layer_1)
    f = F.conv2d(bb.norm(bb.stages[2](layer_2)), sd[m + "patch_embed.proj.weight"], sd[m + "patch_embed.proj.bias"])
    pos = sd[m + "pos_embed"]
    grid = pos[0, 1:].reshape(1, z.grid, z.grid, -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=hw, mode="bilinear").permute(0, 2, 3, 1).reshape(1, hw[0] * hw[1], -1)
    tok = torch.cat([sd[m + "cls_token"].expand(2 * b, -1, -1), f.flatten(2).transpose(1, 2)], 1)
    tok = tok + torch.cat([pos[:, :1], grid], 1)
    first = z.depth - z.n_dual
    for i in range(first):
        tok = _timm_block(tok, sd, f"{m}blocks.{i}.", z)
    hooked = []
    for k in range(z.n_dual):
        tok = _timm_block(tok, sd, f"{m}blocks.{first + k}.", z)
        p = f"{m}dual_interaction_blocks.{k}.cross_attn."
        x1 = _gated_cross(tok[:b], tok[b:], sd, p, z)
        x2 = _gated_cross(tok[b:], x1, sd, p, z)  # from the already updated source
        tok = torch.cat([x1, x2])
        if k in z.hooks:
            hooked.append(tok)
    layer_3 = _postprocess(hooked[0], sd, "pretrained.act_postprocess3.", hw)
    layer_4 = _postprocess(hooked[1], sd, "pretrained.act_postprocess4.", hw)
    out = []
    for sl in (slice(0, b), slice(b, 2 * b)):
        rn = [F.conv2d(t[sl], sd[f"scratch.layer{i}_rn.weight"], padding=1)
              for i, t in enumerate((layer_1, layer_2, layer_3, layer_4), start=1)]
        p4 = _fuse(sd, "scratch.refinenet4.", rn[3])
        p3 = _fuse(sd, "scratch.refinenet3.", p4, rn[2])
        p2 = _fuse(sd, "scratch.refinenet2.", p3, rn[1])
        p1 = _fuse(sd, "scratch.refinenet1.", p2, rn[0])
        full = _fuse(sd, "scratch.output_conv.", p1)
        out.append({n: t / t.norm(dim=1, keepdim=True) for n, t in ((8, p3), (4, p2), (2, p1), (1, full))})
    return out
