"""Calibrate the self-audit against the simulator (docs/audit.md, "Calibration").

For every ``ROOT/<name>/sim`` (an ``endomix simulate`` output) with datasets ``ROOT/<name>/sfm_<mode>``
(``build-sfm`` outputs of its clip), every label is scored against the exact ground truth and set
next to what the self-audit sees without it: per pair and per clip, the observed-keypoint residual
p95 and the share of labels observed in both frames. Writes ``calibration.json`` and the plot, and
prints the residual p95 limit per image size (``AuditConfig.residual_p95_limits``): 1.1 x the largest
clip p95 of the default labelling at that size or any smaller one (residuals do not shrink with size).

    endomix simulate --out cal/colon31/sim --frames 40 --size 192 --scene colon --seed 31 --video
    endomix clip cal/colon31/sim/video.mp4 --out cal/colon31/clips --seconds 40 --keep-tail
    endomix build-sfm cal/colon31/clips --out cal/colon31/sfm_default --matcher sift --max-gap 20
    (the 256 and 384 px sets: --frames 60 --size 256 and --frames 40 --size 384, clip --size N)
    python benchmarks/checks/self_audit_calibration.py cal --plot docs/img/self_audit_calibration.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from endomix.report.audit import GT_UNSCORABLE, AuditConfig, GroundTruth, _open_gt, gt_frame_indices, iter_clips
from endomix.report.audit import pair_errors as score_pair


def collect(root: Path) -> dict:
    cfg = AuditConfig()
    pairs, clips = [], []
    for sim in sorted(root.glob("*/sim")):
        gt = GroundTruth(_open_gt(sim, "generic"))
        for ds in sorted(sim.parent.glob("sfm_*")):
            for clip in iter_clips(ds):
                q = clip.corr_quality
                gidx = gt_frame_indices(clip)
                sx, sy = clip.width / gt.seq.size[0], clip.height / gt.seq.size[1]
                ok_all, e_all, r_all, o_all = [], [], [], []
                for p in range(len(clip.pairs)):
                    s, t = (int(v) for v in clip.pairs[p])
                    e, st = score_pair(clip.corr_of(p), gt, int(gidx[s]), int(gidx[t]), sx, sy, cfg)
                    o0, o1 = clip.offsets[p], clip.offsets[p + 1]
                    r = np.concatenate([q["residual_s_px"][o0:o1], q["residual_t_px"][o0:o1]])
                    r = r[np.isfinite(r)]
                    ok = st != GT_UNSCORABLE
                    pairs.append({"clip": f"{sim.parent.name}/{ds.name}",
                                  "gap": int(clip.frame_ids[t] - clip.frame_ids[s]),
                                  "residual_p95": float(np.percentile(r, 95)) if len(r) else None,
                                  "observed_both": float(np.mean(q["observed"][o0:o1] == 3)),
                                  "within_3px_scored": float(np.mean(e[ok] <= 3)) if ok.any() else None,
                                  "labels": int(ok.sum())})
                    ok_all.append(ok), e_all.append(e), r_all.append(r), o_all.append(q["observed"][o0:o1])
                ok, e, r, o = (np.concatenate(x) for x in (ok_all, e_all, r_all, o_all))
                clips.append({"clip": f"{sim.parent.name}/{ds.name}", "residual_median": float(np.median(r)),
                              "residual_p95": float(np.percentile(r, 95)), "observed_both": float(np.mean(o == 3)),
                              "within_3px_scored": float(np.mean(e[ok] <= 3)),
                              "focal": float(clip.K[0, 0, 0]), "focal_gt": float(gt.seq.K[0, 0] * sx),
                              "size": [clip.width, clip.height], "frames": int(len(clip.frame_ids))})
    return {"pairs": pairs, "clips": clips, "limits": limits(clips), "observed_limits": observed_limits(clips)}


def limits(clips: list[dict]) -> list[list[float]]:
    """(image diagonal, limit) per calibrated size: 1.1 x the running maximum of the default clips' p95."""
    by_size: dict[float, float] = {}
    for c in clips:
        if "default" in c["clip"]:
            d = float(np.hypot(*c["size"]))
            by_size[d] = max(by_size.get(d, 0.0), c["residual_p95"])
    out, run = [], 0.0
    for d in sorted(by_size):
        run = max(run, by_size[d])
        out.append([d, round(1.1 * run, 2)])
    return out


