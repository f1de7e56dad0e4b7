"""Shared test fixtures: the real data folder and small helpers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Tests must not fight over the two cores, and results must not depend on thread scheduling.
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The read-only real data folder (../shared/data); tests read it in place."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def bladder_frames(shared_data: Path) -> list[Path]:
    """The 11 real cystoscopy frames, sorted by frame number."""
    return sorted((shared_data / "bladder-cystoscopy").glob("*.png"))


@pytest.fixture(scope="session")
def sim24(tmp_path_factory):
    """The simulator's 24-frame 160 px colon clip (seed 1; true f = 54 px, FOV 110 deg), simulated once:
    (folder, RGB frames, bool FOV mask). The intrinsics and SfM-speed tests match it their own ways."""
    import cv2

    from endomix.simulate.api import simulate
    from endomix.simulate.config import SimulateConfig

    sim = tmp_path_factory.mktemp("sim24") / "sim"
    simulate(sim, SimulateConfig(frames=24, size=160, seed=1, video=False), threads=1)
    frames = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in sorted((sim / "frames").glob("*.png"))]
    mask = cv2.imread(str(sim / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    return sim, frames, mask
