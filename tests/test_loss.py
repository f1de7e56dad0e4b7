"""RMSR loss: against a naive loop reference, clipping, masking, padding, a perfect descriptor."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from endomix.errors import InputError
from matcher.loss import LossConfig, cell_index, mask_at_scale, rmsr_loss
from matcher.model import build_model, sample_descriptors

H = W = 32
SCALES = (1, 2, 4, 8)


def _maps(b: int, c: int, seed: int) -> dict[int, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {n: F.normalize(torch.randn(b, c, H // n, W // n, generator=g), dim=1) for n in SCALES}


def _circle_mask(b: int) -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    m = (xx - 15.5) ** 2 + (yy - 15.5) ** 2 <= 14.0**2
    return m[None].expand(b, H, W).clone()


# ---------------------------------------------------------------------------------------------
# Naive reference: explicit loops, bilinear sampling by hand, softmax over the listed valid cells.
# ---------------------------------------------------------------------------------------------


def _bilinear(m: np.ndarray, u: float, v: float) -> np.ndarray:
    c, hn, wn = m.shape
    u = min(max(u, 0.0), wn - 1.0)
    v = min(max(v, 0.0), hn - 1.0)
    x0, y0 = int(math.floor(u)), int(math.floor(v))
    x1, y1 = min(x0 + 1, wn - 1), min(y0 + 1, hn - 1)
    ax, ay = u - x0, v - y0
    return (
        (1 - ax) * (1 - ay) * m[:, y0, x0]
        + ax * (1 - ay) * m[:, y0, x1]
        + (1 - ax) * ay * m[:, y1, x0]
        + ax * ay * m[:, y1, x1]
    )


def _reference(ds, dt, pts_s, pts_t, valid, mask_t, sigma=20.0, clip=0.2):
    ds = {n: v.double().numpy() for n, v in ds.items()}
    dt = {n: v.double().numpy() for n, v in dt.items()}
    ps, pt = pts_s.double().numpy(), pts_t.double().numpy()
    b, k = valid.shape
    per_point = np.zeros((b, k))
    ok = np.zeros((b, k), dtype=bool)
    for i in range(b):
        for j in range(k):
            xs, ys = ps[i, j]
            xt, yt = pt[i, j]
            if not valid[i, j]:
                continue
            if not (
                -0.5 <= xs < W - 0.5
                and -0.5 <= ys < H - 0.5
                and -0.5 <= xt < W - 0.5
                and -0.5 <= yt < H - 0.5
            ):
                continue
            if mask_t is not None and not mask_t[i, int(math.floor(yt + 0.5)), int(math.floor(xt + 0.5))]:
                continue
            ok[i, j] = True
            total = 0.0
            for n in SCALES:
                hn, wn = H // n, W // n
                f = _bilinear(ds[n][i], (xs + 0.5) / n - 0.5, (ys + 0.5) / n - 0.5)
                f = f / np.linalg.norm(f)
                logits, true = [], None
                for r in range(hn):
                    for c in range(wn):
                        cell_ok = mask_t is None or bool(
                            mask_t[i, r * n : (r + 1) * n, c * n : (c + 1) * n].any()
                        )
                        if cell_ok:
                            logits.append(sigma * float(f @ dt[n][i, :, r, c]))
                        if r == int(math.floor((yt + 0.5) / n)) and c == int(math.floor((xt + 0.5) / n)):
                            true = sigma * float(f @ dt[n][i, :, r, c])
                lg = np.array(logits)
                lse = lg.max() + math.log(np.exp(lg - lg.max()).sum())
                total += (1.0 / n) * (lse - true)
            per_point[i, j] = total
    vals = sorted((per_point[i, j], i, j) for i in range(b) for j in range(k) if ok[i, j])
    n_drop = int(clip * len(vals))
    kept = ok.copy()
    for _, i, j in vals[:n_drop]:
        kept[i, j] = False
    loss = per_point[kept].mean()
    return per_point, ok, kept, loss


def _points(b: int, k: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, k, 2, generator=g) * (W - 1), torch.rand(b, k, 2, generator=g) * (W - 1)


def test_matches_naive_reference():
    b, k = 2, 7
    ds, dt = _maps(b, 8, 0), _maps(b, 8, 1)
    ps, pt = _points(b, k, 2)
    pt = 15.5 + (pt / (W - 1) - 0.5) * 16  # inside the circular mask (radius <= 11.3 < 14)
    pt[0, 0] = torch.tensor([0.4, 0.3])  # in the image corner: outside the circular mask -> dropped
    pt[1, 1] = torch.tensor([31.7, 5.0])  # right of the image -> dropped
    ps[1, 2] = torch.tensor([-0.6, 4.0])  # left of the image -> dropped
    pt[0, 3] = torch.tensor([7.5, 15.5])  # on a pixel boundary: floor(x + 0.5) convention
    valid = torch.ones(b, k, dtype=torch.bool)
    valid[1, 6] = False  # padding
    mask = _circle_mask(b)
    out = rmsr_loss(ds, dt, ps, pt, valid, mask_t=mask)
    ref_pp, ref_ok, ref_kept, ref_loss = _reference(ds, dt, ps, pt, valid.numpy(), mask.numpy())
    np.testing.assert_array_equal(out.valid.numpy(), ref_ok)
    assert ref_ok.sum() == 2 * 7 - 4
    np.testing.assert_allclose(out.per_point.detach().double().numpy(), ref_pp, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(out.kept.numpy(), ref_kept)
    assert out.loss.item() == pytest.approx(ref_loss, rel=1e-5)


def test_matches_reference_without_mask_and_clipping():
    ds, dt = _maps(1, 4, 3), _maps(1, 4, 4)
    ps, pt = _points(1, 5, 5)
    valid = torch.ones(1, 5, dtype=torch.bool)
    out = rmsr_loss(ds, dt, ps, pt, valid, cfg=LossConfig(clip_fraction=0.0))
    ref_pp, _, _, ref_loss = _reference(ds, dt, ps, pt, valid.numpy(), None, clip=0.0)
    np.testing.assert_allclose(out.per_point.double().numpy(), ref_pp, rtol=1e-5, atol=1e-5)
    assert out.loss.item() == pytest.approx(ref_loss, rel=1e-5)
    assert out.kept.all()


def test_clipping_drops_exactly_lowest_20_percent():
    b, k = 2, 10
    ds, dt = _maps(b, 8, 6), _maps(b, 8, 7)
    ps, pt = _points(b, k, 8)
    out = rmsr_loss(ds, dt, ps, pt, torch.ones(b, k, dtype=torch.bool))
    pp = out.per_point.detach().flatten()
    order = torch.argsort(pp)
    dropped = ~out.kept.flatten()
    assert int(dropped.sum()) == 4  # 20 % of the 20 valid points of the batch
    assert set(torch.nonzero(dropped).flatten().tolist()) == set(order[:4].tolist())
    assert out.loss.item() == pytest.approx(pp[order[4:]].mean().item(), rel=1e-6)
    # per_sample: the mean over each sample's kept points.
    for i in range(b):
        kept_i = out.kept[i]
        assert out.per_sample[i].item() == pytest.approx(out.per_point[i][kept_i].mean().item(), rel=1e-6)
    # 7 valid points: floor(0.2 * 7) = 1 dropped.
    valid = torch.zeros(b, k, dtype=torch.bool)
    valid[0, :7] = True
    out7 = rmsr_loss(ds, dt, ps, pt, valid)
    assert int(out7.valid.sum()) == 7 and int(out7.kept.sum()) == 6
    # Per-group clipping (e.g. per domain): 2 of each sample's 10.
    outg = rmsr_loss(ds, dt, ps, pt, torch.ones(b, k, dtype=torch.bool), groups=torch.tensor([0, 1]))
    assert outg.kept.sum(1).tolist() == [8, 8]
    for i in range(b):
        lo = torch.argsort(outg.per_point[i].detach())[:2]
        assert not outg.kept[i, lo].any()
    torch.testing.assert_close(outg.per_group, outg.per_sample)


def test_mask_removes_distractor_and_target_outside():
    c = 16
    g = torch.Generator().manual_seed(9)
    dt = {n: F.normalize(torch.randn(1, c, H // n, W // n, generator=g), dim=1) for n in SCALES}
    # The source descriptor equals the target's at the true point and at a distractor in the corner.
    pt = torch.tensor([[[16.0, 16.0]]])
    ps = torch.tensor([[[10.0, 10.0]]])
    ds = {}
    for n in SCALES:
        col, row = cell_index(pt, n, H // n, W // n)
        true = dt[n][0, :, row.item(), col.item()]
        dt[n][0, :, 0, 0] = true  # corner cell (0, 0): masked out at every scale
        ds[n] = true.view(1, c, 1, 1).expand(1, c, H // n, W // n).contiguous()
    mask = torch.ones(1, H, W, dtype=torch.bool)
    mask[:, :8, :8] = False
    mask[:, :8, 8] = False  # one more column: the 1/8 cell (0, 1) keeps valid pixels, so it stays in
    assert not mask_at_scale(mask, 8)[0, 0, 0] and mask_at_scale(mask, 8)[0, 0, 1]
    cfg = LossConfig(clip_fraction=0.0)
    with_mask = rmsr_loss(ds, dt, ps, pt, mask_t=mask, cfg=cfg).loss.item()
    without = rmsr_loss(ds, dt, ps, pt, cfg=cfg).loss.item()
    # Without the mask the distractor takes half the probability: about log 2 at every scale.
    assert without - with_mask == pytest.approx(math.log(2) * sum(1 / n for n in SCALES), rel=0.05)
    # A target point outside the mask is excluded (and the loss is a graph-connected zero).
    out = rmsr_loss(ds, dt, ps, torch.tensor([[[0.0, 0.0]]]), mask_t=mask, cfg=cfg)
    assert not out.valid.any() and out.loss.item() == 0.0
    leaf = {n: v.clone().requires_grad_() for n, v in ds.items()}
    empty = rmsr_loss(leaf, dt, ps, torch.tensor([[[0.0, 0.0]]]), mask_t=mask, cfg=cfg)
    empty.loss.backward()  # a batch without a usable point still back-propagates (zeros)
    assert all(float(leaf[n].grad.abs().sum()) == 0.0 for n in SCALES)


def test_padding_invariance_and_nan_padding():
    b, k = 2, 3
    ds = {n: v.requires_grad_() for n, v in _maps(b, 8, 10).items()}
    dt = _maps(b, 8, 11)
    ps, pt = _points(b, k, 12)
    mask = _circle_mask(b)
    ref = rmsr_loss(ds, dt, ps, pt, torch.ones(b, k, dtype=torch.bool), mask_t=mask)
    pad = 7
    ps_p = torch.cat([ps, torch.full((b, pad, 2), float("nan"))], 1)
    pt_p = torch.cat([pt, torch.rand(b, pad, 2) * 30], 1)
    valid = torch.cat([torch.ones(b, k), torch.zeros(b, pad)], 1).bool()
    out = rmsr_loss(ds, dt, ps_p, pt_p, valid, mask_t=mask)
    assert out.loss.item() == pytest.approx(ref.loss.item(), rel=1e-6)
    torch.testing.assert_close(out.per_point[:, :k], ref.per_point)
    assert (out.per_point[:, k:] == 0).all()
    out.loss.backward()
    assert all(torch.isfinite(ds[n].grad).all() and ds[n].grad.abs().sum() > 0 for n in SCALES)


def test_source_descriptors_sampled_beforehand_give_the_same_loss_and_gradients():
    # The model's training path hands the loss the source's scale-1 descriptors already sampled at
    # pts_s; padding points (NaN) may hold any finite value there.
    b, k = 2, 6
    ps, pt = _points(b, k, 20)
    ps[0, 5] = float("nan")
    valid = torch.ones(b, k, dtype=torch.bool)
    valid[0, 5] = False
    mask = _circle_mask(b)
    runs = []
    for presampled in (False, True):
        ds = {n: v.requires_grad_() for n, v in _maps(b, 8, 21).items()}
        dt = _maps(b, 8, 22)
        src = dict(ds)
        if presampled:
            src[1] = sample_descriptors(ds[1], torch.nan_to_num(ps, nan=0.0), 1)
        out = rmsr_loss(src, dt, ps, pt, valid, mask_t=mask)
        out.loss.backward()
        runs.append((out, ds[1].grad))
    (dense, g_dense), (pre, g_pre) = runs
    assert pre.loss.item() == dense.loss.item() and torch.equal(pre.kept, dense.kept)
    torch.testing.assert_close(g_pre, g_dense, rtol=0, atol=0)
    assert float(g_dense.abs().sum()) > 0
    with pytest.raises(ValueError, match=r"expected \(B, K, C\)"):
        rmsr_loss({**_maps(b, 8, 21), 1: torch.zeros(b, k + 1, 8)}, dt, ps, pt, valid)


def test_perfect_descriptor_gives_near_zero_loss():
    # One-hot descriptors: each target cell at each scale has its own channel; the source map holds
    # the true cell's one-hot everywhere, so the response is sigma at the true cell and 0 elsewhere.
    b, c = 2, H * W
    dt = {}
    for n in SCALES:
        hn, wn = H // n, W // n
        eye = torch.eye(c)[: hn * wn].T.reshape(c, hn, wn)
        dt[n] = eye[None].expand(b, c, hn, wn).contiguous()
    pt = torch.tensor([[[5.0, 20.0]], [[30.2, 1.7]]])
    ps = torch.tensor([[[12.0, 12.0]], [[3.0, 29.0]]])
    ds = {}
    for n in SCALES:
        hn, wn = H // n, W // n
        col, row = cell_index(pt, n, hn, wn)
        onehot = torch.stack([dt[n][i, :, row[i, 0], col[i, 0]] for i in range(b)])
        ds[n] = onehot[:, :, None, None].expand(b, c, hn, wn).contiguous()
    out = rmsr_loss(ds, dt, ps, pt, cfg=LossConfig(clip_fraction=0.0))
    # Exactly log(1 + (N_n - 1) e^-sigma) per scale: about 2e-6 at full resolution (float32 resolves
    # logits near 20 to about 2e-6).
    expect = sum((1 / n) * math.log1p((H // n * W // n - 1) * math.exp(-20.0)) for n in SCALES)
    assert out.loss.item() == pytest.approx(expect, abs=5e-6)
    assert out.loss.item() < 1e-5
    # A random descriptor is far from zero (about log(N) at each scale).
    rnd = rmsr_loss(_maps(b, 16, 13), _maps(b, 16, 14), ps, pt, cfg=LossConfig(clip_fraction=0.0))
    assert rnd.loss.item() > 3.0


def test_with_tiny_model_backward():
    torch.manual_seed(0)
    model = build_model("tiny").train()
    g = torch.Generator().manual_seed(15)
    s, t = torch.rand(2, 3, 64, 64, generator=g), torch.rand(2, 3, 64, 64, generator=g)
    ds, dt = model(s, t)
    ps, pt = torch.rand(2, 10, 2, generator=g) * 63, torch.rand(2, 10, 2, generator=g) * 63
    mask = torch.ones(2, 64, 64, dtype=torch.bool)
    out = rmsr_loss(ds, dt, ps, pt, torch.ones(2, 10, dtype=torch.bool), mask_t=mask)
    assert torch.isfinite(out.loss) and out.loss.item() > 0
    assert set(out.per_scale) == set(SCALES)
    out.loss.backward()
    assert model.decoder.head_pre.weight.grad.abs().sum() > 0


def test_bad_inputs():
    ds, dt = _maps(1, 4, 16), _maps(1, 4, 17)
    ps, pt = _points(1, 3, 18)
    with pytest.raises(ValueError, match="mask_t"):
        rmsr_loss(ds, dt, ps, pt, mask_t=torch.ones(1, 16, 16, dtype=torch.bool))
    with pytest.raises(ValueError, match="missing for scales"):
        rmsr_loss({1: ds[1]}, dt, ps, pt)
    with pytest.raises(InputError, match="clip_fraction"):
        LossConfig(clip_fraction=1.0)


def test_channels_last_maps_give_the_same_loss_and_gradients_in_their_layout():
    # The decoder's maps are channels-last (Reassemble's tokens); the loss then takes the POI product
    # in that layout (matcher.loss._PoiChannelsLast), and the maps' gradients must come back in it.
    b, k = 2, 9
    ds, dt = _maps(b, 16, 11), _maps(b, 16, 12)
    ps, pt = _points(b, k, 13)
    valid = torch.ones(b, k, dtype=torch.bool)
    valid[1, -2:] = False
    mask = _circle_mask(b)
    runs = []
    for layout in (torch.contiguous_format, torch.channels_last):
        s = {n: m.detach().contiguous(memory_format=layout).requires_grad_() for n, m in ds.items()}
        t = {n: m.detach().contiguous(memory_format=layout).requires_grad_() for n, m in dt.items()}
        out = rmsr_loss(s, t, ps, pt, valid, mask_t=mask)
        out.loss.backward()
        runs.append((out, s, t))
    (ref, s_ref, t_ref), (new, s_new, t_new) = runs
    assert torch.equal(new.kept, ref.kept)
    torch.testing.assert_close(new.per_point, ref.per_point, rtol=1e-6, atol=1e-6)
    for n in SCALES:
        assert t_new[n].grad.is_contiguous(memory_format=torch.channels_last) or t_new[n].shape[-1] == 1
        torch.testing.assert_close(t_new[n].grad, t_ref[n].grad, rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(s_new[n].grad, s_ref[n].grad, rtol=1e-5, atol=1e-7)
        assert float(t_ref[n].grad.abs().max()) > 0
