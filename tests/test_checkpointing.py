"""Memory options of training: activation checkpointing (ViT blocks, decoder) and gradient
accumulation give the gradients of the plain step, with and without MGDA, and the recipe switches
them on (``checkpointing = true``, a stage's ``accumulate``)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from torch.utils.data import default_collate

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.labels.synthetic import SyntheticConfig, build_synthetic
from endomix.shards import ShardDataset
from matcher.checkpoint import load_checkpoint
from matcher.loss import LossConfig, rmsr_loss
from matcher.model import PRESETS, build_model
from matcher.train import (
    DistContext,
    MGDAState,
    RunOptions,
    StageConfig,
    StepContext,
    Trainer,
    build_optimizer,
    build_scheduler,
    load_train_config,
    train,
    train_step,
)
from matcher.train.config import resume_view
from matcher.train.dataset import PairDataset

REPO = Path(__file__).resolve().parents[1]
TINY64 = dataclasses.replace(PRESETS["tiny"], img_size=64)


@pytest.fixture(scope="module")
def two_domains(tmp_path_factory, bladder_frames) -> list[Path]:
    """Two small synthetic datasets (domains dA and dB) from real bladder frames, 64 px."""
    root = tmp_path_factory.mktemp("two")
    for name, frames, seed in (("dA", bladder_frames[:2], 0), ("dB", bladder_frames[2:4], 1)):
        build_synthetic(frames, root / name,
                        SyntheticConfig(size=64, pairs_per_image=3, corr_per_pair=100, seed=seed, domain=name))
    return [root / "dA", root / "dB"]


@pytest.fixture(scope="module")
def batch4(two_domains):
    """4 pairs of alternating domains, 10 points each (real frames, their FOV masks). Alternating, so
    that each micro-batch of 2 holds both domains and clipping within it would differ from the batch's."""
    ds = PairDataset(ShardDataset([str(p) for p in two_domains]), 64, corr_per_pair=10, augment=None, seed=0)
    a, b = ((ds.domain_index == d).nonzero()[0][:2] for d in (0, 1))
    idx = [int(a[0]), int(b[0]), int(a[1]), int(b[1])]
    return default_collate([ds[i] for i in idx])


def _grads(model) -> dict[str, torch.Tensor]:
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def _assert_same_grads(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], rel: float) -> None:
    assert a.keys() == b.keys() and len(a) > 100
    for n in a:
        scale = float(a[n].abs().max())
        assert float((a[n] - b[n]).abs().max()) <= rel * scale + 1e-12, n
    assert any(float(g.abs().max()) > 0 for g in a.values())


def _loss_grads(batch, checkpointing: bool, bf16: bool = False, dropout: float = 0.0, sampled: bool = False):
    """Every parameter's gradient of the RMSR loss of ``batch`` (seeded model), and how often the
    first ViT block and the full-resolution head ran their forward (``sampled``: the training path,
    the source's full-resolution head only where the loss samples it; the target's head counted)."""
    model = build_model(TINY64, seed=0)
    model.set_checkpointing(checkpointing)
    if dropout:  # randomness inside the checkpointed segments: the recomputation must draw the same
        for m in model.modules():
            if isinstance(m, torch.nn.Dropout):
                m.p = dropout
    calls = {"block": 0, "head": 0}
    model.encoder.vit.blocks[0].register_forward_pre_hook(lambda *_: calls.__setitem__("block", calls["block"] + 1))
    model.decoder.head_post[0].register_forward_pre_hook(lambda *_: calls.__setitem__("head", calls["head"] + 1))
    model.train()
    torch.manual_seed(3)
    d_s, d_t = model(batch["image_s"], batch["image_t"], amp_dtype=torch.bfloat16 if bf16 else None,
                     pts_s=batch["pts_s"] if sampled else None)
    out = rmsr_loss(d_s, d_t, batch["pts_s"], batch["pts_t"], valid=batch["valid"], mask_t=batch["mask_t"],
                    mask_s=batch["mask_s"])
    out.loss.backward()
    return _grads(model), calls, float(out.loss.detach())


