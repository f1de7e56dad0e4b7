"""The nested build-sfm config: old flat keys refused with their new place, the recipes' values kept
through the nesting, the CLI flags landing in the nested fields, old build records and cache keys."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from endomix.cli import app
from endomix.config import load_config, override, read_toml
from endomix.errors import InputError
from endomix.labels.sfm.config import FLAT_KEYS, NEW_FIELDS, TOP_KEYS, SfmConfig, flat_dict, nest_flat

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"

# What each recipe set before the nesting (read from the flat recipes, in their flat names); every
# other field is the default.
RECIPE_VALUES = {
    "bronchoscopy.toml": {"matcher": "auto", "lightglue_max_keypoints": 2048, "hybrid_min_sift_matches": 100,
                          "domain": "bronchoscopy", "camera": "SIMPLE_RADIAL", "max_gap": 20, "window": 4,
                          "long_gaps": [6, 10, 15, 20], "sift_contrast": 0.005, "init_max_forward_motion": 0.999,
                          "abs_pose_min_num_inliers": 12, "min_registered_ratio": 0.4},
    "colonoscopic.toml": {"matcher": "auto", "lightglue_max_keypoints": 2048, "hybrid_min_sift_matches": 100,
                          "domain": "colonoscopic", "camera": "SIMPLE_RADIAL", "max_gap": 20, "mask_erode_px": 6,
                          "init_max_forward_motion": 0.999, "min_registered_ratio": 0.5},
    "endomapper.toml": {"matcher": "auto", "lightglue_max_keypoints": 2048, "hybrid_min_sift_matches": 100,
                        "domain": "endomapper", "camera": "OPENCV", "max_gap": 20, "window": 3,
                        "long_gaps": [5, 10, 15, 20], "init_max_forward_motion": 0.999, "init_min_tri_angle": 4.0,
                        "min_registered_ratio": 0.5},
    "scared.toml": {"matcher": "auto", "lightglue_max_keypoints": 2048, "hybrid_min_sift_matches": 100,
                    "domain": "scared", "camera": "PINHOLE", "max_gap": 20, "window": 3, "long_gaps": [5, 10, 15, 20],
                    "min_registered_ratio": 0.5, "min_corr_per_pair": 50},
    "sfm_fast.toml": {"matcher": "sift", "max_gap": 20, "refine_tracks": False, "complete_tracks": False,
                      "affine_check_px": 1.5, "occlusion_min_count": 2},
    "sfm_focal_check.toml": {"focal_check_factors": [1.2, 0.6, 0.35], "intrinsics.focal_check.max_frames": 0},
}

# Defaults of the flat config before the nesting (a sample across every table): the nesting moved them,
# it must not have changed them.
OLD_DEFAULTS = {
    "matcher": "auto", "weights": None, "camera": "SIMPLE_RADIAL", "domain": "endoscopy", "seed": 0, "device": "auto",
    "max_gap": 20, "window": 3, "long_gaps": [5, 10, 15, 20], "long_gap_step": 1, "sift_contrast": 0.01,
    "sift_max_keypoints": 4000, "sift_matching": "batched", "mask_erode_px": 4, "lightglue_max_keypoints": 2048,
    "lightglue_batch": 8, "hybrid_min_sift_matches": 100, "auto_cpu_matcher": "sift+aliked-lightglue",
    "auto_cpu_max_keypoints": 1024, "loftr_download": True, "loftr_min_conf": 0.2, "cell_px": 2.0,
    "init_focal_factor": 1.2, "verify_model": "fundamental", "init_min_tri_angle": 4.0, "mapper": "incremental",
    "ba_global_frames_ratio": 3.0, "retry_focal_factors": [0.6, 0.35], "min_registered": 3,
    "min_registered_ratio": 0.5, "export_colmap": True, "refine_tracks": True, "refine_patch_px": 17,
    "refine_max_shift_px": 3.0, "refine_min_ncc": 0.8, "refine_ba_function_tolerance": 1e-5, "complete_tracks": True,
    "complete_window": 20, "complete_min_ncc": 0.85, "visibility_window": 10, "occlusion_window": 3,
    "occlusion_radius_px": 4.0, "occlusion_min_count": 1, "ransac_px": 1.0, "affine_check_k": 10,
    "affine_check_px": 0.75, "min_corr_per_pair": 50, "label_threads": 2, "fov_deg": [60.0, 170.0],
    "intrinsics_policy": "remap", "max_pincushion": 0.1, "mask": None, "shared_camera": True,
    "shared_camera_clips": 3, "shared_camera_candidates": 8,
    "focal_check_max_spread": 0.1, "refine_principal_point": False,
}


def _leaves(cls: type, prefix: str = "") -> set[str]:
    out: set[str] = set()
    for f in dataclasses.fields(cls):
        sub = f.default_factory if f.default_factory is not dataclasses.MISSING else None
        out |= _leaves(sub, f"{prefix}{f.name}.") if dataclasses.is_dataclass(sub) else {prefix + f.name}
    return out


def test_flat_keys_name_every_field_once_and_the_old_defaults_hold():
    assert len(FLAT_KEYS) + len(TOP_KEYS) == 93  # the flat config's fields
    assert set(FLAT_KEYS.values()) | set(TOP_KEYS) | set(NEW_FIELDS) == _leaves(SfmConfig)
    assert len(set(FLAT_KEYS.values())) == len(FLAT_KEYS)
    # a config that behaves as before the fields added since has the flat view of before
    old = override(SfmConfig(), NEW_FIELDS)
    assert len(flat_dict(old)) == 93
    flat = flat_dict(SfmConfig())
    # the defaults of issue 17 differ from that behaviour, so they change the calibration key
    added = {k: flat[k] for k in NEW_FIELDS if k in flat}
    assert added == {"complete.frame_step": 2, "mapping.ba_local_max_refinements": 1,
                     "mapping.ba_global_ignore_redundant_points": True, "intrinsics.focal_check.max_frames": 20,
                     "refine.ecc_eps": 1e-3, "mapping.ba_global_function_tolerance": 1e-5}
    assert {k: flat[k] for k in OLD_DEFAULTS} == OLD_DEFAULTS
    # the one default changed on purpose (issue 18): the focal check is on, on at most 20 frames
    assert flat["focal_check_factors"] == [1.2, 0.6, 0.35]
    assert FLAT_KEYS["occlusion_min_count"] == "labels.occlusion.min_count"
    assert FLAT_KEYS["shared_camera"] == "intrinsics.shared_camera.enabled"
    assert FLAT_KEYS["label_threads"] == "labels.threads"
    # an old flat record reads back into the nested layout
    assert nest_flat(flat) == json.loads(json.dumps(dataclasses.asdict(SfmConfig())))


@pytest.mark.parametrize("key, value, msg", [
    ("refine_max_shift_px", "2.0", "sfm config: 'refine_max_shift_px' moved to [build_sfm.refine] max_shift_px"),
    ("occlusion_min_count", "2", "sfm config: 'occlusion_min_count' moved to [build_sfm.labels.occlusion] min_count"),
    ("max_gap", "10", "sfm config: 'max_gap' moved to [build_sfm.labels] max_gap"),
    ("matcher", '"sift"', "sfm config: 'matcher' moved to [build_sfm.matching] matcher"),
    ("shared_camera", "false", "sfm config: 'shared_camera' moved to [build_sfm.intrinsics.shared_camera] enabled"),
    ("label_threads", "1", "sfm config: 'label_threads' moved to [build_sfm.labels] threads"),
])
def test_an_old_flat_key_says_where_it_moved(tmp_path, key, value, msg):
    p = tmp_path / "old.toml"
    p.write_text(f"[build_sfm]\ndomain = \"x\"\n{key} = {value}\n")
    with pytest.raises(InputError) as exc:
        load_config(SfmConfig, p, section="build_sfm")
    assert str(exc.value) == msg
    # the command line: one error line, nothing else
    res = CliRunner().invoke(app, ["build-sfm", str(tmp_path / "clips"), "--out", str(tmp_path / "o"),
                                   "--config", str(p)])
    assert res.exit_code == 2 and res.output.strip().splitlines() == [f"error: {msg}"], res.output
    assert not (tmp_path / "o").exists()


def test_a_mix_source_option_in_the_flat_layout_is_refused_and_a_nested_one_merges(tmp_path):
    from endomix.labels.mix import Mix, MixSource, _sfm_config

    recipe = tmp_path / "r.toml"
    recipe.write_text('[build_sfm.labels]\nmin_corr_per_pair = 30\n[build_sfm.matching]\nmatcher = "sift"\n')
    mix = Mix("m", tmp_path / "mix.toml", {"max_gap": 6}, ())
    nested = MixSource("d", "sfm", recipe, ("x",), options={"labels": {"affine_check_px": 1.5}})
    cfg = _sfm_config(nested, mix)
    # the recipe's table, the mix's max_gap and the option, merged into one [labels] table
    assert (cfg.labels.max_gap, cfg.labels.min_corr_per_pair, cfg.labels.affine_check_px) == (6, 30, 1.5)
    assert cfg.matching.matcher == "sift" and cfg.domain == "d"
    flat = MixSource("d", "sfm", recipe, ("x",), options={"camera": "PINHOLE"})
    with pytest.raises(InputError, match=r"^sfm config: 'camera' moved to \[build_sfm.intrinsics\] camera$"):
        _sfm_config(flat, mix)


@pytest.mark.parametrize("name", sorted(RECIPE_VALUES))
def test_every_recipe_keeps_its_values(name):
    cfg = load_config(SfmConfig, PIPELINES / name, section="build_sfm")
    expected = {**flat_dict(SfmConfig()), **RECIPE_VALUES[name]}
    # a field added since the nesting is in the flat view only where it differs from its old behaviour
    expected = {k: v for k, v in expected.items() if k not in NEW_FIELDS or v != NEW_FIELDS[k]}
    assert flat_dict(cfg) == expected


def test_every_recipe_with_an_sfm_table_is_checked():
    with_sfm = {p.name for p in PIPELINES.glob("*.toml") if "build_sfm" in read_toml(p)}
    assert with_sfm == set(RECIPE_VALUES)


def test_cli_flags_override_the_nested_fields(tmp_path, monkeypatch):
    import endomix.labels.sfm.build as build

    seen = {}

    def fake_build(clips, out, cfg, *args, **kwargs):
        seen["cfg"] = cfg
        raise InputError("stop here")

    monkeypatch.setattr(build, "build_sfm", fake_build)
    recipe = tmp_path / "r.toml"
    recipe.write_text('[build_sfm]\ndomain = "recipe"\n[build_sfm.labels]\nmax_gap = 7\nmin_corr_per_pair = 30\n'
                      '[build_sfm.intrinsics]\ncamera = "OPENCV"\n[build_sfm.intrinsics.shared_camera]\nclips = 2\n')
    mask = tmp_path / "mask.png"
    res = CliRunner().invoke(app, [
        "build-sfm", str(tmp_path / "clips"), "--out", str(tmp_path / "o"), "--config", str(recipe),
        "--matcher", "sift", "--weights", "w.pth", "--max-gap", "12", "--camera", "PINHOLE", "--domain", "cli",
        "--seed", "5", "--device", "cpu", "--fov-deg", "70:150", "--mask", str(mask), "--per-clip-camera",
        "--no-refine-tracks", "--no-complete-tracks"])
    assert res.exit_code == 2 and "stop here" in res.output, res.output
    cfg = seen["cfg"]
    assert (cfg.matching.matcher, cfg.matching.weights, cfg.labels.max_gap) == ("sift", "w.pth", 12)
    assert (cfg.intrinsics.camera, cfg.domain, cfg.seed, cfg.device) == ("PINHOLE", "cli", 5, "cpu")
    assert cfg.intrinsics.fov_deg == (70.0, 150.0) and cfg.mask == str(mask.resolve())
    assert cfg.intrinsics.shared_camera.enabled is False and not cfg.refine_tracks and not cfg.complete_tracks
    # what no flag names stays the recipe's
    assert cfg.labels.min_corr_per_pair == 30 and cfg.intrinsics.shared_camera.clips == 2
    # no flags: the recipe as it is
    res = CliRunner().invoke(app, ["build-sfm", str(tmp_path / "clips"), "--out", str(tmp_path / "o"),
                                   "--config", str(recipe), "--checkpoint", "ck.pt", "--matcher", "endomatcher"])
    assert res.exit_code == 2, res.output
    cfg = seen["cfg"]
    assert (cfg.labels.max_gap, cfg.intrinsics.camera, cfg.domain) == (7, "OPENCV", "recipe")
    assert cfg.matching.weights == "ck.pt" and cfg.intrinsics.shared_camera.enabled is True


def test_an_old_flat_build_record_is_upgraded_when_its_settings_are_the_same(tmp_path):
    from endomix.labels.sfm.build import _refuse_other_build, upgrade_flat_build_key
    from endomix.shards.builder import BUILD_KEY_NAME, BuildSpec

    cfg = override(SfmConfig(seed=3), {"matching.matcher": "sift", "labels.max_gap": 10})
    spec = BuildSpec(command="build-sfm", config=dataclasses.asdict(cfg), seed=3, units_per_shard=1, encoding="png")
    key = tmp_path / BUILD_KEY_NAME
    old = {"command": "build-sfm", "config": flat_dict(cfg), "seed": 3, "units": [{"id": "c"}]}
    key.write_text(json.dumps(old))
    upgrade_flat_build_key(tmp_path, spec.config)
    new = json.loads(key.read_text())
    assert new["config"] == json.loads(json.dumps(spec.config)) and new["units"] == old["units"]
    _refuse_other_build(tmp_path, spec)  # the resumed build is this one
    # another setting: left as it was, and refused with what it is
    other = {**old, "config": {**flat_dict(cfg), "max_gap": 20}}
    key.write_text(json.dumps(other))
    upgrade_flat_build_key(tmp_path, spec.config)
    assert json.loads(key.read_text()) == other
    with pytest.raises(InputError, match="different inputs or settings \\(recorded by an older EndoMix"):
        _refuse_other_build(tmp_path, spec)


def test_seed_cache_key_keeps_the_flat_names(tmp_path):
    """The seed cache's key (hashed into every cache file) is what it was before the nesting."""
    from types import SimpleNamespace

    from endomix.labels.sfm.seed_cache import cache_key

    (tmp_path / "clip.json").write_text("{}")
    clip = SimpleNamespace(path=tmp_path, clip_id="c", n_frames=1, frame_path=lambda i: tmp_path / f"{i:06d}.png")
    cfg = override(SfmConfig(), {"matching.matcher": "sift", "matching.sift.contrast": 0.005, "labels.max_gap": 10})
    key = cache_key(cfg, clip, "cpu")
    assert {k: v for k, v in key.items() if k != "clip_sha256"} == {
        "matcher": "sift", "weights": None, "mask_erode_px": 4, "device": "cpu", "clip": "c", "sift_contrast": 0.005,
        "sift_max_keypoints": 4000, "sift_ratio": 0.8, "sift_mutual": True, "sift_matching": "batched",
        "sift_threads": 2, "window": 3, "long_gaps": [5, 10, 15, 20], "max_gap": 10, "cell_px": 2.0}
    lg = cache_key(override(cfg, {"matching.matcher": "aliked-lightglue"}), clip, "cpu")
    assert sorted(k for k in lg if k.startswith("lightglue_")) == [
        "lightglue_batch", "lightglue_depth_confidence", "lightglue_detection_threshold",
        "lightglue_filter_threshold", "lightglue_max_keypoints", "lightglue_max_side", "lightglue_width_confidence"]
    assert "window" not in lg and "sift_contrast" not in lg
