from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from endomix.config import load_config, to_dict
from endomix.errors import InputError

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Inner:
    a: int = 1
    b: tuple[float, float] = (0.0, 1.0)


@dataclass(frozen=True)
class Cfg:
    name: str
    size: int = 384
    scale: float = 1.5
    kind: Literal["x", "y"] = "x"
    inner: Inner = field(default_factory=Inner)
    out: Path | None = None


def test_defaults_toml_and_overrides(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[stage]\nname = "n"\nsize = 128\nscale = 2\n[stage.inner]\nb = [0.5, 3]\n')
    cfg = load_config(Cfg, p, {"size": 96, "scale": None, "inner.a": 7}, section="stage")
    assert cfg == Cfg(name="n", size=96, scale=2.0, inner=Inner(a=7, b=(0.5, 3.0)))
    assert isinstance(cfg.scale, float)
    assert to_dict(cfg)["inner"] == {"a": 7, "b": [0.5, 3.0]}


@pytest.mark.parametrize(
    "data, msg",
    [
        ({}, "mandatory"),
        ({"name": "n", "sise": 3}, "unknown config key 'sise'"),
        ({"name": "n", "size": "big"}, "must be an integer"),
        ({"name": "n", "size": True}, "must be an integer"),
        ({"name": "n", "kind": "z"}, "must be one of"),
        ({"name": "n", "inner": {"b": [1.0]}}, "must have 2 items"),
    ],
)
def test_bad_configs_are_rejected_with_the_key_named(data, msg):
    with pytest.raises(InputError, match=msg):
        load_config(Cfg, None, data)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_config(Cfg, tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = = 3")
    with pytest.raises(InputError, match="not valid TOML"):
        load_config(Cfg, bad)
    ok = tmp_path / "ok.toml"
    ok.write_text('name = "a"')
    with pytest.raises(InputError, match=r"no \[x\] table"):
        load_config(Cfg, ok, section="x")


def test_set_flags_are_typed_toml_values_and_reach_nested_keys():
    from endomix.config import parse_settings
    from matcher.train import load_train_config

    got = parse_settings(["data.augment.p_warp=1.0", "tensorboard=true", "loss.scales=[1, 2]", "model.preset=tiny"])
    assert got == {"data.augment.p_warp": 1.0, "tensorboard": True, "loss.scales": [1, 2], "model.preset": "tiny"}
    cfg = load_train_config(REPO / "pipelines" / "experiment_b.toml", got)
    assert cfg.data.augment.p_warp == 1.0 and cfg.loss.scales == (1, 2) and cfg.tensorboard is True
    for bad in ("p_warp", "=1", "a..b=1", "x=[1,"):
        with pytest.raises(InputError, match="--set"):
            parse_settings([bad])
    with pytest.raises(InputError, match="p_wrap"):  # a misspelt key is refused by the config, by name
        load_train_config(REPO / "pipelines" / "experiment_b.toml", parse_settings(["data.augment.p_wrap=1"]))
