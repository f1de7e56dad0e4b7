"""Two or more loss curves of benchmarks/speed/profile_train_step.py --losses, on one plot (issue 21 §2:
a faster step must give the same loss curve).

    python benchmarks/speed/plot_step_losses.py before.json after.json --labels before,after --out curve.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--labels", default="", help="comma-separated names, one per run (default: file stems)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = a.labels.split(",") if a.labels else [r.stem for r in a.runs]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    curves = []
    for run, label in zip(a.runs, labels, strict=True):
        steps = json.loads(run.read_text())["steps"]
        x, y = [s["step"] for s in steps], [s["loss"] for s in steps]
        curves.append(y)
        ax.plot(x, y, label=label, alpha=0.8)
        ax2.plot(x, [s["seconds"] for s in steps], label=label, alpha=0.8)
    ax.set(xlabel="step", ylabel="training loss", title="loss per step")
    ax2.set(xlabel="step", ylabel="seconds", title="seconds per step (MGDA solves: the peaks)")
    for axis in (ax, ax2):
        axis.grid(alpha=0.3)
        axis.legend()
    if len(curves) >= 2:
        n = min(len(c) for c in curves)
        worst = max(abs(c[i] - curves[0][i]) / max(abs(curves[0][i]), 1e-12) for c in curves[1:] for i in range(n))
        print(f"largest relative loss difference against {labels[0]} over {n} steps: {worst:.2e}")
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"plot: {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
