"""Where do a depth dataset's images put the principal point? A photometric check of the pixel convention.

Frame t is warped into frame s through the ground-truth depth of s and the poses, for principal points
in a sweep, and scored by the mean local zero-normalised cross-correlation (9x9 windows) on textured
pixels whose target depth agrees: invariant to the gain of an endoscope's light, which moves with the
camera and makes plain photometric error useless here. Pixel grids, depth and warps all use integer
pixel centres, so the peak is the principal point in our convention (docs/conventions.md). On the
simulator (exact depth and poses) it recovers (W - 1) / 2 to 0.02 px; docs/depth.md has the SimCol3D
figures. Run from the repo root:

    PYTHONPATH=$PWD python benchmarks/checks/check_principal_point.py ../shared/data/simcol3d-colon --format simcol3d
    PYTHONPATH=$PWD python benchmarks/checks/check_principal_point.py SIM --format generic   # endomix simulate output
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np


def zncc_agreement(seq, c: tuple[float, float], pairs: list[tuple[int, int]]) -> float:
    """Mean over ``pairs`` (s, t) of the mean local ZNCC between frame s and frame t warped into s
    with principal point ``c`` (``seq`` is an ``endomix.labels.readers`` DepthSequence)."""
    f = seq.K[0, 0]

    def box(x):
        return cv2.boxFilter(x, -1, (9, 9), borderType=cv2.BORDER_REFLECT)

    scores = []
    for s, t in pairs:
        a = cv2.cvtColor(seq.read_frame(s), cv2.COLOR_RGB2GRAY).astype(np.float32)
        b = cv2.cvtColor(seq.read_frame(t), cv2.COLOR_RGB2GRAY).astype(np.float32)
        z, zt = seq.read_depth(s).astype(np.float64), seq.read_depth(t).astype(np.float32)
        h, w = a.shape
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        T = seq.cam_from_world[t] @ np.linalg.inv(seq.cam_from_world[s])
        with np.errstate(invalid="ignore"):
            X = np.stack([(xs - c[0]) / f * z, (ys - c[1]) / f * z, z], -1) @ T[:3, :3].T + T[:3, 3]
            u = (X[..., 0] / X[..., 2] * f + c[0]).astype(np.float32)
            v = (X[..., 1] / X[..., 2] * f + c[1]).astype(np.float32)
            ok = (z > 0) & (X[..., 2] > 0) & (u > 8) & (u < w - 9) & (v > 8) & (v < h - 9)
            ok &= np.abs(cv2.remap(zt, u, v, cv2.INTER_LINEAR) - X[..., 2]) < 0.02 * X[..., 2]
        bw = cv2.remap(b, u, v, cv2.INTER_LINEAR)
        ma, mb = box(a), box(bw)
        va, vb = box(a * a) - ma * ma, box(bw * bw) - mb * mb
        zncc = (box(a * bw) - ma * mb) / np.sqrt(np.maximum(va * vb, 1e-6))
        ok = cv2.erode(ok.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool) & (va > 4)
        scores.append(float(np.mean(zncc[ok])))
    return float(np.mean(scores))


def sweep(seq, pairs, centre: float, half: float = 3.5, step: float = 0.5) -> dict[str, object]:
    """Scores for cx = cy = c, cx alone and cy alone (the other at ``centre``), and each peak
    (the vertex of a parabola through the best 7 points)."""
    cs = centre + np.arange(-half, half + 1e-9, step)
    out: dict[str, object] = {}
    for name in ("c", "cx", "cy"):
        r = np.array([zncc_agreement(seq, (c, c) if name == "c" else (c, centre) if name == "cx" else (centre, c),
                                     pairs) for c in cs])
        i = int(np.argmax(r))
        sel = slice(max(0, i - 3), i + 4)
        q = np.polyfit(cs[sel], r[sel], 2)
        out[name] = {"c": cs.tolist(), "score": r.round(5).tolist(), "peak": round(float(-q[1] / (2 * q[0])), 3)}
    return out


def main() -> None:
    from endomix.labels.readers import get_reader

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root")
    ap.add_argument("--format", default="simcol3d")
    ap.add_argument("--frames", type=int, default=10, help="use the first N frames")
    ap.add_argument("--gaps", default="3:9", help="MIN:MAX frame gap of the pairs (both directions)")
    a = ap.parse_args()
    seq = get_reader(a.format)(a.root)
    n = min(a.frames, seq.n_frames)
    g0, g1 = (int(x) for x in a.gaps.split(":"))
    pairs = [(s, t) for s in range(n) for t in range(n) if g0 <= abs(t - s) <= g1]
    print(f"reader principal point ({seq.K[0, 2]}, {seq.K[1, 2]}), {len(pairs)} pairs")
    for name, r in sweep(seq, pairs, float(seq.K[0, 2])).items():
        print(name, "peak", r["peak"], " ".join(f"{c:g}:{s:.4f}" for c, s in zip(r["c"], r["score"], strict=True)))


if __name__ == "__main__":
    main()
