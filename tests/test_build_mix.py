"""`endomix build-mix`: a small mix (simulated depth, SfM of a simulated video, the real sinus sample
imported from its reference reconstruction, synthetic pairs of the mix's clips, and a source whose
input is missing) built with the function APIs, resumed, and on Ray."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

SINUS = "sinus-liu/bag_1/_start_004259_end_004629_stride_25_segment_13"

try:
    import endomix.labels.sfm.from_model  # noqa: F401 - the importer of branch `import`

    HAVE_IMPORTER = True
except ImportError:
    HAVE_IMPORTER = False


def _write(p: Path, text: str) -> Path:
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def mix(tmp_path_factory, shared_data):
    from endomix.simulate.api import simulate
    from endomix.simulate.config import SimulateConfig

    root = tmp_path_factory.mktemp("mix")
    simulate(root / "sim", SimulateConfig(frames=24, size=128, seed=0, video=True), threads=1)
    rec = root / "recipes"
    rec.mkdir()
    _write(rec / "depth.toml", '[build_depth]\nformat = "generic"\nmax_gap = 4\npoints_per_pair = 200\n')
    _write(rec / "sfm.toml", '[clip]\nseconds = 10.0\nkeep_tail = true\n\n[build_sfm]\nrefine_tracks = false\n'
                             'complete_tracks = false\nmatching.matcher = "sift"\n')
    _write(rec / "synthetic.toml", "[build_synthetic]\nsize = 96\npairs_per_image = 1\ncorr_per_pair = 200\n"
                                   "video_stride = 6\n")
    mix_file = _write(rec / "tiny.toml", f'''
[mix]
name = "tiny"
max_gap = 6
size = 128

[[sources]]
domain = "synthetic"
kind = "synthetic"
recipe = "synthetic.toml"
input = "clips"

[[sources]]
domain = "simdepth"
kind = "depth"
recipe = "depth.toml"
input = "sim"

[[sources]]
domain = "simsfm"
kind = "sfm"
recipe = "sfm.toml"
input = "sim/video.mp4"
options = {{ intrinsics.camera = "{root / 'sim' / 'K.txt'}" }}

[[sources]]
domain = "sinus"
kind = "sfm"
from_model = true
input = "{shared_data / SINUS}"
options = {{ size = 160 }}

[[sources]]
domain = "c3vd"
kind = "depth"
recipe = "depth.toml"
input = "raw/C3VD"
''')
    return root, mix_file


def test_build_mix_builds_every_source_and_names_the_missing_one(mix):
    from endomix.cli import app
    from endomix.shards.verify import verify_dataset

    root, mix_file = mix
    out = root / "data"
    r = CliRunner().invoke(app, ["build-mix", str(mix_file), "--out", str(out), "--root", str(root)])
    assert r.exit_code == 2, r.output
    assert f"failed c3vd: source c3vd: input folder {root / 'raw' / 'C3VD'} does not exist" in r.output
    assert "Table I:" in r.output and "verify:" in r.output
    report = json.loads((out / "mix.json").read_text())
    status = {e["domain"]: e["status"] for e in report["sources"]}
    # synthetic pairs of the mix's clips come after the SfM source that cuts them
    assert [e["domain"] for e in report["sources"]] == ["simdepth", "simsfm", "sinus", "c3vd", "synthetic"]
    expected_failed = ["c3vd"] if HAVE_IMPORTER else ["sinus", "c3vd"]
    assert report["failed"] == expected_failed
    assert status["simdepth"] == status["simsfm"] == status["synthetic"] == "built"
    if HAVE_IMPORTER:
        assert status["sinus"] == "built"
    else:
        assert "branch `import`" in next(e["error"] for e in report["sources"] if e["domain"] == "sinus")
    built = [d for d, s in status.items() if s == "built"]
    for d in built:
        assert verify_dataset(out / d) == [] and report["verify"][str(out / d)] == []
        assert f"{out / d}: ok" in r.output
    assert set(report["stats"]["domains"]) == set(built)  # Table I: one row per built domain
    assert report["stats"]["total"]["pairs"] == sum(e["totals"]["pairs"] for e in report["sources"]
                                                    if e["status"] == "built")
    man = {d: json.loads((out / d / "manifest.json").read_text()) for d in built}
    assert man["simdepth"]["label_types"] == ["depth"] and man["simsfm"]["label_types"] == ["sfm"]
    # the recipe's settings, the mix's max_gap over them, the source's options over both
    assert man["simdepth"]["config"]["max_gap"] == 6 and man["simdepth"]["config"]["points_per_pair"] == 200
    sfm_cfg = man["simsfm"]["config"]  # the mix's max_gap and the source's options, in the nested config
    assert sfm_cfg["labels"]["max_gap"] == 6 and sfm_cfg["intrinsics"]["camera"].endswith("K.txt")
    assert (out / "clips" / "simsfm" / "clips.json").is_file()
    assert man["synthetic"]["totals"]["clips"] == 4  # every 6th of the 24 clip frames
    if HAVE_IMPORTER:
        assert man["sinus"]["command"] == "build-sfm --from-model" and man["sinus"]["totals"]["frames"] == 35
    # re-run: the finished, verified domains are skipped; the missing one is still reported
    r = CliRunner().invoke(app, ["build-mix", str(mix_file), "--out", str(out), "--root", str(root), "--json"])
    assert r.exit_code == 2
    again = json.loads(r.stdout)
    assert {e["domain"]: e["status"] for e in again["sources"]} == {**status, **{d: "skipped" for d in built}}
    assert again["failed"] == expected_failed
    # only the domains that are there: exit 0
    r = CliRunner().invoke(app, ["build-mix", str(mix_file), "--out", str(out), "--root", str(root),
                                 "--only", "simdepth", "--only", "simsfm"])
    assert r.exit_code == 0, r.output


def test_build_mix_on_ray_writes_the_same_bytes(mix, tmp_path):
    pytest.importorskip("ray")
    from endomix.executors import ExecutorConfig
    from endomix.labels.mix import build_mix

    root, mix_file = mix
    a = build_mix(mix_file, tmp_path / "local", root=root, only=["simdepth"])
    b = build_mix(mix_file, tmp_path / "ray", ExecutorConfig(kind="ray", workers=1), root=root, only=["simdepth"])
    assert a["failed"] == b["failed"] == []
    for shard in sorted((tmp_path / "local" / "simdepth").glob("shard-*.h5")):
        assert shard.read_bytes() == (tmp_path / "ray" / "simdepth" / shard.name).read_bytes()


def test_mix_files_are_checked(tmp_path):
    from endomix.errors import InputError
    from endomix.labels.mix import load_mix

    repo_mix = load_mix(Path(__file__).resolve().parents[1] / "pipelines" / "endomix6.toml", root=tmp_path)
    assert [s.domain for s in repo_mix.sources] == ["c3vd", "endoslam", "scared", "endomapper", "colonoscopic",
                                                    "bronchoscopy", "synthetic"]
    assert repo_mix.sources[0].inputs == (str(tmp_path / "raw" / "C3VD"),)
    assert repo_mix.sources[-1].uses_mix_clips
    bad = {
        'kind = "stereo"': "kind must be one of depth, sfm, synthetic",
        'kind = "depth"\nrecipe = "none.toml"': "recipe",
        'kind = "depth"\nfrom_model = true': "from_model is for kind",
        'kind = "depth"\ncolour = 1': "unknown key 'colour'",
    }
    for body, msg in bad.items():
        p = _write(tmp_path / "m.toml", f'[[sources]]\ndomain = "a"\ninput = "x"\n{body}\n')
        with pytest.raises(InputError, match=msg):
            load_mix(p)
    p = _write(tmp_path / "m.toml", '[[sources]]\ndomain = "a"\nkind = "depth"\ninput = "x"\n'
                                    '[[sources]]\ndomain = "a"\nkind = "sfm"\ninput = "y"\n')
    with pytest.raises(InputError, match="appears twice"):
        load_mix(p)
    with pytest.raises(InputError, match="not found"):
        load_mix(tmp_path / "none.toml")
