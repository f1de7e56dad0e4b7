"""It learns: the tiny EndoMatcher, trained for a few dozen CPU steps on synthetic pairs made from 8
real bladder frames, matches far better on pairs made from 3 other frames it never saw.

Measured here (torch 2.14.1 CPU, 1 thread, seed 0): held-out PCK@5 / PCK@10 of the identity
matcher (x_t = x_s: "nothing moved") 6.0 / 26.0 %, at initialisation 33.8 / 51.2 %, after 3 epochs
of 16 steps (batch 4, 128 px) 54.2 / 79.3 % (2026-12-16; 7.2 / 26.3, 31.0 / 51.2, 53.3 / 77.8 on the
session-1 code: the held-out pairs differ since, the identity row moved too); about 100 s on 2
busy shared cores, 268 s under heavy load. The bar is the identity row, as a matcher is only
useful where it beats doing nothing; the test asks for +15 points of PCK@10 over the identity and
over the initial weights (which score above the identity here), leaving about 11 points of slack
over the stricter of the two.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from heldout import fmt, model_and_identity_pck

from endomix.labels.synthetic import SyntheticConfig, build_synthetic
from matcher.train import RunOptions, Trainer, build_stage_data, load_train_config, validate

RECIPE = """
seed = 0
tensorboard = false
[model]
preset = "tiny"
img_size = 128
[data]
corr_per_pair = 10
val_corr_per_pair = 50
[[stages]]
name = "synthetic"
label_types = ["synthetic"]
epochs = 3
batch_size = 4
lr = 1e-3
mgda = false
max_steps_per_epoch = 0
val_fraction = 0.0
"""
MARGIN = 15.0


@pytest.mark.slow
def test_tiny_model_learns_to_match_held_out_frames(tmp_path: Path, bladder_frames):
    assert len(bladder_frames) == 11
    train_frames, held_out = bladder_frames[:8], bladder_frames[8:]
    build_synthetic(
        train_frames, tmp_path / "train", SyntheticConfig(size=128, pairs_per_image=8, corr_per_pair=300)
    )
    build_synthetic(
        held_out, tmp_path / "val", SyntheticConfig(size=128, pairs_per_image=4, corr_per_pair=300, seed=1)
    )
    (tmp_path / "r.toml").write_text(RECIPE)
    cfg = load_train_config(tmp_path / "r.toml")
    opts = RunOptions(device="cpu", val_data=(tmp_path / "val",))
    trainer = Trainer(cfg, [tmp_path / "train"], tmp_path / "run", opts)
    data = build_stage_data(cfg, cfg.stages[0], trainer.data, trainer.dist, opts.val_data)
    assert len(data.val) == 12 and len(data.train) == 64
    before = validate(trainer.model, data.val_loader, data.domain_names, trainer.dist)["mean"]
    _, identity = model_and_identity_pck(trainer.model, data.val_loader, (5.0, 10.0))
    result = trainer.run()
    after = result.epochs[-1]
    print(
        f"held-out PCK@5 / PCK@10: identity {fmt(identity)}, initialisation {before['pck@5']:.1f} / "
        f"{before['pck@10']:.1f}, trained {after['pck@5']:.1f} / {after['pck@10']:.1f}"
    )
    assert before["points"] == 600
    # The bar is the trivial matcher that predicts no motion; the initial weights must be beaten too.
    assert after["pck@10"] >= identity["pck@10"] + MARGIN
    assert after["pck@5"] > identity["pck@5"]
    assert after["pck@10"] >= before["pck@10"] + MARGIN
    assert after["pck@5"] > before["pck@5"]
    assert (tmp_path / "run" / "best.pt").is_file()
