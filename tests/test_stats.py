"""endomix stats: exact per-domain counts, gap distribution, byte attribution, output formats."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from endomix.cli import app
from endomix.errors import InputError
from endomix.labels.synthetic import SyntheticConfig, build_synthetic
from endomix.report.stats import dataset_stats
from endomix.shards.builder import BuildSpec, build_dataset
from endomix.shards.format import ClipRecord
from endomix.shards.reader import load_manifest

# Per clip of the stand-in SfM producer: frame ids and (pair, correspondence count).
FRAME_IDS = [10, 13, 20, 31]
PAIRS = [((0, 1), 5), ((0, 2), 7), ((1, 3), 3), ((2, 3), 9)]  # gaps 3, 10, 18, 11


def produce_sfm(unit, rng, config):
    """Two domains in one shard: unit 'a*' -> domain 'colon', 'b*' -> 'airway'."""
    frames = [rng.integers(0, 256, (16, 20, 3), dtype=np.uint8) for _ in FRAME_IDS]
    corr = [np.column_stack([rng.uniform(0, 19, (k, 1)), rng.uniform(0, 15, (k, 1)),
                             rng.uniform(0, 19, (k, 1)), rng.uniform(0, 15, (k, 1))]).astype(np.float32)
            for _, k in PAIRS]
    dom = "colon" if unit["id"].startswith("a") else "airway"
    n = len(FRAME_IDS) if dom == "colon" else 2  # airway clips keep only 2 frames and pair (0, 1)
    pairs = np.array([p for p, _ in PAIRS]) if dom == "colon" else np.array([[0, 1]])
    return [ClipRecord(unit["id"], dom, "sfm", frames[:n], [np.ones((16, 20), bool)] * n, pairs,
                       corr if dom == "colon" else corr[:1], frame_ids=np.array(FRAME_IDS[:n]))]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory, bladder_frames) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("stats")
    syn = root / "syn"
    build_synthetic(bladder_frames[:3], syn, SyntheticConfig(size=64, pairs_per_image=2, corr_per_pair=40,
                                                             images_per_shard=2))
    sfm = root / "sfm"
    units = [{"id": "a0"}, {"id": "a1"}, {"id": "b0"}]
    build_dataset(sfm, units, produce_sfm, {}, BuildSpec("test", {}, 0, units_per_shard=3))
    return syn, sfm


def test_numbers_are_exact(datasets):
    syn, sfm = datasets
    st = dataset_stats([syn, sfm])
    assert sorted(st["domains"]) == ["airway", "colon", "synthetic"]
    s = st["domains"]["synthetic"]
    assert (s["clips"], s["frames"], s["pairs"], s["correspondences"]) == (3, 9, 6, 240)
    assert s["corr_per_pair"] == {"mean": 40.0, "median": 40.0, "min": 40, "max": 40}
    assert s["frame_gap"] is None and s["label_types"] == ["synthetic"]
    c = st["domains"]["colon"]
    assert (c["clips"], c["frames"], c["pairs"], c["correspondences"]) == (2, 8, 8, 48)
    assert c["corr_per_pair"] == {"mean": 6.0, "median": 6.0, "min": 3, "max": 9}
    assert c["frame_gap"]["histogram"] == {3: 2, 10: 2, 11: 2, 18: 2}
    assert c["frame_gap"]["median"] == 10.5 and c["frame_gap"]["max"] == 18
    a = st["domains"]["airway"]
    assert (a["clips"], a["frames"], a["pairs"], a["correspondences"]) == (1, 2, 1, 5)
    assert a["frame_gap"]["histogram"] == {3: 1}
    # Bytes: the one SfM shard is split 8:2 by frames; synthetic gets all its shards' bytes.
    man_sfm, man_syn = load_manifest(sfm), load_manifest(syn)
    shard = man_sfm["shards"][0]["bytes"]
    assert c["bytes"] == round(shard * 0.8) and a["bytes"] == round(shard * 0.2)
    assert s["bytes"] == sum(x["bytes"] for x in man_syn["shards"])
    assert st["total"]["pairs"] == 15 and st["total"]["frames"] == 19


def test_cli_table_json_markdown_plots(datasets, tmp_path):
    syn, sfm = datasets
    runner = CliRunner()
    res = runner.invoke(app, ["stats", str(syn), str(sfm)])
    assert res.exit_code == 0, res.output
    assert "seqs" in res.stdout and "colon" in res.stdout and "total" in res.stdout
    res = runner.invoke(app, ["stats", str(syn), str(sfm), "--json"])
    assert res.exit_code == 0
    js = json.loads(res.stdout)
    assert js["domains"]["colon"]["pairs"] == 8 and js["total"]["correspondences"] == 293
    res = runner.invoke(app, ["stats", str(syn), str(sfm), "--markdown", "--plots", str(tmp_path / "plots")])
    assert res.exit_code == 0
    lines = res.stdout.strip().splitlines()
    assert lines[0].startswith("| domain | label_types | seqs | frames | pairs |")
    assert lines[1].startswith("|---|")
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert pngs == ["airway_corr_per_pair.png", "airway_frame_gap.png", "colon_corr_per_pair.png",
                    "colon_frame_gap.png", "synthetic_corr_per_pair.png"]
    for p in (tmp_path / "plots").glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 1000


def test_one_bad_dataset_does_not_hide_the_others(datasets, tmp_path):
    syn, _ = datasets
    res = CliRunner().invoke(app, ["stats", str(syn), str(tmp_path / "nope")])
    assert res.exit_code == 2
    assert "synthetic" in res.stdout and "total" in res.stdout
    assert f"failed {tmp_path / 'nope'}: {tmp_path / 'nope'} is not an EndoMix dataset" in res.output
    assert res.output.strip().splitlines()[-1] == "error: 1 of 2 datasets failed (listed above)"


def test_not_a_dataset(tmp_path):
    with pytest.raises(InputError):
        dataset_stats([tmp_path])
    res = CliRunner().invoke(app, ["stats", str(tmp_path)])
    assert res.exit_code != 0
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "not an EndoMix dataset" in lines[0]


def test_count_histograms_have_integer_bins_and_plain_ticks():
    from endomix.report.stats import count_histogram, integer_bins

    values = np.array([2000, 2000, 2001, 2003, 2007, 2012])
    edges = integer_bins(values)
    assert edges[0] == 1999.5 and edges[-1] >= 2012.5 and set(np.diff(edges)) == {1.0}
    wide = integer_bins(np.arange(0, 1000))
    assert len(wide) - 1 <= 40 and set(np.diff(wide)) == {25.0} and wide[0] == -0.5
    fig = count_histogram(values, "correspondences per pair", "t")
    fig.canvas.draw()
    ax = fig.axes[0]
    assert ax.xaxis.get_major_formatter().get_offset() == ""  # was "+2e3"
    labels = [t.get_text().replace("\u2212", "-") for t in ax.get_xticklabels() if t.get_text()]
    assert labels and all(s.lstrip("-").isdigit() and int(s) >= 1990 for s in labels), labels
    ylabels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    assert all(s.isdigit() for s in ylabels), ylabels
