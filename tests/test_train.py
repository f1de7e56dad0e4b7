"""The trainer: recipes, schedule, PCK, the MGDA step, exact resume, stages and checkpoints, the CLI,
and two-process DDP on gloo."""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.utils.data import default_collate
from typer.testing import CliRunner

from endomix.errors import InputError
from endomix.labels.synthetic import SyntheticConfig, build_synthetic
from endomix.shards import ShardDataset
from matcher.checkpoint import load_checkpoint
from matcher.loss import LossConfig, rmsr_loss
from matcher.metrics import PCKAccumulator, pck, point_errors, predict_targets
from matcher.mgda import mgda_weights, task_gradients
from matcher.model import PRESETS, build_model
from matcher.train import (
    DistContext,
    MGDAState,
    PairDataset,
    RunOptions,
    StageConfig,
    StepContext,
    Trainer,
    build_optimizer,
    build_scheduler,
    load_model_from_checkpoint,
    load_train_config,
    lr_factor,
    train,
    train_step,
    trainable_parameters,
)
from matcher.train.history import HISTORY_NAME, append_history, read_history
from matcher.train.step import _task_grads_by_domain

REPO = Path(__file__).resolve().parents[1]

RECIPE = """
seed = 0
log_every = 1
tensorboard = {tb}
[model]
preset = "tiny"
img_size = 64
[data]
corr_per_pair = 6
val_corr_per_pair = 20
[[stages]]
name = "first"
epochs = 2
batch_size = 4
lr = 1e-3
mgda = true
mgda_every = 2
max_steps_per_epoch = 2
val_fraction = 0.0
{extra}
"""


def _recipe(tmp_path: Path, extra: str = "", tb: bool = False, name: str = "r.toml") -> Path:
    p = tmp_path / name
    p.write_text(RECIPE.format(extra=extra, tb="true" if tb else "false"))
    return p


@pytest.fixture(scope="module")
def two_domains(tmp_path_factory, bladder_frames) -> list[Path]:
    """Two small synthetic datasets (domains dA and dB) from real bladder frames, 64 px."""
    root = tmp_path_factory.mktemp("two")
    out = []
    for name, frames, seed in (("dA", bladder_frames[:2], 0), ("dB", bladder_frames[2:4], 1)):
        build_synthetic(
            frames,
            root / name,
            SyntheticConfig(size=64, pairs_per_image=3, corr_per_pair=100, seed=seed, domain=name),
        )
        out.append(root / name)
    return out


def test_recipes_hold_the_paper_schedule(tmp_path):
    cfg = load_train_config(REPO / "pipelines" / "train_paper.toml")
    syn, real = cfg.stages
    assert (cfg.model.preset, cfg.input_size, cfg.data.corr_per_pair) == ("base", 384, 10)
    assert (cfg.loss.sigma, cfg.loss.clip_fraction, cfg.loss.scales) == (20.0, 0.2, (1, 2, 4, 8))
    assert (syn.label_types, syn.epochs, syn.batch_size, syn.lr) == (("synthetic",), 10, 16, 5e-6)
    assert (real.label_types, real.epochs, real.schedule, real.warmup_epochs) == (
        ("sfm", "depth"),
        30,
        "cosine",
        5.0,
    )
    assert real.freeze_backbone and not syn.freeze_backbone and syn.mgda and real.mgda
    assert (cfg.data.augment.brightness, cfg.data.augment.contrast) == (0.2, 0.3)
    demo = load_train_config(REPO / "pipelines" / "train_demo.toml")
    assert demo.model.preset == "tiny" and demo.input_size == 128 and demo.stages[0].batch_size == 4
    with pytest.raises(InputError, match="unknown config key 'stages.lrate'"):
        load_train_config(_recipe(tmp_path, "lrate = 3"))
    with pytest.raises(InputError, match="multiple of 32"):
        load_train_config(_recipe(tmp_path), {"data.size": 100})


