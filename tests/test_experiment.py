"""The fast version of the EndoMix experiment (benchmarks/experiment_data.py, docs/results.md).

140 MGDA steps of the tiny preset at 64 px (batch 4, lr 5e-4) on a (b)-like mix, built with the
toolkit's own library calls: synthetic homography pairs from 8 real bladder frames plus exact depth
labels of a simulated colon, with the target warp on (``p_warp = 1``: a random shift and zoom of
every target image, labels moved exactly). Held out: synthetic pairs from the 3 other bladder
frames (large motion: the identity matcher fails there) and exact depth labels of a simulated
bronchus of its own seed at gaps of 6-12 frames (smaller motion). Precision is scored directly from
the exact labels: the share of labelled source points whose predicted match (heatmap argmax) lies
within 2, 3, 5 px (64 px input, i.e. 4, 6, 10 px at 128) of the label, for the model and for the
identity matcher (x_t = x_s).

Why the warp: video pairs barely move, and without it the model learns "nothing moved" (84 % of its
predictions at the source position after depth labels alone), and beats the identity on the
held-out scene by less (P@3 33.1 at lr 5e-4, 27.9 at lr 1e-3, identity 24.4; seed 0). Why 64 px
and 140 steps: at 128 px and 35-64 steps the outcome was decided by the seed; 64 px buys 140 steps for the same CPU.
Measured here (torch 2.14.1 CPU, 1 thread, seed 0; docs/results.md has every run and seed):

- bladder pairs, P@2/3/5: identity 4.1 / 9.5 / 25.1 %, untrained 12.2 / 22.5 / 39.8 %, trained
  28.3 / 47.6 / 75.5 % (seeds 1, 2: trained 27.5 / 49.3 / 76.3, 21.0 / 38.4 / 67.4);
- bronchus: identity 12.1 / 24.4 / 49.6 %, untrained 7.2 / 14.9 / 33.5 %, trained 20.1 / 38.1 /
  66.1 % (seeds 1, 2: 21.7 / 38.9 / 62.7, 14.4 / 24.7 / 45.2: seed 2 only draws level with the
  identity, so a few hundred steps from scratch still depend on the seed).

SfM labels are left out of this fast version (a COLMAP build takes minutes); the full experiment has them.
"""

from __future__ import annotations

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
img_size = 64
[data]
corr_per_pair = 10
val_corr_per_pair = 100
[data.augment]
p_warp = 1.0
[[stages]]
name = "mix"
label_types = ["synthetic", "depth"]
epochs = 4
batch_size = 4
lr = 5e-4
mgda = true
mgda_every = 4
max_steps_per_epoch = 40
sampling = "balanced"
val_fraction = 0.0
"""
STEPS = 140  # 4 epochs of ceil(140 pairs / 4) = 35 steps
THRESHOLDS = (2.0, 3.0, 5.0)  # px at the 64 px input


@pytest.mark.slow
def test_mix_training_beats_identity_and_untrained_on_held_out_pairs(tmp_path: Path, bladder_frames):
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
    (tmp_path / "r.toml").write_text(RECIPE)
    cfg = load_train_config(tmp_path / "r.toml")
    trainer = Trainer(cfg, [tmp_path / "syn", tmp_path / "depth"], tmp_path / "run", RunOptions(device="cpu"))
    stage_data = {v: build_stage_data(cfg, cfg.stages[0], trainer.data, trainer.dist, (tmp_path / v,))
                  for v in ("val-syn", "val-sim")}
    assert len(stage_data["val-syn"].train) == 140  # 32 synthetic + 108 depth training pairs
    loaders = {v: d.val_loader for v, d in stage_data.items()}
    before = {v: model_and_identity_pck(trainer.model, ld, THRESHOLDS) for v, ld in loaders.items()}
    result = trainer.run()
    after = {v: model_and_identity_pck(trainer.model, ld, THRESHOLDS)[0] for v, ld in loaders.items()}
    for v in loaders:
        print(f"{v}: held-out precision@2/3/5 (64 px): identity {fmt(before[v][1])}, untrained {fmt(before[v][0])}, "
              f"after {result.global_step} steps {fmt(after[v])}")
    assert result.global_step == STEPS
    (init, identity), trained = before["val-syn"], after["val-syn"]
    # Pairs where doing nothing fails (measured 25.1 % within 5 px): the bar is the better of the
    # identity and the untrained model, and training must clear it by a clear margin (measured +25.1
    # at 3 px and +35.7 at 5 px; seed 2, the weakest of three, +15.3 and +25.1).
    assert identity["pck@5"] < 35.0
    for t, margin in (("pck@3", 15.0), ("pck@5", 20.0)):
        assert trained[t] >= max(identity[t], init[t]) + margin, (t, identity, init, trained)
    # The held-out simulated scene (smaller motion, the identity gets 24 % within 3 px): beaten too
    # (measured +13.7 points; the same mix without the warp: +8.7, and +3.5 at lr 1e-3).
    (init, identity), trained = before["val-sim"], after["val-sim"]
    assert trained["pck@3"] >= max(identity["pck@3"], init["pck@3"]) + 10.0, (identity, init, trained)
