"""The fast version of the EndoMix experiment (benchmarks/experiment_data.py, docs/results.md).

One epoch (35 MGDA steps) of the tiny preset on a (b)-like mix, built with the toolkit's own library
calls: synthetic homography pairs from 8 real bladder frames plus exact depth labels of a simulated
colon. Held out: exact depth labels of a simulated bronchus of its own seed at gaps of 6-12 frames,
and synthetic pairs from the 3 other bladder frames. Precision is scored here directly from the
exact labels: the share of labelled source points whose predicted match (heatmap argmax) lies within
3, 5, 10 px (128 px input) of the label, for the model and for the identity matcher (x_t = x_s).

Measured here (torch 2.14.1 CPU, 1 thread, seed 0; 107 s at load 3-6; docs/results.md): on the bronchus, precision
@3/5/10 identity 6.8 / 17.6 / 49.3 %, untrained 8.1 / 14.6 / 30.6 %, after 35 steps 4.3 / 13.4 /
47.2 %; on the bladder pairs identity 2.3 / 7.1 / 25.0 %, untrained 18.3 / 33.2 / 53.3 %, trained
6.2 / 14.7 / 43.4 %. So this short mix training does NOT beat the identity, nor the untrained model
at 3 and 5 px (the issue's goal, not met: docs/results.md says what was tried). What it asserts is
the part that holds: on the held-out scene the coarse precision (10 px) rises by 10 points or more
over the untrained model (+16.6 measured; +11.6 and +24.3 in 24-step runs). SfM labels are left out
of this fast version (a COLMAP build takes minutes); the full experiment has them.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from heldout import fmt, model_and_identity_pck

from endomix.labels.depth import DepthLabelConfig, build_depth
from endomix.labels.synthetic import SyntheticConfig, build_synthetic
from endomix.simulate.api import simulate
from endomix.simulate.config import SimulateConfig
from matcher.train import RunOptions, Trainer, build_stage_data, load_train_config

RECIPE = """
seed = 0
tensorboard = false
[model]
preset = "tiny"
img_size = 128
[data]
corr_per_pair = 10
val_corr_per_pair = 100
[[stages]]
name = "mix"
label_types = ["synthetic", "depth"]
epochs = 1
batch_size = 4
lr = 1e-3
mgda = true
mgda_every = 4
max_steps_per_epoch = {steps}
sampling = "balanced"
val_fraction = 0.0
"""
STEPS = 48  # the epoch cap; the epoch itself has ceil(pairs / 4) = 35 steps
THRESHOLDS = (3.0, 5.0, 10.0)
MARGIN = 10.0  # percentage points of precision@10 over the untrained model


@pytest.mark.slow
def test_mix_training_raises_coarse_precision_on_held_out_scene(tmp_path: Path, bladder_frames):
    for name, scene, seed in (("colon", "colon", 0), ("bronchus9", "bronchus", 9)):
        simulate(tmp_path / name, SimulateConfig(frames=24, size=128, seed=seed, scene=scene, video=False),
                 threads=1)
    build_depth([tmp_path / "colon"], tmp_path / "depth",
                DepthLabelConfig(format="generic", max_gap=12, pair_stride=2, points_per_pair=300,
                                 domain="sim-depth"))
    build_depth([tmp_path / "bronchus9"], tmp_path / "val-sim",
                DepthLabelConfig(format="generic", min_gap=6, max_gap=12, pair_stride=3, points_per_pair=300,
                                 domain="heldout", seed=1))
    build_synthetic(bladder_frames[:8], tmp_path / "syn",
                    SyntheticConfig(size=128, pairs_per_image=4, corr_per_pair=300))
    build_synthetic(bladder_frames[8:], tmp_path / "val-syn",
                    SyntheticConfig(size=128, pairs_per_image=4, corr_per_pair=300, seed=1))
    (tmp_path / "r.toml").write_text(RECIPE.format(steps=STEPS))
    cfg = load_train_config(tmp_path / "r.toml")
    trainer = Trainer(cfg, [tmp_path / "syn", tmp_path / "depth"], tmp_path / "run", RunOptions(device="cpu"))
    stage_data = {v: build_stage_data(cfg, cfg.stages[0], trainer.data, trainer.dist, (tmp_path / v,))
                  for v in ("val-sim", "val-syn")}
    loaders = {v: d.val_loader for v, d in stage_data.items()}
    before = {v: model_and_identity_pck(trainer.model, ld, THRESHOLDS) for v, ld in loaders.items()}
    result = trainer.run()
    after = {v: model_and_identity_pck(trainer.model, ld, THRESHOLDS)[0] for v, ld in loaders.items()}
    for v in loaders:
        print(f"{v}: held-out precision@3/5/10: identity {fmt(before[v][1])}, untrained {fmt(before[v][0])}, "
              f"after {result.global_step} steps {fmt(after[v])}")
    assert result.global_step == min(STEPS, math.ceil(len(stage_data["val-sim"].train) / 4))
    (init, identity), trained = before["val-sim"], after["val-sim"]
    assert identity["pck@10"] > init["pck@10"]  # the held-out scene is one where doing nothing scores
    assert trained["pck@10"] >= init["pck@10"] + MARGIN, (init, trained)