def test_lr_schedule_warmup_and_cosine():
    st = StageConfig(name="s", epochs=10, warmup_epochs=2, schedule="cosine", lr=1.0)
    spe = 5
    f = [lr_factor(s, st, spe) for s in range(50)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)  # linear warm-up over 10 steps
    assert f[10] == pytest.approx(1.0) and f[30] == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.5)))
    assert f[49] < 0.01 and all(a >= b for a, b in zip(f[10:], f[11:], strict=False))
    const = StageConfig(name="c", epochs=3, lr=1.0)
    assert {lr_factor(s, const, 4) for s in range(12)} == {1.0}
    model = torch.nn.Linear(2, 2)
    opt = build_optimizer(model, st)
    sch = build_scheduler(opt, st, spe)
    assert opt.param_groups[0]["lr"] == pytest.approx(0.1)
    assert [g["weight_decay"] for g in opt.param_groups] == [0.01, 0.0]  # no decay on the bias
    opt.step()
    sch.step()
    assert opt.param_groups[0]["lr"] == pytest.approx(0.2)


def test_pck_from_descriptors():
    # One-hot "position" descriptors: the argmax finds every point exactly; a shifted target map
    # moves every prediction by the shift.
    h = w = 8
    desc = torch.eye(h * w).reshape(h * w, h, w)[None]  # (1, 64, 8, 8)
    pts = torch.tensor([[[1.0, 2.0], [7.0, 7.0], [3.0, 0.0]]])
    pred = predict_targets(desc, desc, pts)
    assert torch.equal(pred, pts)
    shifted = torch.roll(desc, shifts=2, dims=3)  # target content 2 px to the right
    err = point_errors(predict_targets(desc, shifted, pts), pts)
    assert torch.allclose(err[0, :1], torch.tensor([2.0]))
    mask = torch.ones(1, h, w, dtype=torch.bool)
    mask[0, 2, 3] = False  # the true target of the first point is masked out: prediction elsewhere
    assert not torch.equal(predict_targets(desc, shifted, pts, mask)[0, 0], torch.tensor([3.0, 2.0]))
    valid = torch.tensor([[True, True, False]])
    assert pck(torch.tensor([[4.0, 12.0, 0.0]]), valid) == {"pck@5": 0.5, "pck@10": 0.5, "pck@20": 1.0}
    acc = PCKAccumulator(["a", "b"])
    acc.add(
        torch.tensor([[1.0, 30.0], [6.0, 6.0]]),
        torch.tensor([[True, True], [True, False]]),
        torch.tensor([0, 1]),
    )
    s = acc.summary()
    assert s["a"]["pck@5"] == 50.0 and s["b"]["pck@10"] == 100.0 and s["b"]["points"] == 1
    assert s["mean"]["pck@10"] == pytest.approx(75.0)


def _batch(two_domains, n_per=2):
    shards = ShardDataset([str(p) for p in two_domains])
    ds = PairDataset(shards, 64, corr_per_pair=6, augment=None, seed=0)
    idx = [int(i) for d in (0, 1) for i in (ds.domain_index == d).nonzero()[0][:n_per]]
    return default_collate([ds[i] for i in idx])


def test_mgda_step_uses_the_weighted_task_gradients(two_domains):
    torch.manual_seed(0)
    model = build_model(dataclasses.replace(PRESETS["tiny"], img_size=64))
    before = copy.deepcopy(model)
    stage = StageConfig(name="s", epochs=1, lr=1e-3, mgda=True, mgda_every=2)
    opt = build_optimizer(model, stage)
    ctx = StepContext(
        model=model,
        ddp=None,
        optimizer=opt,
        scheduler=build_scheduler(opt, stage, 10),
        stage=stage,
        loss_cfg=LossConfig(),
        n_domains=2,
        dist=DistContext(),
    )
    batch = _batch(two_domains)
    state = MGDAState.fresh(2)
    res = train_step(ctx, batch, state, step_in_stage=0)
    assert res.mgda_solved and set(res.weights) == {0, 1}
    assert sum(res.weights.values()) == pytest.approx(1.0)
    # The same from scratch: per-domain losses, their gradients, the min-norm weights.
    d_s, d_t = before(batch["image_s"], batch["image_t"])
    out = rmsr_loss(
        d_s,
        d_t,
        batch["pts_s"],
        batch["pts_t"],
        valid=batch["valid"],
        mask_t=batch["mask_t"],
        mask_s=batch["mask_s"],
        groups=batch["domain"],
        n_groups=2,
    )
    params = list(before.parameters())
    grads = [
        torch.cat(
            [
                (g if g is not None else torch.zeros_like(p)).flatten()
                for g, p in zip(
                    torch.autograd.grad(out.per_group[d], params, retain_graph=True, allow_unused=True),
                    params,
                    strict=False,
                )
            ]
        )
        for d in (0, 1)
    ]
    w = mgda_weights(grads, losses=out.per_group.detach(), normalization="loss+")
    assert [res.weights[0], res.weights[1]] == pytest.approx(w.tolist(), abs=1e-4)
    assert res.task_losses[1] == pytest.approx(float(out.per_group[1].detach()), rel=1e-5)
    got = torch.cat([p.grad.flatten() for p in model.parameters()])
    want = w[0] * grads[0] + w[1] * grads[1]
    assert torch.allclose(got, want, atol=1e-5 * float(want.abs().max()))
    # In between solves the last weights are reused; a one-domain batch trains with weight 1.
    res2 = train_step(ctx, batch, state, step_in_stage=1)
    assert not res2.mgda_solved and res2.weights == pytest.approx(res.weights, abs=1e-6)
    one = {k: (v[:2] if not isinstance(v, list) else v[:2]) for k, v in batch.items()}
    res3 = train_step(ctx, one, state, step_in_stage=2)
    assert res3.weights == {0: 1.0} and not res3.mgda_solved


