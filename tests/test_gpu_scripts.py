"""The GPU benchmark scripts stay runnable: on a machine without CUDA each prints one line and exits
with status 2 (no traceback), and the prepared run (gpu_all.sh) passes that status on."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA exit; a GPU runs the benchmark")
@pytest.mark.parametrize("script", ["gpu_train.py", "gpu_match.py", "gpu_sfm.py"])
def test_gpu_script_exits_with_one_line_without_cuda(script):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "gpu" / script)], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "no CUDA GPU" in lines[0] and "Traceback" not in r.stderr


def test_bench_match_knows_the_gpu_configs():
    sys.path[:0] = [str(REPO / "benchmarks" / "speed"), str(REPO / "benchmarks" / "gpu")]
    from bench_match import CONFIGS
    from gpu_match import DEFAULT_CONFIGS

    assert set(DEFAULT_CONFIGS.split(",")) <= set(CONFIGS)
    assert {"base-dense", "loftr", "disk-lightglue"} <= set(DEFAULT_CONFIGS.split(","))
