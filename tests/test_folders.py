"""Folders as a user has them: the frame-file rule, file-name frame numbers, build-sfm on a raw folder."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np

from endomix.ingest.clips import ClipConfig, make_clips
from endomix.ingest.decode import frame_files


def _write(path, img):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def test_frame_rule_picks_the_rgb_sequence_and_lists_the_rest(tmp_path):
    rng = np.random.default_rng(0)
    for n in (0, 7, 13):
        # SimCol3D's frames are 16-bit RGBA, its depth maps 16-bit 1-channel
        _write(tmp_path / f"FrameBuffer_{n:04d}.png", rng.integers(0, 65535, (16, 16, 4), dtype=np.uint16))
        _write(tmp_path / f"Depth_{n:04d}.png", rng.integers(0, 65535, (16, 16), dtype=np.uint16))
    _write(tmp_path / "mask.bmp", np.full((16, 16), 255, np.uint8))
    _write(tmp_path / "FrameBuffer_0013.jpg", np.zeros((16, 16, 3), np.uint8))  # another extension
    (tmp_path / "notes.txt").write_text("not an image")
    ff = frame_files(tmp_path)
    # 3 colour frames tie with 3 depth maps: the colour group wins
    assert [p.name for p in ff.frames] == ["FrameBuffer_0000.png", "FrameBuffer_0007.png", "FrameBuffer_0013.png"]
    assert ff.numbers == [0, 7, 13]
    assert sorted(p.name for p in ff.skipped) == sorted(
        ["Depth_0000.png", "Depth_0007.png", "Depth_0013.png", "mask.bmp", "FrameBuffer_0013.jpg"]
    )
    # numeric order, not name order; 7 and 007 are one frame
    for name in ("2.png", "10.png", "007.png", "7.png"):
        _write(tmp_path / "n" / name, np.zeros((4, 4, 3), np.uint8))
    ff = frame_files(tmp_path / "n")
    assert ff.numbers == [2, 7, 10] and len(ff.skipped) == 1


def test_clip_keeps_file_name_frame_numbers(tmp_path):
    rng = np.random.default_rng(1)
    nums = [0, 7, 13, 28, 35]
    for n in nums:
        _write(tmp_path / "seq" / f"case_frame_{n:04d}.png", rng.integers(0, 255, (32, 32, 3), dtype=np.uint8))
    _write(tmp_path / "seq" / "mask.bmp", np.full((32, 32), 255, np.uint8))
    rep = make_clips([tmp_path / "seq"], tmp_path / "clips", ClipConfig(seconds=5 / 30, fps=30, source_fps=30))
    assert rep.clips == ["seq_c0000"] and rep.inputs[0]["skipped_files"] == ["mask.bmp"]
    meta = json.loads((tmp_path / "clips" / "seq_c0000" / "clip.json").read_text())
    assert meta["source_frame_numbers"] == nums and meta["source_frame_indices"] == [0, 1, 2, 3, 4]


def test_build_sfm_takes_an_image_folder_directly(tmp_path, bladder_frames):
    """The 11 real bladder frames (numbers 0000-0151) plus a mask.bmp, given to build-sfm as a folder."""
    from endomix.config import override
    from endomix.labels.sfm.build import build_sfm
    from endomix.labels.sfm.config import SfmConfig
    from endomix.report.stats import dataset_stats

    folder = tmp_path / "bladder"
    folder.mkdir()
    for p in bladder_frames:
        os.symlink(p, folder / p.name)
    _write(folder / "mask.bmp", np.full((350, 350), 255, np.uint8))
    cfg = override(SfmConfig(seed=0), {"matching.matcher": "sift", "labels.max_gap": 10})
    man = build_sfm([folder], tmp_path / "ds", cfg)
    assert man["totals"]["clips"] == 1 and not man["failures"]
    meta = json.loads((tmp_path / "ds" / "clips" / "bladder_c0000" / "clip.json").read_text())
    assert meta["n_frames"] == 11 and meta["source_frame_numbers"][-1] == 151
    st = dataset_stats(tmp_path / "ds")["domains"]["endoscopy"]
    # gaps are in file-name frame numbers: 11 frames 0..151 apart, not clip indices 1..10
    assert st["frame_gap"]["max"] > 20 and st["frame_gap"]["min"] >= 6, st["frame_gap"]
    assert st["label_quality"]["labels"] == man["totals"]["correspondences"]


def test_frame_rule_on_the_real_simcol3d_folder(shared_data):
    """Its RGBA frames and 16-bit depth maps tie at 10 files each: the frames win."""
    ff = frame_files(shared_data / "simcol3d-colon")
    assert [p.name for p in ff.frames] == [f"FrameBuffer_{i:04d}.png" for i in range(10)]
    assert ff.numbers == list(range(10)) and len(ff.skipped) == 10
    assert all(p.name.startswith("Depth_") for p in ff.skipped)