def _one_pass_task_grads(model, batch, n_domains, loss_cfg):
    """An MGDA solve's per-task gradients as the trainer took them before issue 21: one forward pass
    of the whole batch, one backward pass per domain through it. Returns (tasks, gradients, losses)."""
    d_s, d_t = model(batch["image_s"], batch["image_t"])
    out = rmsr_loss(d_s, d_t, batch["pts_s"], batch["pts_t"], valid=batch["valid"], mask_t=batch["mask_t"],
                    mask_s=batch["mask_s"], cfg=loss_cfg, groups=batch["domain"], n_groups=n_domains)
    kept, dom = out.kept.float(), batch["domain"].long()
    s = torch.zeros(n_domains).index_add(0, dom, (out.per_point * kept).sum(1))
    n = torch.zeros(n_domains).index_add(0, dom, kept.sum(1))
    tasks = [t for t in range(n_domains) if n[t] > 0]
    grads = task_gradients([s[t] / n[t] for t in tasks], trainable_parameters(model))
    return tasks, grads, (s / n.clamp(min=1.0))[tasks].detach()


@pytest.mark.parametrize(
    ("labels", "accumulate"),
    [((0, 1, 2, 3), 1), ((0, 1, 0, 2), 1), ((2, 0, 2, 2), 2)],
    ids=["four-domains", "three-domains", "a-domain-split-in-micro-batches"],
)
def test_mgda_solve_by_domain_equals_one_pass_with_a_backward_per_domain(two_domains, labels, accumulate):
    # Relabelled samples: the domain index is only a grouping to the model and the loss.
    batch = {**_batch(two_domains), "domain": torch.tensor(labels)}
    n_domains = max(labels) + 1
    loss_cfg = LossConfig(clip_fraction=0.2)
    stage = StageConfig(name="s", epochs=1, batch_size=4, lr=1e-3, mgda=True, mgda_every=2, accumulate=accumulate)
    model = build_model(dataclasses.replace(PRESETS["tiny"], img_size=64), seed=0)
    ref = copy.deepcopy(model)
    tasks, want, losses = _one_pass_task_grads(ref, batch, n_domains, loss_cfg)
    assert tasks == sorted(set(labels))
    w_want = mgda_weights(want, losses=losses, normalization=stage.mgda_normalization)
    assert bool((w_want > 0.01).all())  # every task weighs in, so the weights test every gradient

    # SGD with lr 1: the update is minus the gradient, so the new weights show the combined gradient
    # (AdamW's first step would divide near-zero entries by their own noise).
    opt = torch.optim.SGD(model.parameters(), lr=1.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    ctx = StepContext(model=model, ddp=None, optimizer=opt, scheduler=sched, stage=stage, loss_cfg=loss_cfg,
                      n_domains=n_domains, dist=DistContext())
    got, _, _ = _task_grads_by_domain(ctx, batch, batch["domain"].long(), tasks, trainable_parameters(model))
    assert sorted(got) == tasks
    for t, g in zip(tasks, want, strict=True):
        assert float((got[t] - g).abs().max()) <= 1e-5 * float(g.abs().max()), t
    model.zero_grad(set_to_none=True)
    state = MGDAState.fresh(n_domains)
    res = train_step(ctx, batch, state, step_in_stage=0)
    assert res.mgda_solved
    assert res.task_losses == pytest.approx(dict(zip(tasks, losses.tolist(), strict=True)), rel=1e-5)
    assert [res.weights[t] for t in tasks] == pytest.approx(w_want.tolist(), rel=1e-5, abs=1e-6)
    assert state.weights[tasks].tolist() == pytest.approx(w_want.tolist(), rel=1e-5, abs=1e-6)
    pairs = zip(model.parameters(), ref.parameters(), strict=True)
    step = torch.cat([(p.detach() - q.detach()).flatten() for p, q in pairs])
    combined = sum(wi * g for wi, g in zip(w_want.tolist(), want, strict=True))
    assert float((step + combined).abs().max()) <= 1e-5 * float(combined.abs().max())


def test_resume_continues_exactly(tmp_path, two_domains):
    recipe = load_train_config(_recipe(tmp_path))
    straight = train(recipe, two_domains, tmp_path / "a", RunOptions(device="cpu"))
    assert straight.global_step == 4 and not straight.stopped_early
    part = train(recipe, two_domains, tmp_path / "b", RunOptions(device="cpu", max_steps=3))
    assert part.stopped_early and part.global_step == 3
    mid = load_checkpoint(tmp_path / "b" / "last.pt")  # weights_only=True
    assert mid["progress"] == {"stage": 0, "epoch": 1, "batch": 1, "global_step": 3, "best": -1.0}
    with pytest.raises(InputError, match="already holds a run"):
        train(recipe, two_domains, tmp_path / "b", RunOptions(device="cpu"))
    with pytest.raises(InputError, match="recipe differs"):
        train(
            dataclasses.replace(recipe, seed=1),
            two_domains,
            tmp_path / "b",
            RunOptions(device="cpu", resume=True),
        )
    rest = train(recipe, two_domains, tmp_path / "b", RunOptions(device="cpu", resume=True))
    assert rest.global_step == 4
    a = load_checkpoint(tmp_path / "a" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "b" / "last.pt")["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    init = build_model(dataclasses.replace(PRESETS["tiny"], img_size=64)).state_dict()
    assert any(not torch.equal(a[k], init[k]) for k in a)  # it did train
    # The validation curve spans the resume: one line per epoch, the same as the straight run's.
    ha, hb = read_history(tmp_path / "a" / HISTORY_NAME), read_history(tmp_path / "b" / HISTORY_NAME)
    assert [(r["epoch"], r["global_step"]) for r in ha] == [(1, 2), (2, 4)]
    assert hb == ha


def test_history_drops_epochs_the_checkpoint_does_not_hold(tmp_path):
    path = tmp_path / HISTORY_NAME
    for epoch, step, v in ((1, 10, 5.0), (2, 20, 6.0), (3, 30, 7.0)):
        append_history(path, "s", epoch, step, {"mean": {"pck@10": v}})
    # Killed after the line of step 30 but before its checkpoint: the resumed epoch ends at step 30 again.
    append_history(path, "s", 3, 30, {"mean": {"pck@10": 7.5, "pck@5": float("nan")}})
    rows = read_history(path)
    assert [r["global_step"] for r in rows] == [10, 20, 30]
    assert rows[-1]["val"]["mean"] == {"pck@10": 7.5, "pck@5": None}  # NaN is not JSON: null
    append_history(path, "s", 2, 20, None)  # a restart from an older checkpoint drops the later lines
    assert [(r["global_step"], r["val"]) for r in read_history(path)] == [(10, {"mean": {"pck@10": 5.0}}), (20, {})]


def test_two_stages_freeze_validate_and_checkpoint(tmp_path, two_domains):
    extra = """
[[stages]]
name = "second"
domains = ["dB"]
epochs = 1
batch_size = 2
lr = 1e-3
freeze_backbone = true
max_steps_per_epoch = 2
val_fraction = 0.0
"""
    cfg = load_train_config(_recipe(tmp_path, extra, tb=True))
    res = train(
        cfg,
        [two_domains[0], two_domains[1]],
        tmp_path / "run",
        RunOptions(device="cpu", val_data=(two_domains[1],)),
    )
    assert [r["stage"] for r in res.epochs] == ["first", "first", "second"]
    assert all(0 <= r["pck@10"] <= 100 for r in res.epochs)
    assert res.trainable["second"] < res.parameters == res.trainable["first"]
    files = {p.name for p in (tmp_path / "run").iterdir()}
    assert {"last.pt", "best.pt", "stage-first.pt", "stage-second.pt", "tb"} <= files
    assert any((tmp_path / "run" / "tb").iterdir())
    s1 = load_checkpoint(tmp_path / "run" / "stage-first.pt")["model"]
    s2 = load_checkpoint(tmp_path / "run" / "stage-second.pt")["model"]
    backbone = [k for k in s1 if k.startswith("encoder.vit.patch_embed.backbone.")]
    assert backbone and all(torch.equal(s1[k], s2[k]) for k in backbone)
    assert any(not torch.equal(s1[k], s2[k]) for k in s1 if k.startswith("decoder."))
    model, state = load_model_from_checkpoint(tmp_path / "run" / "best.pt")
    assert not model.training and state["stage_name"] == "second" and model.cfg.img_size == 64


def test_stage_line_names_the_training_domains_not_the_validation_ones(tmp_path, two_domains, caplog):
    # trained on dA, validated on dB: the run indexes both domains, its training pairs are dA's alone
    cfg = load_train_config(_recipe(tmp_path))
    with caplog.at_level(logging.INFO, logger="matcher.train.loop"):
        train(cfg, [two_domains[0]], tmp_path / "run", RunOptions(device="cpu", val_data=(two_domains[1],),
                                                                   max_steps=1))
    lines = [r.getMessage() for r in caplog.records if "training pairs (" in r.getMessage()]
    assert lines and all("training pairs (dA)," in line for line in lines), lines


def test_cli_train_prints_parameters_table_and_checkpoints(tmp_path, two_domains):
    from endomix.cli import app

    runner = CliRunner()
    args = [
        "train",
        "--config",
        str(_recipe(tmp_path)),
        "--data",
        str(two_domains[0]),
        str(two_domains[1]),
        "--out",
        str(tmp_path / "run"),
        "--device",
        "cpu",
        "-q",
    ]
    r = runner.invoke(app, args[:-1] + ["--max-steps", "2"])  # not -q: the log lines are shown
    assert r.exit_code == 0, r.output
    assert "parameters" in r.output and "pck@10" in r.output and "last:" in r.output
    assert "continue with --resume" in r.output
    row = next(ln for ln in r.stdout.splitlines() if ln.startswith("first "))
    assert " 1.00e-03 " in row and row.split()[5:8] == ["-", "-", "-"]  # lr readable, no 'nan'
    assert "stage first: no validation pairs, so PCK is '-' (val_fraction is 0 in the recipe)" in r.stdout
    # No TTY here, so no progress bar: a log line every log_every (1) steps instead.
    assert "first epoch 1/2 step 1/2 (global 1): loss " in r.output and "first epoch 1/2 step 2/2" in r.output
    again = runner.invoke(app, args)
    assert again.exit_code == 2 and "pass --resume" in again.output
    done = runner.invoke(app, args + ["--resume"])
    assert done.exit_code == 0, done.output
    assert load_checkpoint(tmp_path / "run" / "last.pt")["progress"]["global_step"] == 4
    bad = runner.invoke(app, ["train", "--config", str(_recipe(tmp_path)), "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "no training data" in bad.output


def test_train_init_starts_a_new_run_from_checkpoint_weights(tmp_path, two_domains):
    from endomix.cli import app

    first = train(load_train_config(_recipe(tmp_path)), two_domains, tmp_path / "a", RunOptions(device="cpu",
                                                                                               max_steps=1))
    ck = tmp_path / "a" / "last.pt"
    trained = load_checkpoint(ck)["model"]
    trainer = Trainer(load_train_config(_recipe(tmp_path)), two_domains, tmp_path / "b",
                      RunOptions(device="cpu", init=ck))
    now = trainer.model.state_dict()
    assert first.global_step == 1 and trainer.progress.global_step == 0
    assert all(torch.equal(now[k], trained[k]) for k in trained)
    with pytest.raises(InputError, match="--init starts a new run"):
        Trainer(load_train_config(_recipe(tmp_path)), two_domains, tmp_path / "c",
                RunOptions(device="cpu", init=ck, resume=True))
    args = ["train", "--config", str(_recipe(tmp_path)), "--data", str(two_domains[0]), "--out",
            str(tmp_path / "d"), "--device", "cpu", "--max-steps", "1", "-q"]
    r = CliRunner().invoke(app, args + ["--init", str(ck)])
    assert r.exit_code == 0, r.output
    assert load_checkpoint(tmp_path / "d" / "last.pt")["progress"]["global_step"] == 1
    r = CliRunner().invoke(app, args[:-3] + ["--init", str(tmp_path / "none.pt")])
    assert r.exit_code == 2 and "not found" in r.output


def test_ddp_two_processes_on_gloo_match_a_single_process(tmp_path, two_domains):
    # Residual clipping acts on each rank's points; without it a DDP step is the single-process step.
    recipe = _recipe(tmp_path, "[loss]\nclip_fraction = 0.0\n")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--standalone",
        "-m",
        "endomix",
        "train",
        "--config",
        str(recipe),
        "--data",
        str(two_domains[0]),
        "--data",
        str(two_domains[1]),
        "--out",
        str(tmp_path / "ddp"),
        "--device",
        "cpu",
        "--max-steps",
        "2",
    ]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # Each rank checks at the end that all ranks hold bitwise-identical parameters (or fails).
    assert "parameters identical on all 2 ranks" in proc.stderr
    files = sorted(p.name for p in (tmp_path / "ddp").iterdir())
    assert "last.pt" in files and not any(f.endswith(".tmp") for f in files)
    ddp = load_checkpoint(tmp_path / "ddp" / "last.pt")
    assert ddp["progress"]["global_step"] == 2
    # Two ranks x 2 pairs see exactly the single-process batches of 4 (one MGDA solve, one reuse):
    # the parameters agree up to float summation order.
    single = train(
        load_train_config(recipe), two_domains, tmp_path / "one", RunOptions(device="cpu", max_steps=2)
    )
    assert single.global_step == 2
    a, b = ddp["model"], load_checkpoint(tmp_path / "one" / "last.pt")["model"]
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    assert worst < 1e-4, worst


def test_non_finite_loss_or_weights_stop_with_one_line_and_keep_the_good_checkpoint(tmp_path, two_domains,
                                                                                   monkeypatch):
    import matcher.train.step as step_mod

    recipe = load_train_config(_recipe(tmp_path))
    train(recipe, two_domains, tmp_path / "run", RunOptions(device="cpu", max_steps=2))
    good = (tmp_path / "run" / "last.pt").read_bytes()
    real = step_mod._forward_loss

    def nan_loss(net, batch, ctx, kept=None):
        out = real(net, batch, ctx, kept=kept)
        out.per_point = out.per_point * float("nan")
        return out

    monkeypatch.setattr(step_mod, "_forward_loss", nan_loss)
    with pytest.raises(InputError, match=r"^training stopped at step 3 \(stage 'first'\): the loss of domain "
                                         r"'d[AB]' is nan \(not finite\); .*last.pt keeps the last good weights"):
        train(recipe, two_domains, tmp_path / "run", RunOptions(device="cpu", resume=True))
    assert (tmp_path / "run" / "last.pt").read_bytes() == good
    # A finite loss with a NaN gradient (d sqrt(x)/dx at 0 is inf, times 0): stopped at the gradient.
    def nan_grad(net, batch, ctx, kept=None):
        out = real(net, batch, ctx, kept=kept)
        out.per_point = out.per_point + torch.sqrt(out.per_point * 0)
        return out

    monkeypatch.setattr(step_mod, "_forward_loss", nan_grad)
    with pytest.raises(InputError, match=r"^training stopped at step 3 .*: the gradient (of domain 'd[AB]' )?is nan"):
        train(recipe, two_domains, tmp_path / "run", RunOptions(device="cpu", resume=True))
    monkeypatch.undo()
    # Finite gradients but weights that overflow (as an absurd lr would): stopped, no checkpoint written.
    monkeypatch.setattr(torch.optim.AdamW, "step", lambda self, *a, **k: [
        p.data.fill_(float("inf")) for g in self.param_groups for p in g["params"]])
    from endomix.cli import app

    res = CliRunner().invoke(app, ["train", "--config", str(_recipe(tmp_path)), "--data", str(two_domains[0]),
                                   "--data", str(two_domains[1]), "--out", str(tmp_path / "huge"), "--device", "cpu",
                                   "-q"])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "training stopped at step 1 (stage 'first'): the weights became inf" in lines[0], \
        res.output
    assert "no checkpoint was written" in lines[0] and not (tmp_path / "huge" / "last.pt").exists()
