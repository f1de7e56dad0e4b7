"""Paths that are not valid UTF-8: read and written through bytes, or refused with one line (no segfault)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from endomix.errors import InputError
from endomix.imagefiles import imread, imwrite, video_path

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def odd_dir(tmp_path) -> Path:
    """A folder whose name holds the Latin-1 byte 0xE9: Python sees it surrogate-escaped."""
    d = Path(os.fsdecode(os.fsencode(tmp_path) + b"/caf\xe9"))
    try:
        d.mkdir()
    except (OSError, UnicodeError):
        pytest.skip("this file system does not take non-UTF-8 names")
    return d


def _endomix(*args: str) -> subprocess.CompletedProcess:
    # A subprocess: a regression here is a segfault, which must fail this test, not kill the run.
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "endomix", *args, "-q"], capture_output=True, env=env,
                          timeout=300)


def test_image_files_round_trip_through_bytes(odd_dir):
    img = np.random.default_rng(0).integers(0, 256, (9, 7, 3), dtype=np.uint8)
    assert imwrite(odd_dir / "x.png", img)
    np.testing.assert_array_equal(imread(odd_dir / "x.png"), img)
    assert imread(odd_dir / "missing.png") is None
    (odd_dir / "empty.png").write_bytes(b"")
    assert imread(odd_dir / "empty.png") is None
    with pytest.raises(InputError, match=r"caf\\xe9/v.mp4 is not valid UTF-8"):
        video_path(odd_dir / "v.mp4")


def test_clip_and_build_synthetic_under_a_non_utf8_folder(odd_dir, bladder_frames):
    (odd_dir / "imgs").mkdir()
    for f in bladder_frames[:3]:
        shutil.copy(f, odd_dir / "imgs" / f.name)
    r = _endomix("clip", str(odd_dir / "imgs"), "--out", str(odd_dir / "clips"), "--seconds", "0.3",
                 "--source-fps", "10")
    assert r.returncode == 0, r.stderr
    assert (odd_dir / "clips" / "imgs_c0000" / "frames" / "000002.png").is_file()
    r = _endomix("build-synthetic", str(odd_dir / "clips"), "--out", str(odd_dir / "syn"), "--size", "64",
                 "--pairs-per-image", "1")
    assert r.returncode == 0, r.stderr
    r = _endomix("verify", str(odd_dir / "syn"), "--deep")
    assert r.returncode == 0, r.stderr
    shutil.copy(REPO.parent / "shared" / "data" / "surgery-video" / "short_source.mp4", odd_dir / "v.mp4")
    r = _endomix("clip", str(odd_dir / "v.mp4"), "--out", str(odd_dir / "vclips"))
    assert r.returncode == 2 and b"is not valid UTF-8" in r.stderr and b"Traceback" not in r.stderr


def test_simulate_and_match_inputs_under_a_non_utf8_folder(odd_dir):
    from endomix.simulate import SimulateConfig, load_ground_truth, simulate
    from matcher.inference import read_image

    cfg = SimulateConfig(frames=2, size=32, seed=0, scene="colon", video=False)
    simulate(odd_dir / "sim", cfg)
    gt = load_ground_truth(odd_dir / "sim")
    assert read_image(odd_dir / "sim" / "frames" / "000001.png").shape == (32, 32, 3)
    np.testing.assert_array_equal(gt.image(1), read_image(odd_dir / "sim" / "frames" / "000001.png"))
    with pytest.raises(InputError, match="not valid UTF-8"):
        simulate(odd_dir / "simv", SimulateConfig(frames=2, size=32, seed=0, scene="colon", video=True))
