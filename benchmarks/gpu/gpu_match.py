"""The GPU variant of bench_match.py: matches per second of EndoMatcher (base, dense and coarse-to-fine)
against LoFTR and DISK + LightGlue at 384x384 on CUDA, with peak GPU memory.

Exits with a one-line message (status 2) where no CUDA GPU is visible, or where kornia or the DISK +
LightGlue weights are missing (`benchmarks/gpu/gpu_prepare.sh` gathers them to carry to a GPU machine).

    python benchmarks/gpu/gpu_match.py                      # the default configs, 20 timed pairs
    python benchmarks/gpu/gpu_match.py --configs base-dense,loftr --pairs 5
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

DEFAULT_CONFIGS = "base-dense,base-coarse-to-fine,loftr,disk-lightglue"


def main() -> None:
    import torch

    if not torch.cuda.is_available():
        print("gpu_match.py: no CUDA GPU visible to torch; run benchmarks/speed/bench_match.py for CPU figures",
              file=sys.stderr)
        sys.exit(2)
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from endomix import weights

    if importlib.util.find_spec("kornia") is None or weights.find("disk-lightglue") is None:
        print("gpu_match.py: kornia or the DISK + LightGlue weights are missing (LoFTR and DISK need them): "
              "run benchmarks/gpu/gpu_prepare.sh here and carry .gpu to the GPU machine", file=sys.stderr)
        sys.exit(2)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "speed"))
    from bench_match import main as bench_main

    argv = sys.argv[1:]
    if not any(a.startswith("--configs") for a in argv):
        argv = ["--configs", DEFAULT_CONFIGS, *argv]
    if not any(a.startswith("--pairs") for a in argv):
        argv = ["--pairs", "20", *argv]
    bench_main(argv, device="cuda")


if __name__ == "__main__":
    main()
