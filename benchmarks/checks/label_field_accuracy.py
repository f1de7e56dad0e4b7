"""How far the interpolated label field (matcher.eval.groundtruth, kind "labels") is from exact ground truth.

On a simulated clip (exact depth and poses), ``--labels`` exact correspondences per pair (about the
density of the bladder SfM labels) define the field; it is compared with the exact transfer at 3000
other scorable points, for several ``max_edge`` values. Prints the share scorable and the median, p90
and p99 errors (px) per gap and edge.

    endomix simulate --out sim/bronchus9 --frames 60 --size 256 --scene bronchus --seed 9 --no-video
    python benchmarks/checks/label_field_accuracy.py sim/bronchus9
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sim", type=Path)
    ap.add_argument("--labels", type=int, default=150)
    ap.add_argument("--gaps", default="2,6,12")
    ap.add_argument("--edges", default="12,24,32,48")
    a = ap.parse_args()
    from endomix.geometry import relative_pose
    from endomix.labels.readers import get_reader
    from matcher.eval.groundtruth import PairTruth, shared_grid

    seq = get_reader("generic")(a.sim)
    rng = np.random.default_rng(0)
    m = seq.fov_mask
    for gap in (int(g) for g in a.gaps.split(",")):
        for edge in (float(e) for e in a.edges.split(",")):
            errs, cov = [], []
            for s in range(0, seq.n_frames - gap, max(1, (seq.n_frames - gap) // 3))[:3]:
                t = s + gap
                exact = PairTruth("depth", mask_s=m, mask_t=m, depth_s=seq.read_depth(s).astype(float),
                                  depth_t=seq.read_depth(t).astype(float), K_s=seq.K, K_t=seq.K,
                                  T_ts=relative_pose(seq.cam_from_world[s], seq.cam_from_world[t]))
                xy = shared_grid(m, 1.0)
                xt, ok = exact.transfer(xy)
                pool = np.flatnonzero(ok)
                lab = rng.choice(pool, min(a.labels, len(pool)), replace=False)
                field = PairTruth("labels", mask_s=m, mask_t=m, corr=np.concatenate([xy[lab], xt[lab]], 1),
                                  max_edge=edge)
                q = rng.choice(pool, min(3000, len(pool)), replace=False)
                est, fok = field.transfer(xy[q])
                errs.append(np.linalg.norm(est[fok] - xt[q][fok], axis=1))
                cov.append(fok.mean())
            e = np.concatenate(errs)
            print(f"gap {gap:>3} max_edge {edge:>4g} px: scorable {100 * np.mean(cov):4.0f}%  median "
                  f"{np.median(e):.2f}  p90 {np.percentile(e, 90):.2f}  p99 {np.percentile(e, 99):.2f} px")


if __name__ == "__main__":
    main()
