"""Label accuracy by gap before and after track refinement, on an exported model (docs/sfm.md, "Long gaps:
track refinement").

Reads the COLMAP model a build exported (``DATASET/colmap/<clip_id>``; built with ``refine_tracks =
false`` or before the stage existed), labels it as it is and after ``refine.refine_model`` with the
recipe's settings (default SfmConfig, SIFT, max gap 20), and scores every label against the
simulator's exact ground truth with the audit's ``pair_errors`` (what ``endomix audit --ground-truth``
does: the "before" rows equal that command's figures for the build). Prints a table by gap and
writes ``--json``. No matching or mapping: minutes, not the build's quarter hour.

    python benchmarks/checks/refine_tracks_accuracy.py --model colon21/sfm/colmap/video_c0000 \\
        --clip colon21/clips/video_c0000 --sim colon21/sim --json colon21/refine.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from endomix.config import override
from endomix.geometry import erode_mask
from endomix.ingest.clips import load_clip
from endomix.labels.readers import get_reader
from endomix.labels.sfm.colmap import load_model
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.labels import label_model
from endomix.labels.sfm.refine import refine_model
from endomix.report.audit import GT_UNSCORABLE, AuditConfig, GroundTruth, pair_errors

GAPS = ((1, 5), (6, 10), (11, 20), (1, 20))


def score(model, clip, gt, mask, cfg) -> dict:
    """Every label of ``model`` scored against the ground truth, by gap bucket."""
    lab = label_model(model, mask, cfg.labels, 0, None)
    sfi = np.asarray(clip.source_frame_indices)
    w, h = clip.meta["size"]
    w0, h0 = gt.seq.size
    errs, status, gaps = [], [], []
    for p, (a, b) in enumerate(lab.pairs):
        fs, ft = int(model.frame_ids[a]), int(model.frame_ids[b])
        e, st = pair_errors(lab.correspondences[p], gt, int(sfi[fs]), int(sfi[ft]), w / w0, h / h0, AuditConfig())
        errs.append(e)
        status.append(st)
        gaps.append(np.full(len(e), ft - fs))
    e, st, g = np.concatenate(errs), np.concatenate(status), np.concatenate(gaps)
    ok = st != GT_UNSCORABLE
    pair_gap = np.array([model.frame_ids[b] - model.frame_ids[a] for a, b in lab.pairs])
    rows = {}
    for lo, hi in GAPS:
        m = (g >= lo) & (g <= hi)
        n_pairs = int(((pair_gap >= lo) & (pair_gap <= hi)).sum())
        rows[f"{lo}-{hi}"] = {
            "pairs": n_pairs, "labels": int(m.sum()), "per_pair": float(m.sum() / max(n_pairs, 1)),
            "scored_within_3px": float(np.mean(e[m & ok] <= 3)),
            "all_within_3px": float(np.mean(np.where(ok[m], e[m], np.inf) <= 3)),  # unscorable = miss
            "median_px": float(np.median(e[m & ok])), "unscorable": int((m & ~ok).sum()),
        }
    return {"points": int(len(model.points3D)), "reprojection_error": float(model.mean_reprojection_error),
            "focal": float(model.K[0, 0]), "by_gap": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="DATASET/colmap/<clip_id> of a build without refinement")
    ap.add_argument("--clip", required=True, help="the clip folder it was built from")
    ap.add_argument("--sim", required=True, help="the simulator's ground-truth folder of that clip")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    clip = load_clip(args.clip)
    w, h = clip.meta["size"]
    model = load_model(args.model, w, h)
    gt = GroundTruth(get_reader("generic")(Path(args.sim)))
    cfg = override(SfmConfig(), {"matching.matcher": "sift", "labels.max_gap": 20})
    mask = erode_mask(clip.fov_mask(), cfg.mask_erode_px)
    out = {"before": score(model, clip, gt, mask, cfg)}
    t0 = time.perf_counter()
    refined, stats = refine_model(model, [clip.read_frame(i) for i in range(clip.n_frames)], mask, cfg.refine, False,
                                  threads=cfg.labels.threads, device=cfg.device)
    out["refine_seconds"] = time.perf_counter() - t0
    out["refine_stats"] = stats
    out["after"] = score(refined, clip, gt, mask, cfg)
    print("| model | gap | <= 3 px scored / all | median px | labels per pair |")
    print("|---|---|---|---|---|")
    for tag in ("before", "after"):
        for k, r in out[tag]["by_gap"].items():
            print(f"| {tag} | {k} | {100 * r['scored_within_3px']:.2f} / {100 * r['all_within_3px']:.2f}% | "
                  f"{r['median_px']:.3f} | {r['per_pair']:.0f} |")
    f0, f1 = out["before"]["focal"], out["after"]["focal"]
    print(f"refinement: {out['refine_seconds']:.0f} s; focal {f0:.2f} -> {f1:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