@pytest.mark.parametrize("case", ["fp32", "bf16", "dropout", "sampled-source"])
def test_checkpointing_gives_the_same_gradients(batch4, case):
    batch = {k: v[:2] for k, v in batch4.items()}
    kw = {"bf16": case == "bf16", "dropout": 0.3 if case == "dropout" else 0.0, "sampled": case == "sampled-source"}
    plain, calls_plain, loss_plain = _loss_grads(batch, False, **kw)
    ckpt, calls_ckpt, loss_ckpt = _loss_grads(batch, True, **kw)
    assert loss_ckpt == loss_plain
    _assert_same_grads(plain, ckpt, rel=1e-5)
    # The segments really were recomputed in the backward pass (and only then).
    assert calls_plain == {"block": 1, "head": 1} and calls_ckpt == {"block": 2, "head": 2}
    if case == "dropout":  # the dropout masks did change the result: the test above had randomness to replay
        other, _, _ = _loss_grads(batch, False)
        assert any(not torch.allclose(other[n], plain[n]) for n in plain)


def test_checkpointing_is_off_in_eval_and_without_gradients(batch4):
    model = build_model(TINY64, seed=0)
    model.set_checkpointing(True)
    assert model.checkpointing
    plain = build_model(TINY64, seed=0)
    calls = []
    model.encoder.vit.blocks[0].register_forward_pre_hook(lambda *_: calls.append(1))
    with torch.no_grad():
        a = model(batch4["image_s"], batch4["image_t"])
        b = plain(batch4["image_s"], batch4["image_t"])
    assert all(torch.equal(a[0][n], b[0][n]) for n in a[0]) and len(calls) == 1
    model.eval()
    d = model(batch4["image_s"], batch4["image_t"], scales=(8,))
    d[0][8].sum().backward()
    assert len(calls) == 2  # eval: one forward, nothing recomputed in the backward pass
    model.set_checkpointing(False)
    assert not model.checkpointing and not model.decoder.checkpointing


def _step(batch, accumulate: int, mgda: bool, checkpointing: bool = False, clip: float = 0.2, reuse: bool = False):
    """One train step on ``batch`` from a seeded tiny model (``reuse``: with MGDA weights from an earlier
    solve, 0.3 and 0.7); its result and gradients."""
    model = build_model(TINY64, seed=0)
    model.set_checkpointing(checkpointing)
    stage = StageConfig(name="s", epochs=1, batch_size=4, lr=1e-3, mgda=mgda, mgda_every=2, accumulate=accumulate)
    opt = build_optimizer(model, stage)
    ctx = StepContext(model=model, ddp=None, optimizer=opt, scheduler=build_scheduler(opt, stage, 10), stage=stage,
                      loss_cfg=LossConfig(clip_fraction=clip), n_domains=2, dist=DistContext())
    state = MGDAState.fresh(2)
    if reuse:
        state.weights = torch.tensor([0.3, 0.7], dtype=torch.float64)
    torch.manual_seed(0)
    res = train_step(ctx, batch, state, step_in_stage=1 if reuse else 0)
    return res, _grads(model)


@pytest.mark.parametrize(
    ("mgda", "clip", "reuse"),
    [(False, 0.2, False), (False, 0.0, False), (True, 0.2, False), (True, 0.2, True)],
    ids=["plain", "plain-no-clip", "mgda-solve", "mgda-reuse"],
)
def test_accumulation_2x2_equals_batch_4(batch4, mgda, clip, reuse):
    one, g_one = _step(batch4, 1, mgda, clip=clip, reuse=reuse)
    two, g_two = _step(batch4, 2, mgda, clip=clip, reuse=reuse)
    assert two.points == one.points == (32 if clip else 40)  # the clipping kept the batch's own points
    assert two.mgda_solved == one.mgda_solved == (mgda and not reuse)
    assert two.loss == pytest.approx(one.loss, rel=1e-5)
    assert two.task_losses == pytest.approx(one.task_losses, rel=1e-5)
    assert two.weights == pytest.approx(one.weights, abs=1e-5)
    if mgda:
        assert set(one.weights) == {0, 1} and 0 < one.weights[0] < 1
        assert not reuse or one.weights == pytest.approx({0: 0.3, 1: 0.7})
    _assert_same_grads(g_one, g_two, rel=1e-4)


