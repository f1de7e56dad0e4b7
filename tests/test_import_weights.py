"""`endomix import-weights`: the authors' checkpoint layout (tests/authors_layout.py, written from their
code) with seeded random values goes through the CLI, loads weights_only and matches; bad files give
one-line errors."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from authors_layout import authors_file_dict, authors_layout, authors_parameter_count, authors_state_dict
from typer.testing import CliRunner

from endomix.cli import app
from endomix.errors import InputError
from matcher.checkpoint import init_from_checkpoint, save_checkpoint
from matcher.import_weights import convert_state_dict, read_authors_file
from matcher.model import PRESETS, EndoMatcher, build_model, config_dict, count_parameters

# Their model.parameters(), from the table of their layers (not from our model).
THEIRS = 146_530_088


@pytest.fixture(scope="module")
def authors(tmp_path_factory) -> tuple[Path, dict[str, torch.Tensor]]:
    """Their file as their utils.save_model writes it, with the name their config.yaml uses."""
    sd = authors_state_dict(seed=0)
    path = tmp_path_factory.mktemp("authors") / "checkpoint_model_epoch_10_0.69_0.86_0.92.pt"
    torch.save(authors_file_dict(sd), path)
    return path, sd


@pytest.fixture(scope="module")
def imported(authors, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("ours") / "authors.pt"
    r = CliRunner().invoke(app, ["import-weights", str(authors[0]), "--out", str(out), "--json", "-q"])
    assert r.exit_code == 0, r.output
    return out, json.loads(r.stdout)


def test_layout_count_is_theirs():
    assert authors_parameter_count() == THEIRS
    assert sum(1 for _ in authors_layout()) == 528  # 456 tensors + 72 second copies of ViT blocks 7-12


def test_every_key_mapped_none_left_over(authors, imported):
    _, sd = authors
    out, report = imported
    assert report["parameters"] == THEIRS and report["duplicates_dropped"] == 72
    assert report["epoch"] == 11 and report["step"] == 61230
    assert report["validation"] == pytest.approx(0.6996509413769908)
    state = torch.load(out, map_location="cpu", weights_only=True)  # plain tensors and strings only
    ours = state["model"]
    originals = {k: v for k, v, t in ((k, sd[k], t) for k, _, t in authors_layout()) if t is None}
    assert len(ours) == len(originals) == 456
    # A bijection of values, independent of the key mapping: every tensor of theirs once, nothing else.
    def signature(t: torch.Tensor) -> tuple:
        return tuple(t.shape), round(float(t.double().sum()), 6), round(float(t.flatten()[0]), 8)
    assert sorted(map(signature, ours.values())) == sorted(map(signature, originals.values()))
    assert sum(v.numel() for v in ours.values()) == THEIRS
    # Spot checks of the mapping against their module names.
    pairs = {
        "encoder.cross.0.cross_attn.in_proj_weight":
            "pretrained.model.dual_interaction_blocks.0.cross_attn.cross_attn.in_proj_weight",
        "encoder.cross.5.gate_mlp.3.bias": "pretrained.model.dual_interaction_blocks.5.cross_attn.gate_mlp.3.bias",
        "encoder.vit.blocks.11.attn.qkv.weight": "pretrained.model.dual_interaction_blocks.5.block.attn.qkv.weight",
        "encoder.vit.head.weight": "pretrained.model.head.weight",
        "decoder.reassemble16.readout.0.weight": "pretrained.act_postprocess3.0.project.0.weight",
        "decoder.reassemble32.down.weight": "pretrained.act_postprocess4.4.weight",
        "decoder.reassemble32.out.weight": "scratch.layer4_rn.weight",
        "decoder.rn8.weight": "scratch.layer2_rn.weight",
        "decoder.fuse32.rcu_skip.conv1.weight": "scratch.refinenet4.resConfUnit1.conv1.weight",
        "decoder.fuse4.rcu.conv2.bias": "scratch.refinenet1.resConfUnit2.conv2.bias",
        "decoder.head.out_conv.weight": "scratch.output_conv.out_conv.weight",
    }
    for k_ours, k_theirs in pairs.items():
        assert torch.equal(ours[k_ours], sd[k_theirs]), k_ours
    assert json.loads(state["model_config"]) == config_dict(PRESETS["authors"])


def test_imported_checkpoint_loads_and_matches(imported, bladder_frames):
    from matcher.inference import MatchConfig, load_model, match_pair, read_image

    # The loader of `endomix match` and `endomix eval --checkpoint`: weights_only, strict load_state_dict.
    model, info = load_model(imported[0], device="cpu")
    assert info["preset"] == "authors" and info["img_size"] == 384 and not model.training
    assert model.cfg.name == "authors" and count_parameters(model) == THEIRS
    assert count_parameters(model, trainable_only=True) == THEIRS - 769_000 - 1_536 - 2 * 1_180_160
    cfg = MatchConfig(input_size=64, keypoints="grid", grid_stride=8, cross_check=None, device="cpu")
    a, b = read_image(bladder_frames[0]), read_image(bladder_frames[1])
    res = match_pair(model, a, b, cfg)
    assert len(res) > 10
    h, w = b.shape[:2]
    assert np.all((res.xy1 >= -0.5) & (res.xy1 <= [w - 0.5, h - 0.5]))
    assert np.isfinite(res.scores).all()
    # `train --init` at another input size: every key and shape fits once the grid is resampled (on the
    # meta device: no init cost; values are checked with tiny in test_init_needs_the_same_architecture).
    with torch.device("meta"):
        small = EndoMatcher(dataclasses.replace(PRESETS["authors"], img_size=64))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "copying into a meta parameter is a no-op"
        init_from_checkpoint(small, imported[0])
    assert small.encoder.vit.pos_embed.shape == (1, 1 + 4 * 4, 768)


def test_mis_shaped_missing_unexpected_name_the_key(authors):
    _, sd = authors
    bad = dict(sd)
    bad["scratch.layer3_rn.weight"] = torch.zeros(256, 512, 3, 3)
    with pytest.raises(InputError, match=r"1 mis-shaped \(first: scratch.layer3_rn.weight \(256, 512, 3, 3\), "
                                         r"expected \(256, 768, 3, 3\)\)"):
        convert_state_dict(bad)
    bad = {k: v for k, v in sd.items() if k != "scratch.output_conv.resConfUnit1.conv2.bias"}
    bad["pretrained.extra.weight"] = torch.zeros(1)
    with pytest.raises(InputError) as e:
        convert_state_dict(bad)
    msg = str(e.value)
    assert "1 missing (first: scratch.output_conv.resConfUnit1.conv2.bias)" in msg
    assert "1 unexpected (first: pretrained.extra.weight)" in msg and "looks like the authors'" in msg
    bad = dict(sd)
    bad["pretrained.model.dual_interaction_blocks.2.block.norm1.weight"] = torch.zeros(768)
    with pytest.raises(InputError, match="copies differ"):
        convert_state_dict(bad)


def _cli_error(tmp_path: Path, obj) -> str:
    src = tmp_path / "in.pth"
    torch.save(obj, src)
    r = CliRunner().invoke(app, ["import-weights", str(src), "--out", str(tmp_path / "o.pt")])
    assert r.exit_code == 2, r.output
    assert not (tmp_path / "o.pt").exists() and not (tmp_path / "o.pt.tmp").exists()
    lines = r.output.strip().splitlines()
    assert len(lines) == 1, r.output
    return lines[0]


def test_cli_one_line_errors(tmp_path):
    line = _cli_error(tmp_path, {"model": {"module.scratch.layer1_rn.weight": torch.zeros(256, 256, 3, 3)}})
    assert "455 missing (first: pretrained.model.cls_token" in line and "looks like a DPT" not in line
    line = _cli_error(tmp_path, {"patch_embed.backbone.stem.conv.weight": torch.zeros(64, 3, 7, 7)})
    assert "looks like timm vit_base_r50_s16_384 encoder weights" in line
    # Pickled code (here an argparse.Namespace, as some training scripts save) is refused, not run.
    line = _cli_error(tmp_path, {"model": {"a": torch.zeros(1)}, "args": argparse.Namespace(lr=1)})
    assert "needs pickled code (argparse.Namespace)" in line and "weights_only" in line
    r = CliRunner().invoke(app, ["import-weights", str(tmp_path / "none.pth"), "--out", str(tmp_path / "x.pt")])
    assert r.exit_code == 2 and "not found" in r.output


def test_numpy_scalars_allowed_and_nothing_else(tmp_path):
    sd = {"module.w": torch.ones(2)}
    torch.save({"model": sd, "validation": np.float64(0.5), "epoch": 3}, tmp_path / "a.pth")
    got, meta = read_authors_file(tmp_path / "a.pth")
    assert list(got) == ["w"] and meta == {"validation": 0.5, "epoch": 3}
    with pytest.raises(InputError, match="does not match the 'authors' EndoMatcher.*EndoMix checkpoint"):
        convert_state_dict({"encoder.vit.cls_token": torch.zeros(1, 1, 768)})


def test_init_needs_the_same_architecture(tmp_path):
    tiny = build_model(dataclasses.replace(PRESETS["tiny"], img_size=64), seed=1)
    ck = save_checkpoint(tmp_path / "t.pt", {"model": tiny.state_dict(),
                                             "model_config": json.dumps(config_dict(tiny.cfg))})
    other = build_model(dataclasses.replace(PRESETS["tiny"], img_size=128), seed=2)
    init_from_checkpoint(other, ck)  # grid 4x4 -> 8x8, everything else copied
    assert other.encoder.vit.pos_embed.shape == (1, 65, 192)
    torch.testing.assert_close(other.decoder.rn4.weight, tiny.decoder.rn4.weight)
    wider = build_model(dataclasses.replace(PRESETS["tiny"], img_size=64, cross_heads=4), seed=2)
    with pytest.raises(InputError, match=r"differ in cross_heads\); set \[model\] preset"):
        init_from_checkpoint(wider, ck)
    assert math.isclose(float(other.encoder.vit.pos_embed[0, 0, 0].detach()),
                        float(tiny.encoder.vit.pos_embed[0, 0, 0].detach()))  # CLS entry kept


SMALL_CFG = dataclasses.replace(
    PRESETS["authors"], name="authors-small", img_size=64, resnet_layers=(1, 1, 1), resnet_channels=(64, 128, 256),
    stem_chs=32, gn_groups=8, embed_dim=64, depth=4, num_heads=4, n_dual=2, cross_heads=8, hook_blocks=(2, 3),
    features=32, desc_dim=32, vit_head_classes=10,
)


@pytest.mark.parametrize("hw", [(64, 64), (64, 96)])
def test_forward_equals_their_forward(hw):
    """Every layer, narrower: our 'authors' structure on imported weights computes their forward pass
    (sequential cross-attention, gate on raw tokens, align_corners, readout, fusion, bilinear grid)."""
    from authors_layout import SMALL, reference_forward

    sd = authors_state_dict(seed=3, z=SMALL)
    for k in sd:  # a strong cross term, so that the order of the two updates shows in the output
        if ".cross_attn.cross_attn." in k or ".gate_mlp.1." in k or ".gate_mlp.3." in k:
            sd[k] = sd[k] * 40
    ours, _ = convert_state_dict(sd, SMALL_CFG)
    model = EndoMatcher(SMALL_CFG).eval()
    model.load_state_dict(ours)
    g = torch.Generator().manual_seed(4)
    s, t = torch.rand(2, 3, *hw, generator=g), torch.rand(2, 3, *hw, generator=g)
    with torch.no_grad():
        ds, dt = model(s, t)
        ref = reference_forward(sd, 2 * s - 1, 2 * t - 1, SMALL)
        swapped = model(t, s)[0]
    for n in (1, 2, 4, 8):
        torch.testing.assert_close(ds[n], ref[0][n], atol=1e-5, rtol=0)
        torch.testing.assert_close(dt[n], ref[1][n], atol=1e-5, rtol=0)
    # Their update order (source first) makes the model depend on which image is the source.
    assert (swapped[1] - dt[1]).abs().max() > 5e-4  # 50x the tolerance above
