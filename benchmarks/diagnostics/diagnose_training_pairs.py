"""Are a recipe's training pairs right, and has a checkpoint learned "nothing moved"? (docs/results.md)

Two checks on the pairs exactly as training sees them (``build_stage_data`` of the recipe's first
stage: resized, augmented, sampled):

1. *Label agreement*, per domain: the normalised cross-correlation (NCC) of the 9x9 grey patch
   around each source label with the patch around its target label, against the patch at a random
   target point, at the source position (the identity), and at the target label with x and y
   swapped. A coordinate bug (scale, swap, frame, half pixel) shows as label NCC near the random one.
   Also the median label displacement and the share of labels within 3 / 10 px of their source
   position (what the identity gets right).
2. *Shortcut probe* (``--checkpoint``, repeatable; ``init`` = the recipe's untrained model): on the
   pairs of ``--probe-data`` whose labels moved more than 10 px, the share of predicted matches
   (heatmap argmax) within 3 px of the *source* position, next to the share within 3 px of the label.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/diagnostics/diagnose_training_pairs.py \\
        --config pipelines/experiment_b.toml \\
        --data D1 --data D2 ... [--probe-data HELDOUT --checkpoint init --checkpoint runs/b/stage-mix.pt] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import torch

R = 4  # patch radius (px at the model input)


def patches(img: torch.Tensor, pts: np.ndarray) -> np.ndarray:
    """(N, (2R+1)^2) grey patches of a (3, S, S) image in [0, 1] around (N, 2) points (bilinear)."""
    g = cv2.cvtColor(np.ascontiguousarray(img.permute(1, 2, 0).numpy(), np.float32), cv2.COLOR_RGB2GRAY)
    offs = np.arange(-R, R + 1, dtype=np.float32)
    out = []
    for x, y in pts:
        mx, my = (m.astype(np.float32) for m in np.meshgrid(x + offs, y + offs))
        out.append(cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).ravel())
    return np.array(out).reshape(len(pts), -1)


def ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a - a.mean(1, keepdims=True)
    b = b - b.mean(1, keepdims=True)
    return (a * b).sum(1) / np.sqrt((a * a).sum(1) * (b * b).sum(1) + 1e-12)


def label_agreement(ds, n_items: int, seed: int = 0) -> dict[str, dict[str, float]]:
    """Median NCC (label, random, identity, swapped), displacement and identity hits per domain."""
    rng = np.random.default_rng(seed)
    acc: dict[str, dict[str, list]] = {}
    for pos in rng.permutation(len(ds))[:n_items]:
        it = ds[int(pos)]
        v = it["valid"].numpy()
        if not v.any():
            continue
        ps, pt = it["pts_s"].numpy()[v], it["pts_t"].numpy()[v]
        size = it["image_s"].shape[-1]
        a = patches(it["image_s"], ps)
        rand = rng.uniform(R, size - 1 - R, size=pt.shape)
        d = acc.setdefault(it["domain_name"], {k: [] for k in ("label", "random", "identity", "swapped", "disp")})
        d["label"] += list(ncc(a, patches(it["image_t"], pt)))
        d["random"] += list(ncc(a, patches(it["image_t"], rand)))
        d["identity"] += list(ncc(a, patches(it["image_t"], ps)))
        d["swapped"] += list(ncc(a, patches(it["image_t"], pt[:, ::-1])))
        d["disp"] += list(np.linalg.norm(pt - ps, axis=1))
    out = {}
    for dom, d in sorted(acc.items()):
        disp = np.array(d["disp"])
        out[dom] = {"labels": len(disp), **{f"ncc_{k}": float(np.median(d[k])) for k in
                                            ("label", "random", "identity", "swapped")},
                    "median_disp_px": float(np.median(disp)), "within3_pct": float(100 * np.mean(disp <= 3)),
                    "within10_pct": float(100 * np.mean(disp <= 10))}
    return out


@torch.no_grad()
def shortcut_probe(model, loader) -> dict[str, float]:
    """On labels that moved > 10 px: % of predictions within 3 px of the source position / of the label."""
    from matcher.metrics import point_errors, predict_targets

    model.eval()
    at_src = at_label = total = 0
    for b in loader:
        desc_s, desc_t = model(b["image_s"], b["image_t"], scales=(1,))
        pred = predict_targets(desc_s[1], desc_t[1], b["pts_s"], b["mask_t"])
        v = b["valid"]
        moved = point_errors(b["pts_s"], b["pts_t"])[v] > 10
        at_src += int((point_errors(pred, b["pts_s"])[v][moved] <= 3).sum())
        at_label += int((point_errors(pred, b["pts_t"])[v][moved] <= 3).sum())
        total += int(moved.sum())
    n = max(total, 1)
    return {"points": total, "at_source_pct": 100 * at_src / n, "at_label_pct": 100 * at_label / n}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, type=Path)
    ap.add_argument("--data", action="append", type=Path, required=True)
    ap.add_argument("--items", type=int, default=400, help="training items drawn for the label check")
    ap.add_argument("--probe-data", type=Path, help="held-out dataset for the shortcut probe")
    ap.add_argument("--checkpoint", action="append", default=[], help="'init' or a checkpoint (repeatable)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from matcher.train import RunOptions, Trainer, build_stage_data, load_model_from_checkpoint, load_train_config

    cfg = load_train_config(a.config)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, a.data, Path(tmp) / "run", RunOptions(device="cpu"))
        report: dict = {"label_agreement": label_agreement(
            build_stage_data(cfg, cfg.stages[0], trainer.data, trainer.dist).train, a.items)}
        if a.probe_data and a.checkpoint:
            loader = build_stage_data(cfg, cfg.stages[0], trainer.data, trainer.dist, (a.probe_data,)).val_loader
            report["probe"] = {}
            for ck in a.checkpoint:
                model = trainer.model if ck == "init" else load_model_from_checkpoint(Path(ck), "cpu")[0]
                report["probe"][ck] = shortcut_probe(model, loader)
    if a.json:
        print(json.dumps(report, indent=1))
        return 0
    print("| domain | labels | NCC label | NCC random | NCC identity | NCC x/y swapped | median disp px | "
          "within 3 px | within 10 px |\n|---|---|---|---|---|---|---|---|---|")
    for dom, r in report["label_agreement"].items():
        print(f"| {dom} | {r['labels']} | {r['ncc_label']:.3f} | {r['ncc_random']:.3f} | {r['ncc_identity']:.3f} | "
              f"{r['ncc_swapped']:.3f} | {r['median_disp_px']:.1f} | {r['within3_pct']:.1f} | "
              f"{r['within10_pct']:.1f} |")
    for ck, r in report.get("probe", {}).items():
        print(f"{ck}: {r['points']} labels moved > 10 px; predictions within 3 px of the source position "
              f"{r['at_source_pct']:.1f} %, of the label {r['at_label_pct']:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
