"""SIFT vs DISK+LightGlue vs ALIKED+LightGlue as build-sfm seeds, side by side, in one run.

For each data set and seed matcher: `build_sfm` into its own dataset folder, then the audit
(`endomix.report.audit.audit_dataset`, the scoring of `endomix audit --ground-truth`). Reported per
row: frames registered, labels per pair by gap bucket (1-5, 6-10, 11-20), label error against
ground truth where it exists (median, p95, within 1 and 3 px) and seconds per stage (load,
matching, mapping, labelling; from the build's own timing log).

Data sets: ``colon`` / ``bronchus`` (the simulator: ``--frames`` at ``--size``, seeds
``--colon-seed`` / ``--bronchus-seed``), ``bladder`` (the 11 real cystoscopy frames, no ground
truth) and ``simcol3d`` (the 10-frame SimCol3D sample, depth and poses as ground truth), both from
``../shared/data``. Results are appended to ``--json`` after every row, so a run stopped early
keeps what it measured; ``--table FILE.json`` prints the markdown table of an earlier run.

    OMP_NUM_THREADS=1 python benchmarks/speed/bench_seeds.py --work /tmp/seeds --json seeds.json
    python benchmarks/speed/bench_seeds.py --datasets bladder,simcol3d --matchers sift,aliked-lightglue
    python benchmarks/speed/bench_seeds.py --table seeds.json
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
SHARED = REPO.parent / "shared" / "data"
BUCKETS = ((1, 5), (6, 10), (11, 20))


def _write_clip(clip_dir: Path, frames: list[np.ndarray], mask: np.ndarray, clip_id: str, source: str) -> None:
    from tests.test_build_sfm import make_clip  # the documented clip layout, written by hand

    make_clip(clip_dir, frames, mask, clip_id, source)


def prepare(name: str, work: Path, frames: int, size: int, seeds: dict[str, int]) -> tuple[Path, Path | None, str]:
    """(clip folder, ground-truth folder or None, gt format) of one data set, created under ``work``."""
    import cv2

    clip_dir = work / name / "clip"
    gt, fmt = None, "generic"
    if name in ("colon", "bronchus"):
        from endomix.simulate.api import simulate
        from endomix.simulate.config import SimulateConfig

        sim = work / name / "sim"
        gt = sim
        if not (clip_dir / "clip.json").exists():
            simulate(sim, SimulateConfig(frames=frames, size=size, seed=seeds[name], scene=name, video=False),
                     overwrite=True)
            imgs = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in sorted((sim / "frames").glob("*.png"))]
            mask = cv2.imread(str(sim / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
            _write_clip(clip_dir, imgs, mask, f"{name}_c0000", str(sim))
    elif name == "bladder":
        if not (clip_dir / "clip.json").exists():
            paths = sorted((SHARED / "bladder-cystoscopy").glob("*.png"))
            imgs = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
            mask = np.stack(imgs).max(axis=0).max(axis=-1) > 20
            mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)).astype(bool)
            _write_clip(clip_dir, imgs, mask, "bladder_c0000", str(SHARED / "bladder-cystoscopy"))
    elif name == "simcol3d":
        gt, fmt = SHARED / "simcol3d-colon", "simcol3d"
        if not (clip_dir / "clip.json").exists():
            paths = sorted(gt.glob("FrameBuffer_*.png"))
            imgs = [cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for p in paths]
            _write_clip(clip_dir, imgs, np.ones(imgs[0].shape[:2], bool), "simcol3d_c0000", str(gt))
    else:
        raise SystemExit(f"unknown data set {name!r}")
    return clip_dir, gt, fmt


class _Seconds(logging.Handler):
    """Collects the per-stage seconds build-sfm logs for each clip."""

    pattern = re.compile(r"load ([\d.]+) s, matching ([\d.]+) s, mapping ([\d.]+) s, "
                         r"(?:refinement ([\d.]+) s, completion ([\d.]+) s, )?labelling ([\d.]+) s")

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.seconds: dict[str, float] = {}
        self.choice = ""

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        m = self.pattern.search(msg)
        if m:
            v = [float(x or 0) for x in m.groups()]
            # "mapping" here is the whole SfM: mapping, track refinement and completion
            self.seconds = {"load": v[0], "matching": v[1], "mapping": v[2] + v[3] + v[4], "labelling": v[5]}
        if "seed matcher" in msg:
            self.choice = msg.split("seed matcher", 1)[1].strip(": ")


def gap_buckets(dataset: Path) -> dict[str, float]:
    """Mean labels per labelled pair in each gap bucket (gaps in clip frame indices)."""
    from endomix.report.audit import iter_clips

    per: dict[str, list[int]] = {f"{a}-{b}": [] for a, b in BUCKETS}
    for clip in iter_clips(dataset):
        fid = np.asarray(clip.frame_ids)
        for p, (s, t) in enumerate(clip.pairs):
            gap = int(fid[int(t)] - fid[int(s)])
            n = int(clip.offsets[p + 1] - clip.offsets[p])
            for a, b in BUCKETS:
                if a <= gap <= b:
                    per[f"{a}-{b}"].append(n)
    return {k: (float(np.mean(v)) if v else 0.0) for k, v in per.items()}


def run_one(name: str, matcher: str, clip: Path, gt: Path | None, fmt: str, out: Path, args) -> dict:
    import shutil

    from endomix.config import override
    from endomix.errors import EndomixError
    from endomix.labels.sfm.build import build_sfm
    from endomix.labels.sfm.config import SfmConfig
    from endomix.report.audit import AuditConfig, audit_dataset

    ds = out / f"{name}-{matcher}"
    shutil.rmtree(ds, ignore_errors=True)
    cfg = override(SfmConfig(seed=0, device=args.device), {
        "matching.matcher": matcher, "labels.max_gap": 20, "matching.lightglue.max_keypoints": args.max_keypoints,
        "matching.hybrid_min_sift_matches": args.hybrid_min, "matching.hybrid_all_pairs": args.hybrid_all,
        # the pure learned seeds get the sparse graph; sift and sift+<learned> the default one
        **({"pairs.window": args.window, "pairs.long_gaps": tuple(args.long_gaps)}
           if matcher in ("disk-lightglue", "aliked-lightglue") or args.same_graph else {})})
    h = _Seconds()
    logging.getLogger("endomix").addHandler(h)
    t0 = time.perf_counter()
    union = "+" in matcher and (args.hybrid_all or args.hybrid_min >= 10**6)
    label = f"{matcher} (every pair)" if union else (f"{matcher} (< {args.hybrid_min})" if "+" in matcher else matcher)
    m = cfg.matching
    row: dict = {"data": name, "matcher": label, "window": cfg.pairs.window, "long_gaps": list(cfg.pairs.long_gaps),
                 "max_keypoints": m.lightglue.max_keypoints if matcher != "sift" else m.sift.max_keypoints}
    try:
        man = build_sfm([clip], ds, cfg, cache_dir=out / "cache" / f"{name}-{matcher}", keep_cache=True)
    except EndomixError as exc:
        row["error"] = str(exc)
        return row
    finally:
        logging.getLogger("endomix").removeHandler(h)
    row["wall_s"] = round(time.perf_counter() - t0, 1)
    row["seconds"] = h.seconds
    row["choice"] = man.get("seed_matcher", {}).get("reason")
    if man["failures"]:
        row["error"] = man["failures"][0]["reason"]
        return row
    res = audit_dataset(ds, [gt] if gt is not None else None, AuditConfig(gt_format=fmt))
    c = res.summary["clips"][0]
    ov = res.summary["overall"]
    row.update({"registered": c["registered"], "pairs": c["pairs"], "labels_per_pair": round(c["corr_per_pair"], 1),
                "by_gap": {k: round(v, 1) for k, v in gap_buckets(ds).items()}})
    if gt is not None:
        row.update({k: ov.get(f"err_{k}") for k in ("median", "p95", "within_1px", "within_3px")})
    return row


def table(rows: list[dict]) -> str:
    def f(v, p=2):
        return "-" if v is None else (f"{v:.{p}f}" if isinstance(v, float) else str(v))

    def pct(v):
        return "-" if v is None else f"{100 * v:.2f}%"

    head = ("| data | matcher | registered | labels/pair: gap 1-5 / 6-10 / 11-20 | median px | p95 px | <= 1 px | "
            "<= 3 px | s: load / matching / mapping / labelling |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['data']} | {r['matcher']} | failed: {r['error']} | | | | | | |")
            continue
        g = r["by_gap"]
        s = r.get("seconds") or {}
        lines.append(f"| {r['data']} | {r['matcher']} | {r['registered']} | {g['1-5']:.0f} / {g['6-10']:.0f} / "
                     f"{g['11-20']:.0f} | {f(r.get('median'), 3)} | {f(r.get('p95'))} | {pct(r.get('within_1px'))} | "
                     f"{pct(r.get('within_3px'))} | "
                     + " / ".join(f"{s.get(k, 0):.0f}" for k in ("load", "matching", "mapping", "labelling")) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", default="colon,bronchus,bladder,simcol3d")
    ap.add_argument("--matchers", default="sift,disk-lightglue,aliked-lightglue")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--colon-seed", type=int, default=0)
    ap.add_argument("--bronchus-seed", type=int, default=11)
    ap.add_argument("--max-keypoints", type=int, default=1024, help="learned seeds' keypoint budget")
    ap.add_argument("--hybrid-min", type=int, default=100, help="sift+<learned>: learned matching on pairs "
                    "with fewer SIFT matches")
    ap.add_argument("--hybrid-all", action="store_true", help="sift+<learned>: learned matching on every pair "
                    "(the union; auto on a GPU)")
    ap.add_argument("--window", type=int, default=1, help="learned seeds' sequential window")
    ap.add_argument("--long-gaps", type=lambda s: [int(v) for v in s.split(",")], default=[2, 4, 7, 10, 15, 20])
    ap.add_argument("--same-graph", action="store_true", help="also give SIFT the learned seeds' pair graph")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--work", type=Path, default=Path("bench-seeds"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--table", type=Path, default=None, help="print the table of an earlier --json and exit")
    args = ap.parse_args()
    if args.table:
        print(table(json.loads(args.table.read_text())["rows"]))
        return
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("endomix").setLevel(logging.INFO)
    args.work.mkdir(parents=True, exist_ok=True)
    seeds = {"colon": args.colon_seed, "bronchus": args.bronchus_seed}
    rows: list[dict] = []
    meta = {"command": " ".join(sys.argv), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "frames": args.frames, "size": args.size, "seeds": seeds}
    for name in args.datasets.split(","):
        clip, gt, fmt = prepare(name, args.work, args.frames, args.size, seeds)
        for matcher in args.matchers.split(","):
            row = run_one(name, matcher, clip, gt, fmt, args.work, args)
            rows.append(row)
            print(json.dumps(row), flush=True)
            if args.json:
                args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(table(rows))


if __name__ == "__main__":
    main()