def plot(d: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    P = [p for p in d["pairs"] if p["residual_p95"] is not None and p["within_3px_scored"] is not None]
    r = np.array([p["residual_p95"] for p in P])
    w = 100 * np.array([p["within_3px_scored"] for p in P])
    ob = 100 * np.array([p["observed_both"] for p in P])
    loose = np.array(["loose" in p["clip"] for p in P])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    kinds = (("default labelling", ~loose, "#3a7bd5"),
             ("loose (no affine / target-visibility check)", loose, "#d53a3a"))
    for lab, m, c in kinds:
        ax[0].scatter(r[m], w[m], s=4, alpha=0.35, c=c, label=lab)
        ax[1].scatter(ob[m], w[m], s=4, alpha=0.35, c=c, label=lab)
    sizes = sorted({c["size"][0] for c in d["clips"]})
    markers = dict(zip(sizes, "*PD^v", strict=False))
    for cl in d["clips"]:
        ax[0].scatter(cl["residual_p95"], 100 * cl["within_3px_scored"], marker=markers[cl["size"][0]], s=110,
                      c="#7a0000" if "loose" in cl["clip"] else "k")
    by_limit: dict[float, list[int]] = {}
    for (_diag, lim), n in zip(d["limits"], sizes, strict=False):
        by_limit.setdefault(lim, []).append(n)
    for lim, ns in by_limit.items():
        ax[0].axvline(lim, color="0.4", ls="--", lw=0.8)
        ax[0].text(lim, 62, f" limit at {', '.join(map(str, ns))} px: {lim:g}", fontsize=7, color="0.3",
                   rotation=90, va="bottom")
    for a in ax:
        a.axhline(99, color="grey", ls=":", lw=0.8)
        a.set_ylim(50, 100.5)
        a.set_ylabel("labels within 3 px of ground truth (%)")
        a.legend(loc="lower right", fontsize=8)
    ax[0].set_xlabel("self-audit: observed-keypoint residual p95 of the pair (px)")
    ax[0].set_title("per pair (dots); per clip: " + ", ".join(f"{m} {n} px" for n, m in markers.items()))
    ax[1].set_xlabel("self-audit: labels observed in both frames (%)")
    ax[1].set_title("per pair")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def observed_limits(clips: list[dict]) -> list[list[float]]:
    """(image diagonal, limit) per calibrated size: 0.9 x the running minimum (from the largest size
    down) of the default clips' observed-in-both share, so a smaller clip never gets a looser limit."""
    by_size: dict[float, float] = {}
    for c in clips:
        if "default" in c["clip"] and c["observed_both"] is not None:
            d = float(np.hypot(*c["size"]))
            by_size[d] = min(by_size.get(d, 1.0), c["observed_both"])
    out, run = [], 1.0
    for d in sorted(by_size, reverse=True):
        run = min(run, by_size[d])
        out.append([d, round(0.9 * run, 3)])
    return out[::-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--replot", action="store_true", help="plot ROOT/calibration.json of an earlier run")
    a = ap.parse_args()
    if a.replot:
        d = json.loads((a.root / "calibration.json").read_text())
    else:
        d = collect(a.root)
        (a.root / "calibration.json").write_text(json.dumps(d, indent=1))
    for c in d["clips"]:
        print(json.dumps(c))
    print("residual p95 limits (image diagonal px, limit px):", d["limits"])
    if "observed_limits" in d:
        print("observed-in-both limits (image diagonal px, share):", d["observed_limits"])
    if a.plot:
        plot(d, a.plot)


if __name__ == "__main__":
    main()