def test_accumulation_with_checkpointing_and_uneven_micro_batches(batch4):
    one, g_one = _step(batch4, 1, True)
    three, g_three = _step(batch4, 3, True, checkpointing=True)  # micro-batches of 1, 2 and 1 pairs
    assert three.points == one.points and three.weights == pytest.approx(one.weights, abs=1e-5)
    _assert_same_grads(g_one, g_three, rel=1e-4)


RECIPE = """
seed = 0
log_every = 1
tensorboard = false
{top}
[model]
preset = "tiny"
img_size = 64
[data]
corr_per_pair = 6
[[stages]]
name = "first"
epochs = 1
batch_size = 4
lr = 1e-3
mgda = true
max_steps_per_epoch = 2
val_fraction = 0.0
{stage}
"""


def _recipe(tmp_path: Path, top: str = "", stage: str = "", name: str = "r.toml") -> Path:
    p = tmp_path / name
    p.write_text(RECIPE.format(top=top, stage=stage))
    return p


def test_recipe_fields_load_validate_and_reach_the_model(tmp_path, two_domains):
    plain = load_train_config(_recipe(tmp_path))
    assert plain.checkpointing is False and plain.stages[0].accumulate == 1
    cfg = load_train_config(_recipe(tmp_path, "checkpointing = true", "accumulate = 2", name="m.toml"))
    assert cfg.checkpointing is True and cfg.stages[0].accumulate == 2
    for bad in ("accumulate = 0", "accumulate = 5"):
        with pytest.raises(InputError, match=r"accumulate .* must be in \[1, batch_size=4\], got"):
            load_train_config(_recipe(tmp_path, stage=bad, name="bad.toml"))
    with pytest.raises(InputError, match="stages.accumulate' must be an integer"):
        load_train_config(_recipe(tmp_path, stage="accumulate = true", name="bad.toml"))
    with pytest.raises(InputError, match="checkpointing"):
        load_train_config(_recipe(tmp_path, 'checkpointing = "yes"', name="bad.toml"))
    # The 24 GB recipe is the paper's, with only the memory keys changed.
    paper, b24 = (load_train_config(REPO / "pipelines" / f"train_{n}.toml") for n in ("paper", "base_24gb"))
    assert (b24.model.preset, b24.input_size, b24.checkpointing) == ("base", 384, True)
    assert [(st.batch_size, st.accumulate) for st in b24.stages] == [(16, 4), (16, 4)]
    assert resume_view(to_dict(b24)) == resume_view(to_dict(paper)) and to_dict(b24) != to_dict(paper)
    trainer = Trainer(cfg, two_domains, tmp_path / "t", RunOptions(device="cpu"))
    assert trainer.model.checkpointing and trainer.model.decoder.checkpointing
    assert not Trainer(plain, two_domains, tmp_path / "p", RunOptions(device="cpu")).model.checkpointing
    # --resume ignores the memory keys: a plain run continues with both switched on, and its step runs
    # 2 gradient-free forward passes (the batch's clipping), 2 micro-batch ones and their 2 recomputations.
    train(plain, two_domains, tmp_path / "c", RunOptions(device="cpu", max_steps=1))
    model = build_model(TINY64)
    calls = []
    model.encoder.vit.blocks[0].register_forward_pre_hook(lambda *_: calls.append(1))
    assert train(cfg, two_domains, tmp_path / "c", RunOptions(device="cpu", resume=True), model=model).global_step == 2
    assert model.checkpointing and len(calls) == 6
    # A checkpoint from before the keys existed compares equal to the recipe with them.
    saved = json.loads(load_checkpoint(tmp_path / "c" / "last.pt")["config"])
    assert saved["checkpointing"] is True and saved["stages"][0]["accumulate"] == 2
    older = {k: v for k, v in saved.items() if k != "checkpointing"}
    older["stages"] = [{k: v for k, v in st.items() if k != "accumulate"} for st in saved["stages"]]
    assert resume_view(older) == resume_view(saved) and resume_view(older | {"seed": 1}) != resume_view(saved)
