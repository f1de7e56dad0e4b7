"""Agreement of two label sets of the same frames, e.g. labels from a reference reconstruction
(`build-sfm --from-model`) against labels from our own `build-sfm`.

    python benchmarks/checks/compare_label_sets.py DATASET_A DATASET_B [--k 8] [--json]

Clips are matched by their source (frame numbers where both have them, else source frame indices)
and pairs by their two source frames. For every label (x_s, x_t) of A in a pair that B labels too,
x_s is sent through the affine map fitted to B's k labels nearest x_s (within 5% of the long side;
``endomix.report.audit.local_affine_transfer``), and the distance to A's x_t is the disagreement, in
full-resolution px (the clips' ``original_size``) and clip px, pooled and by gap. Where B holds fewer
than 3 labels near x_s no distance is measured (counted as ``no_neighbours``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from endomix.geometry import scale_points  # noqa: E402
from endomix.report.audit import GAP_BINS, clip_meta, iter_clips, local_affine_transfer  # noqa: E402


def _source_ids(clip) -> list[int]:
    meta = clip_meta(clip.provenance)
    nums = meta.get("source_frame_numbers")
    if nums is not None and len(nums) == len(clip.frame_ids):
        return [int(n) for n in nums]
    return [int(i) for i in meta.get("source_frame_indices", clip.frame_ids)]


def _scale(clip) -> tuple[float, float]:
    meta = clip_meta(clip.provenance)
    orig = meta.get("original_size") or [clip.width, clip.height]
    return clip.width / float(orig[0]), clip.height / float(orig[1])


def _stats(d: np.ndarray) -> dict:
    if not len(d):
        return {"n": 0, "median": None, "within_1px": None, "within_3px": None, "p95": None}
    return {"n": int(len(d)), "median": float(np.median(d)), "p95": float(np.percentile(d, 95)),
            "within_1px": float(np.mean(d <= 1)), "within_3px": float(np.mean(d <= 3))}


def compare(a_path: str, b_path: str, k: int = 8, max_dist_frac: float = 0.05) -> dict:
    a_clips, b_clips = list(iter_clips(a_path)), list(iter_clips(b_path))
    full, clip_px, gaps = [], [], []
    pairs_common = no_nb = labels_a = 0
    for a in a_clips:
        ids_a = _source_ids(a)
        best = max(b_clips, key=lambda b: len(set(ids_a) & set(_source_ids(b))), default=None)
        if best is None or not set(ids_a) & set(_source_ids(best)):
            continue
        b = best
        ids_b = _source_ids(b)
        b_pairs = {(ids_b[int(s)], ids_b[int(t)]): p for p, (s, t) in enumerate(b.pairs)}
        sa, sb = _scale(a), _scale(b)
        for p, (s, t) in enumerate(a.pairs):
            key = (ids_a[int(s)], ids_a[int(t)])
            if key not in b_pairs:
                continue
            pairs_common += 1
            ca = a.corr_of(p).astype(np.float64)
            cb = b.corr_of(b_pairs[key]).astype(np.float64)
            labels_a += len(ca)
            # both in full-resolution px, then B's local affine at A's source points
            fa_s, fa_t = scale_points(ca[:, :2], 1 / sa[0], 1 / sa[1]), scale_points(ca[:, 2:], 1 / sa[0], 1 / sa[1])
            fb_s, fb_t = scale_points(cb[:, :2], 1 / sb[0], 1 / sb[1]), scale_points(cb[:, 2:], 1 / sb[0], 1 / sb[1])
            long_full = max(a.width / sa[0], a.height / sa[1])
            pred, _ = local_affine_transfer(fb_s, fb_t, fa_s, k, max_dist_frac * long_full)
            ok = np.all(np.isfinite(pred), axis=1)
            no_nb += int((~ok).sum())
            d = np.linalg.norm(pred[ok] - fa_t[ok], axis=1)
            full.append(d)
            clip_px.append(d * sa[0])
            gaps.append(np.full(len(d), key[1] - key[0]))
    full_a = np.concatenate(full) if full else np.zeros(0)
    clip_a = np.concatenate(clip_px) if clip_px else np.zeros(0)
    gap_a = np.concatenate(gaps) if gaps else np.zeros(0, np.int64)
    by_gap = []
    for lo, hi in GAP_BINS:
        sel = (gap_a >= lo) & (gap_a <= (hi if hi is not None else np.iinfo(np.int64).max))
        if sel.any():
            by_gap.append({"gap": f"{lo}-{hi}" if hi is not None else f">={lo}", "full_px": _stats(full_a[sel]),
                           "clip_px": _stats(clip_a[sel])})
    return {"a": str(a_path), "b": str(b_path), "k": k, "pairs_common": pairs_common, "labels_a": labels_a,
            "no_neighbours": no_nb, "full_px": _stats(full_a), "clip_px": _stats(clip_a), "by_gap": by_gap}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    r = compare(args.a, args.b, args.k)
    if args.json:
        print(json.dumps(r, indent=2))
        return
    print(f"A {r['a']}\nB {r['b']}\n{r['pairs_common']} common pairs, {r['labels_a']} labels of A, "
          f"{r['no_neighbours']} without B labels near")

    def line(name: str, s: dict) -> str:
        if not s["n"]:
            return f"{name:>6}: -"
        return (f"{name:>6}: n {s['n']}, median {s['median']:.3f}, p95 {s['p95']:.2f}, within 1 px "
                f"{100 * s['within_1px']:.1f}%, within 3 px {100 * s['within_3px']:.1f}%")

    print("full-resolution px:")
    print(line("all", r["full_px"]))
    for g in r["by_gap"]:
        print(line(g["gap"], g["full_px"]))
    print(f"clip px: median {r['clip_px']['median']}, within 1 px {r['clip_px']['within_1px']}")


if __name__ == "__main__":
    main()
