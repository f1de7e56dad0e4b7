"""EndoMatcher model: shapes, normalisation, symmetry, state, gradients, autocast, weights loading."""

from __future__ import annotations

import copy
import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest
import timm
import torch
import torch.nn.functional as F
from PIL import Image

import matcher.model
from endomix.errors import InputError
from matcher.loss import rmsr_loss
from matcher.model import (
    PRESETS,
    EndoMatcher,
    ModelConfig,
    build_model,
    config_dict,
    config_from_dict,
    count_parameters,
    images_to_tensor,
    l2_normalize,
    sample_descriptors,
)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SIZE = 64


def _pair(seed: int = 0, b: int = 2, size: int = SIZE) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, size, size, generator=g), torch.rand(b, 3, size, size, generator=g)


@pytest.fixture(scope="module")
def tiny() -> EndoMatcher:
    torch.manual_seed(0)  # init only; forward passes are deterministic
    return build_model("tiny").eval()


def test_tiny_shapes_and_unit_norm(tiny):
    s, t = _pair()
    with torch.no_grad():
        ds, dt = tiny(s, t)
    assert sorted(ds) == [1, 2, 4, 8] and sorted(dt) == [1, 2, 4, 8]
    for n in (1, 2, 4, 8):
        for d in (ds[n], dt[n]):
            assert d.shape == (2, 64, SIZE // n, SIZE // n)
            assert d.dtype == torch.float32
            torch.testing.assert_close(d.norm(dim=1), torch.ones(2, SIZE // n, SIZE // n), atol=1e-5, rtol=0)


def test_tiny_non_square_and_subset_of_scales(tiny):
    s = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        ds, dt = tiny(s, s.flip(-1), scales=(2, 8))
    assert sorted(ds) == [2, 8]
    assert ds[2].shape == (1, 64, 32, 48) and dt[8].shape == (1, 64, 8, 12)


def test_tiny_parameter_count_under_10m(tiny):
    n = count_parameters(tiny)
    assert 1_000_000 < n < 10_000_000
    groups = tiny.parameter_groups()
    assert sum(sum(p.numel() for p in ps) for ps in groups.values()) == n


def _opened(model: EndoMatcher) -> EndoMatcher:
    """A copy with open gates and a non-zero MLP2, so the cross branch weighs as after training."""
    m = copy.deepcopy(model)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for blk in m.encoder.cross:
            blk.gate[2].bias.zero_()
            blk.mlp.fc2.weight.copy_(0.02 * torch.randn(blk.mlp.fc2.weight.shape, generator=g))
    return m


def test_swap_symmetry(tiny):
    # Both directions read the other branch's pre-update tokens: swapping the inputs swaps the outputs
    # (an A-then-B update from the updated A, as in the authors' code, differs here by ~4e-4).
    model = _opened(tiny)
    s, t = _pair(1)
    with torch.no_grad():
        ds, dt = model(s, t)
        ds2, dt2 = model(t, s)
    for n in (1, 2, 4, 8):
        torch.testing.assert_close(ds2[n], dt[n], atol=1e-6, rtol=0)
        torch.testing.assert_close(dt2[n], ds[n], atol=1e-6, rtol=0)


def test_cross_attention_mixes_branches(tiny):
    # The target image changes the source descriptors (through the dual interaction blocks) ...
    tiny = _opened(tiny)
    s, t = _pair(2)
    with torch.no_grad():
        ds, _ = tiny(s, t)
        ds_other, _ = tiny(s, torch.rand_like(t))
    assert (ds[8] - ds_other[8]).abs().max() > 1e-4
    # ... and the pairs in a batch do not see each other.
    with torch.no_grad():
        d0, _ = tiny(s[:1], t[:1])
    torch.testing.assert_close(d0[4], ds[4][:1], atol=1e-5, rtol=1e-4)


def test_no_shared_state_between_models(tiny):
    s, t = _pair(3)
    with torch.no_grad():
        a1, _ = tiny(s, t)
        other = build_model("tiny").eval()
        _ = other(t, s)
        a2, _ = tiny(s, t)
    for n in a1:
        assert torch.equal(a1[n], a2[n])
    assert not any(
        po.data_ptr() == pt.data_ptr() for po, pt in zip(other.parameters(), tiny.parameters(), strict=True)
    )


def test_gradients_reach_cross_attention_and_gate():
    torch.manual_seed(1)
    model = build_model("tiny").train()
    s, t = _pair(4, b=1)
    ds, dt = model(s, t)
    loss = sum((ds[n] * dt[n]).sum() for n in ds)
    loss.backward()
    for i, blk in enumerate(model.encoder.cross):
        for name, p in [
            ("q", blk.cross_attn.q.weight),
            ("kv", blk.cross_attn.kv.weight),
            ("proj", blk.cross_attn.proj.weight),
            ("gate1", blk.gate[0].weight),
            ("gate2", blk.gate[2].weight),
            ("mlp2.fc2", blk.mlp.fc2.weight),
        ]:
            assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient in dual block {i} {name}"
    assert model.encoder.backbone.stem.conv.weight.grad.abs().sum() > 0


def test_init_close_to_plain_vit():
    # At init the dual blocks add a gated (sigmoid(-3) ~ 0.05) cross term and a zero MLP2: tokens stay
    # close to the plain ViT's, so pretrained weights are not disturbed at the start of training.
    torch.manual_seed(2)
    model = build_model("tiny").eval()
    enc = model.encoder
    x = torch.rand(2, 3, SIZE, SIZE)
    with torch.no_grad():
        _, _, hooked, _ = enc(x)
        plain = copy.deepcopy(model)
        for blk in plain.encoder.cross:
            blk.gate[2].bias.fill_(-60.0)  # gate = 0: exactly the timm ViT
        _, _, hooked_plain, _ = plain.encoder(x)
    rel = (hooked[-1] - hooked_plain[-1]).norm() / hooked_plain[-1].norm()
    assert 0 < rel < 0.05


def test_bf16_autocast_cpu_gives_float32(tiny):
    s, t = _pair(5, b=1)
    with torch.no_grad():
        ds, dt = tiny(s, t, amp_dtype=torch.bfloat16)
        ref, _ = tiny(s, t)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            ds2, _ = tiny(s, t)
    for n in (1, 2, 4, 8):
        assert ds[n].dtype == torch.float32 and dt[n].dtype == torch.float32 and ds2[n].dtype == torch.float32
        torch.testing.assert_close(ds[n].norm(dim=1), torch.ones_like(ds[n][:, 0]), atol=1e-5, rtol=0)
        # bf16 keeps about 3 digits: the descriptors agree with float32 to a cosine close to 1.
        assert (ds[n] * ref[n]).sum(1).mean() > 0.99


def test_pretrained_roundtrip_and_errors(tmp_path, caplog):
    torch.manual_seed(3)
    src = build_model("tiny")
    path = tmp_path / "encoder.pth"
    torch.save(src.encoder.vit.state_dict(), path)
    with caplog.at_level(logging.INFO, logger="matcher.model"):
        dst = build_model("tiny", pretrained_path=path)
    assert "all keys matched" in caplog.text
    for (k, a), (_, b) in zip(
        src.encoder.vit.state_dict().items(), dst.encoder.vit.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), k
    # The rest (dual-block additions, decoder) starts from its own init.
    assert not torch.equal(src.decoder.rn4.weight, dst.decoder.rn4.weight)

    # A checkpoint wrapped in {"state_dict": ...} with extra head keys and a missing tensor: reported.
    sd = dict(src.encoder.vit.state_dict())
    sd["head.weight"] = torch.zeros(10, 192)
    sd.pop("cls_token")
    sd["extra.w"] = torch.zeros(1)
    torch.save({"state_dict": sd}, tmp_path / "wrapped.pth")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="matcher.model"):
        missing, unexpected = build_model("tiny").load_pretrained(tmp_path / "wrapped.pth")
    assert missing == ["cls_token"] and unexpected == ["extra.w"]
    assert "missing" in caplog.text and "unexpected" in caplog.text

    # .safetensors files load the same way.
    from safetensors.torch import save_file

    save_file(
        {k: v.contiguous() for k, v in src.encoder.vit.state_dict().items()}, tmp_path / "enc.safetensors"
    )
    dst2 = build_model("tiny", pretrained_path=tmp_path / "enc.safetensors")
    assert torch.equal(dst2.encoder.vit.pos_embed, src.encoder.vit.pos_embed)

    with pytest.raises(InputError, match="not found; download vit_base_r50_s16_384"):
        build_model("tiny", pretrained_path=tmp_path / "nope.pth")
    torch.save({"x": torch.zeros(3)}, tmp_path / "wrong.pth")
    with pytest.raises(InputError, match="no key matches"):
        build_model("tiny", pretrained_path=tmp_path / "wrong.pth")


def test_input_errors(tiny):
    with pytest.raises(InputError, match="multiple of 32"):
        tiny(torch.rand(1, 3, 60, 64), torch.rand(1, 3, 60, 64))
    with pytest.raises(InputError, match="same shape"):
        tiny(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 96, 64))
    with pytest.raises(InputError, match="unknown model preset"):
        build_model("huge")
    with pytest.raises(InputError, match="n_dual"):
        ModelConfig(n_dual=13)


def test_config_roundtrip():
    cfg = PRESETS["tiny"]
    assert config_from_dict(config_dict(cfg)) == cfg


def test_sample_descriptors_pixel_convention():
    # A 1/n map whose value at cell (r, c) encodes its centre in full-resolution pixels:
    # cell c has its centre at full-res x = n * c + (n - 1) / 2.
    n, hn, wn = 4, 5, 6
    cols = torch.arange(wn, dtype=torch.float32) * n + (n - 1) / 2
    rows = torch.arange(hn, dtype=torch.float32) * n + (n - 1) / 2
    m = torch.stack([cols[None, :].expand(hn, wn), rows[:, None].expand(hn, wn)])[None]  # (1, 2, hn, wn)
    xy = torch.tensor([[[1.5, 1.5], [5.5, 9.5], [7.0, 3.0], [13.5, 17.5]]])
    out = sample_descriptors(m, xy, n, normalize=False)
    torch.testing.assert_close(out, xy)  # linear inside the map: sampling returns the coordinates
    # Full resolution: integer pixel centres hit the stored values exactly.
    full = torch.randn(1, 8, 10, 12)
    got = sample_descriptors(full, torch.tensor([[[3.0, 7.0], [0.0, 0.0], [11.0, 9.0]]]), 1, normalize=False)
    torch.testing.assert_close(got[0], torch.stack([full[0, :, 7, 3], full[0, :, 0, 0], full[0, :, 9, 11]]))
    assert torch.allclose(sample_descriptors(full, xy[:, :2] / 2, 1).norm(dim=-1), torch.ones(1, 2))
    # A bf16 map is sampled at float32 coordinates (in bf16, x = 301 would land on 300 or 302).
    spike = torch.zeros(1, 1, 2, 512)
    spike[..., 301] = 1.0
    got = sample_descriptors(spike.bfloat16(), torch.tensor([[[301.0, 0.0]]]), 1, normalize=False)
    assert got.dtype == torch.float32 and got.item() == 1.0


def _border_points(b: int, k: int, seed: int) -> torch.Tensor:
    """(b, k, 2) points from a grid of x, y values at and beyond the image border, on and between
    pixel centres (the loss only uses those inside [-0.5, SIZE - 0.5); the others test the clamping)."""
    v = torch.tensor([-0.5, -0.2, 0.0, 0.3, 1.0, 1.5, 17.25, 31.0, 31.5, 62.0, 62.7, 63.0, 63.4, -4.0, 70.0])
    grid = torch.stack(torch.meshgrid(v, v, indexing="xy"), -1).reshape(-1, 2)
    g = torch.Generator().manual_seed(seed)
    return torch.stack([grid[torch.randperm(len(grid), generator=g)[:k]] for _ in range(b)])


@pytest.mark.parametrize(
    ("head", "k"),
    [("conv", 12), ("conv", 225), ("fusion", 40)],
    ids=["conv-head-on-windows", "conv-head-pre-on-the-map", "fusion-head-align-corners"],
)
def test_source_head_at_points_equals_sampling_the_dense_map(head, k):
    kw = {"full_head": "fusion", "align_corners": True} if head == "fusion" else {}
    model = build_model(dataclasses.replace(PRESETS["tiny"], img_size=SIZE, **kw), seed=0).train()
    calls = []
    if head == "conv":
        model.decoder.head_pre.register_forward_pre_hook(lambda *_: calls.append(1))
    img_s, img_t = _pair(3)
    pts = _border_points(2, k, 4)
    pts[1, 0] = float("nan")  # padding: sampled at (0, 0), finite
    with torch.no_grad():
        d_s, d_t = model(img_s, img_t)
        calls.clear()
        s_s, s_t = model(img_s, img_t, pts_s=pts)
    want = sample_descriptors(d_s[1], torch.nan_to_num(pts, nan=0.0), 1)
    assert s_s[1].shape == (2, k, 64) and torch.isfinite(s_s[1]).all()
    assert float((s_s[1] - want).abs().max()) <= 1e-5
    assert torch.allclose(s_t[1], d_t[1], atol=1e-6)
    assert all(torch.equal(s_s[n], d_s[n]) and torch.equal(s_t[n], d_t[n]) for n in (2, 4, 8))
    if head == "conv":  # the 1/2-res conv ran on the whole source map only for the many points
        assert len(calls) == (1 if k == 12 else 2)
    if k == 12:  # under bf16 autocast both paths round alike (bf16 itself is ~1e-2 off float32)
        with torch.no_grad():
            b_s, _ = model(img_s, img_t, amp_dtype=torch.bfloat16)
            bs_s, _ = model(img_s, img_t, amp_dtype=torch.bfloat16, pts_s=pts)
        assert float((bs_s[1] - sample_descriptors(b_s[1], torch.nan_to_num(pts, nan=0.0), 1)).abs().max()) <= 1e-3


@pytest.mark.parametrize("head", ["conv", "fusion"])
def test_source_head_at_points_gives_the_dense_loss_and_gradients(head):
    kw = {"full_head": "fusion", "align_corners": True} if head == "fusion" else {}
    cfg = dataclasses.replace(PRESETS["tiny"], img_size=SIZE, **kw)
    img_s, img_t = _pair(5)
    pts_s = _border_points(2, 16, 6)
    g = torch.Generator().manual_seed(7)
    pts_t = torch.rand(2, 16, 2, generator=g) * (SIZE - 1)
    valid = torch.ones(2, 16, dtype=torch.bool)
    valid[1, -3:] = False
    mask = torch.ones(2, SIZE, SIZE, dtype=torch.bool)
    mask[:, :, :6] = False
    runs = []
    for sampled in (False, True):
        model = build_model(cfg, seed=0).train()
        d_s, d_t = model(img_s, img_t, pts_s=pts_s if sampled else None)
        out = rmsr_loss(d_s, d_t, pts_s, pts_t, valid, mask_t=mask, mask_s=mask)
        out.loss.backward()
        runs.append((out, {n: p.grad for n, p in model.named_parameters() if p.grad is not None}))
    (dense, g_dense), (sampled, g_sampled) = runs
    assert 10 <= int(dense.kept.sum()) < 32  # border points and the masked band dropped some
    assert torch.equal(sampled.kept, dense.kept)
    assert sampled.loss.item() == pytest.approx(dense.loss.item(), rel=1e-5)
    assert g_sampled.keys() == g_dense.keys() and len(g_dense) > 100
    for n, gd in g_dense.items():
        assert float((g_sampled[n] - gd).abs().max()) <= 1e-5 * float(gd.abs().max()) + 1e-12, n
    head_weight = "decoder.head_pre.weight" if head == "conv" else "decoder.head.out_conv.weight"
    assert float(g_dense[head_weight].abs().max()) > 0


def test_l2_normalize_equals_f_normalize_values_and_gradients():
    g = torch.Generator().manual_seed(8)
    x = torch.randn(3, 16, 5, 6, generator=g)
    x[0, :, 0, 0] = 0.0  # zero and below-eps vectors: F.normalize's gradient there is g / eps
    x[1, :, 2, 3] = 1e-14
    x[2, :, 4, 5] *= 1e3
    w = torch.randn(3, 16, 5, 6, generator=g)
    grads = []
    for fn in (l2_normalize, F.normalize):
        xi = x.clone().requires_grad_()
        y = fn(xi, dim=1)
        (y * w).sum().backward()
        grads.append((y.detach(), xi.grad))
    (y_new, g_new), (y_ref, g_ref) = grads
    assert torch.equal(y_new, y_ref)
    torch.testing.assert_close(g_new, g_ref, rtol=1e-5, atol=1e-6 * float(g_ref.abs().max()))
    assert float(g_ref[0, :, 0, 0].abs().max()) > 1e6  # the g / eps case was really tested
    xd = torch.randn(2, 4, 3, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: l2_normalize(t, dim=1), (xd,))
    assert torch.autograd.gradcheck(lambda t: l2_normalize(t, dim=-1), (xd,))


def test_model_with_l2_normalize_equals_f_normalize(monkeypatch):
    img_s, img_t = _pair(9)
    g = torch.Generator().manual_seed(10)
    pts = torch.rand(2, 8, 2, generator=g) * (SIZE - 1)
    runs = []
    for plain in (False, True):
        if plain:  # the model's normalisation as it was: F.normalize, autograd's backward
            monkeypatch.setattr(matcher.model, "_unit_descriptors", lambda t: F.normalize(t.float(), dim=1))
        model = build_model(dataclasses.replace(PRESETS["tiny"], img_size=SIZE), seed=0).train()
        d_s, d_t = model(img_s, img_t)
        out = rmsr_loss(d_s, d_t, pts, pts.flip(1))
        out.loss.backward()
        runs.append((d_s, d_t, out.loss.item(), {n: p.grad for n, p in model.named_parameters()}))
    (s_new, t_new, l_new, g_new), (s_ref, t_ref, l_ref, g_ref) = runs
    assert all(torch.equal(s_new[n], s_ref[n]) and torch.equal(t_new[n], t_ref[n]) for n in s_ref)
    assert l_new == l_ref
    for n, gr in g_ref.items():
        assert float((g_new[n] - gr).abs().max()) <= 1e-5 * float(gr.abs().max()) + 1e-12, n


def test_real_bladder_pair_runs(tiny):
    frames = sorted((DATA / "bladder-cystoscopy").glob("*.png"))[:2]
    imgs = [np.asarray(Image.open(f).convert("RGB").resize((96, 96))) for f in frames]
    x = images_to_tensor(imgs)
    assert x.shape == (2, 3, 96, 96) and 0.0 <= float(x.min()) and float(x.max()) <= 1.0
    with torch.no_grad():
        ds, dt = tiny(x[:1], x[1:])
    assert ds[1].shape == (1, 64, 96, 96) and torch.isfinite(ds[1]).all() and torch.isfinite(dt[8]).all()


@pytest.mark.slow
def test_base_preset_parameters_and_forward():
    model = build_model("base").eval()
    n = count_parameters(model)
    groups = {k: sum(p.numel() for p in v) for k, v in model.parameter_groups().items()}
    with torch.device("meta"):  # shapes only: no memory, no init cost
        ref = timm.create_model("vit_base_r50_s16_384", pretrained=False)
    dim = 768
    # ResNet + ViT exactly timm's vit_base_r50_s16_384 without its head and final norm.
    assert groups["resnet"] + groups["vit"] == count_parameters(ref) - (dim * 1000 + 1000) - 2 * dim
    # Each dual block adds: LN, cross-attention (4 D^2 + 4 D), gate (2 D^2 + 2 D), LN, MLP2 (8 D^2 + 5 D).
    per_block = (
        2 * dim + (4 * dim * dim + 4 * dim) + (2 * dim * dim + 2 * dim) + 2 * dim + (8 * dim * dim + 5 * dim)
    )
    assert groups["cross"] == 6 * per_block
    assert 140_000_000 < n < 180_000_000  # the paper's ~146 M is without MLP2; see docs/model.md
    print(f"base parameters: {n} {groups}")
    x = torch.rand(1, 3, 384, 384)
    with torch.no_grad():
        ds, dt = model(x, x.flip(-1))
    for k in (1, 2, 4, 8):
        assert ds[k].shape == (1, 256, 384 // k, 384 // k) and dt[k].shape == ds[k].shape
        assert torch.isfinite(ds[k]).all()


def test_seeded_build_is_reproducible_and_leaves_global_rng_alone():
    state = torch.random.get_rng_state()
    a = build_model("tiny", seed=3)
    b = build_model("tiny", seed=3)
    c = build_model("tiny", seed=4)
    assert torch.equal(torch.random.get_rng_state(), state)
    pa, pb, pc = (torch.cat([p.flatten() for p in m.parameters()]) for m in (a, b, c))
    assert torch.equal(pa, pb) and not torch.equal(pa, pc)


def test_decoder_maps_are_channels_last_and_the_pointwise_head_equals_its_conv():
    # The training speed-ups of the loss and the full-resolution head assume the decoder's maps are
    # channels-last (they follow Reassemble's transposed tokens): say so if that ever changes.
    model = build_model(dataclasses.replace(PRESETS["tiny"], img_size=SIZE), seed=0)
    img_s, img_t = _pair(12)
    with torch.no_grad():
        d_s, d_t = model(img_s, img_t)
    for n in (1, 2, 4, 8):
        assert d_t[n].is_contiguous(memory_format=torch.channels_last) and not d_t[n].is_contiguous(), n
    conv = model.decoder.head_post[2]
    g = torch.Generator().manual_seed(13)
    x = torch.randn(2, conv.in_channels, 9, 7, generator=g)
    w = torch.randn(2, conv.out_channels, 9, 7, generator=g)
    runs = []
    for layout in (torch.contiguous_format, torch.channels_last):
        conv.zero_grad()
        xi = x.clone(memory_format=layout).requires_grad_()
        y = matcher.model._pointwise(conv, xi)
        (y * w).sum().backward()
        runs.append((y.detach(), xi.grad, conv.weight.grad.clone(), conv.bias.grad.clone()))
    (y_ref, *g_ref), (y_new, *g_new) = runs
    assert torch.equal(y_ref, conv(x).detach())  # NCHW: the conv itself
    assert y_new.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(y_new, y_ref, rtol=1e-5, atol=1e-6)
    for a, b in zip(g_new, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
