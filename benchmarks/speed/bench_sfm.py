"""Seconds per clip for each build-sfm stage (matching, mapping, labelling) and peak memory.

The clip comes from the simulator (150 frames at 384x384 by default, like the paper's 5 s clips).
Each matcher runs in its own process so its peak RSS is its own. LoFTR runs with random weights
(speed only; its matches are meaningless, so its mapping usually fails and is reported as such).
LoFTR on 150 frames takes many minutes on a small CPU: ``--loftr-frames N`` matches only the first
N frames and extrapolates the matching time per pair to the full clip's pair count (said so in the
output).

    python benchmarks/speed/bench_sfm.py                       # 150 frames, 384 px, sift and loftr
    python benchmarks/speed/bench_sfm.py --frames 40 --size 256 --matchers sift

``--recipes before,after`` instead times whole ``reconstruct_clip`` runs (the builder's per-clip
work: load, matching, mapping, labelling) of named SIFT recipes one after the other on the same
clip, each in its own process, and scores every label against the simulator's exact ground truth
(the audit's ``pair_errors``): ``before`` is the original path (per-pair OpenCV BFMatcher, pairs
verified one at a time by pycolmap's shared-focal relative pose, incremental mapping with COLMAP's
BA ratios, pairs labelled in one thread), ``after`` today's defaults. ``loadavg`` is the machine's
1-minute load average (start and end of the run averaged).
On a shared machine compare rows of one run only. ``--clip``/``--sim`` reuse an existing clip
(e.g. one cut by ``endomix clip`` from the simulator's video) instead of simulating one.

    python benchmarks/speed/bench_sfm.py --recipes before,after --clip clips384/video_c0000 --sim sim384
    python benchmarks/speed/bench_sfm.py --compare-matching 40 --clip clips384/video_c0000
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def make_clip(sim_dir: Path, clip_dir: Path, frames: int, size: int, seed: int) -> None:
    import cv2

    from endomix.simulate.api import simulate
    from endomix.simulate.config import SimulateConfig

    simulate(sim_dir, SimulateConfig(frames=frames, size=size, seed=seed, video=False), overwrite=True)
    (clip_dir / "frames").mkdir(parents=True)
    for p in sorted((sim_dir / "frames").glob("*.png")):
        (clip_dir / "frames" / p.name).write_bytes(p.read_bytes())
    (clip_dir / "fov_mask.png").write_bytes((sim_dir / "fov_mask.png").read_bytes())
    meta = {"schema": "endomix.clip", "schema_version": 1, "clip_id": "sim_c0000", "source": str(sim_dir),
            "source_kind": "images", "start_s": 0.0, "end_s": frames / 30, "fps": 30.0, "n_frames": frames,
            "original_size": [size, size], "size": [size, size],
            "timestamps_s": [i / 30 for i in range(frames)], "source_frame_indices": list(range(frames)),
            "fov": {"method": "simulator"}}
    (clip_dir / "clip.json").write_text(json.dumps(meta))
    assert cv2.imread(str(clip_dir / "fov_mask.png")) is not None


def _stages(clip_dir: str, matcher: str, n_frames: int | None, q: mp.Queue) -> None:
    from endomix.config import override
    from endomix.errors import EndomixError
    from endomix.features.matchers import make_matcher, match_clip
    from endomix.geometry import erode_mask
    from endomix.ingest.clips import load_clip
    from endomix.labels.sfm.colmap import parse_camera, reconstruct
    from endomix.labels.sfm.config import SfmConfig
    from endomix.labels.sfm.labels import label_model
    from endomix.labels.sfm.seed import seed_pairs

    cfg = override(SfmConfig(device="auto"), {"matching.matcher": matcher, "matching.loftr.allow_random": True,
                                              "matching.loftr.download": False})
    clip = load_clip(clip_dir)
    n = n_frames or clip.n_frames
    frames = [clip.read_frame(i) for i in range(n)]
    mask = clip.fov_mask()
    h, w = mask.shape
    pairs = seed_pairs(cfg, n)
    out: dict = {"matcher": matcher, "frames": n, "pairs": int(len(pairs))}
    m = make_matcher(cfg.matching, "cuda" if matcher != "sift" and _cuda() else "cpu", cfg.mask_erode_px, cfg.seed)
    t = time.perf_counter()
    graph = match_clip(m, frames, [mask] * n, pairs, cfg.matching.cell_px, cfg.mask_erode_px)
    out["matching_s"] = time.perf_counter() - t
    out["seed_matches"] = graph.num_matches
    try:
        t = time.perf_counter()
        model = reconstruct(graph, np.arange(n), w, h, parse_camera(cfg.intrinsics.camera, w, h), cfg.mapping,
                            seed=0)
        out["mapping_s"] = time.perf_counter() - t
        out["registered"] = int(len(model.frame_ids))
        t = time.perf_counter()
        lab = label_model(model, erode_mask(mask, cfg.mask_erode_px), cfg.labels, seed=0)
        out["labelling_s"] = time.perf_counter() - t
        out["labelled_pairs"] = int(len(lab.pairs))
        out["corr_per_pair_mean"] = lab.stats["corr_per_pair_mean"]
    except EndomixError as exc:
        out["mapping_s"] = time.perf_counter() - t
        out["failed"] = str(exc)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    q.put(out)


# Named SIFT recipes (SfmConfig overrides, endomix.config.override) for --recipes; "before" is the path
# before issue 11.
RECIPES = {
    "before": {"matching.sift.matching": "opencv", "mapping.verify_threads": 1, "mapping.verify_model": "shared_focal",
               "labels.threads": 1, "pairs.long_gap_step": 1, "mapping.mapper": "incremental",
               "mapping.ba_global_frames_ratio": 1.1, "mapping.ba_global_points_ratio": 1.1, "refine_tracks": False},
    "after": {},
    # the speed path alone, without issue 9's track refinement (on by default)
    "after-norefine": {"refine_tracks": False},
    "after-global": {"mapping.mapper": "global"},
    "after-keyframes": {"pairs.long_gap_step": 3},
}


def _whole(clip_dir: str, sim_dir: str, recipe: str, q: mp.Queue, profile: bool = False) -> None:
    from endomix.config import override
    from endomix.ingest.clips import load_clip
    from endomix.labels.sfm.build import reconstruct_clip
    from endomix.labels.sfm.config import SfmConfig
    from endomix.report.audit import AuditConfig, GroundTruth, _open_gt, gap_table, pair_errors, scored_stats

    cfg = override(SfmConfig(), {"matching.matcher": "sift", **RECIPES[recipe]})
    prof = None
    if profile:
        import cProfile

        prof = cProfile.Profile()
        prof.enable()
    load0 = os.getloadavg()[0]
    t, c = time.perf_counter(), time.process_time()
    res = reconstruct_clip(clip_dir, cfg, seed=0)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    loadavg = (load0 + os.getloadavg()[0]) / 2  # the machine's 1-minute load, start and end averaged
    if prof is not None:
        import io
        import pstats

        prof.disable()
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(15)
        print(f"profile of {recipe}:\n{buf.getvalue()}", flush=True)
    # CPU seconds (all threads) are far less sensitive to other load than wall seconds
    out = {"recipe": recipe, "wall_s": wall, "cpu_s": cpu, "loadavg": loadavg,
           **{f"{k}_s": v for k, v in res.seconds.items()},
           "registered": int(len(res.model.frame_ids)), "points3D": int(len(res.model.points3D)),
           # peak of the build itself, before the scoring below loads the ground truth
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    clip = load_clip(clip_dir)
    out["frames"] = clip.n_frames
    gt = GroundTruth(_open_gt(Path(sim_dir), "generic"))
    src = np.asarray(clip.source_frame_indices)
    sim_size = np.asarray(gt.seq.fov_mask.shape[::-1], np.float64)
    sx, sy = np.asarray(clip.fov_mask().shape[::-1], np.float64) / sim_size
    errs, status, gaps, pair_gaps = [], [], [], []
    fid = res.model.frame_ids
    for (a, b), c in zip(res.labels.pairs, res.labels.correspondences, strict=True):
        e, st = pair_errors(c, gt, int(src[fid[a]]), int(src[fid[b]]), sx, sy, AuditConfig())
        errs.append(e)
        status.append(st)
        gaps.append(np.full(len(c), fid[b] - fid[a]))
        pair_gaps.append(fid[b] - fid[a])
    err, status, gaps = np.concatenate(errs), np.concatenate(status), np.concatenate(gaps)
    sc = scored_stats(err, status)
    out.update(labels=sc["labels"], pairs=int(len(res.labels.pairs)), median_px=sc["err_median"],
               within_3px=sc["err_within_3px"], within_3px_of_all=sc["within_3px_of_all"],
               by_gap={r["gap"]: {"labels_per_pair": r["labels_per_pair"], "within_3px": r["err_within_3px"]}
                       for r in gap_table(gaps, err, status, np.asarray(pair_gaps))})
    q.put(out)


def run_recipe(clip_dir: Path, sim_dir: Path, recipe: str, profile: bool = False) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_whole, args=(str(clip_dir), str(sim_dir), recipe, q, profile))
    p.start()
    res = q.get()
    p.join()
    return res


def _recipes(args) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        if args.clip:
            clip, sim = Path(args.clip), Path(args.sim)
        else:
            clip, sim = Path(tmp) / "clip", Path(tmp) / "sim"
            make_clip(sim, clip, args.frames, args.size, args.seed)
        rows = []
        names = args.recipes.split(",")
        if args.concurrent:
            # all recipes at once: on a machine shared with other work they see the same load
            ctx = mp.get_context("spawn")
            qs = [ctx.Queue() for _ in names]
            procs = [ctx.Process(target=_whole, args=(str(clip), str(sim), r, q, args.profile))
                     for r, q in zip(names, qs, strict=True)]
            for p in procs:
                p.start()
            rows = [q.get() for q in qs]
            for p in procs:
                p.join()
        else:
            for r in names:
                rows.append(run_recipe(clip, sim, r, args.profile))
                print(json.dumps(rows[-1]), flush=True)
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'recipe':13} {'wall s':>7} {'cpu s':>7} {'loadav':>6} {'load':>5} {'match':>6} {'map':>6} {'label':>6} "
          f"{'reg':>7} {'median':>7} "
          f"{'<=3px':>7} {'/pair':>6} {'g11-20':>7} {'peak MB':>8}")
    for r in rows:
        g = r["by_gap"].get("11-20", {})
        print(f"{r['recipe']:13} {r['wall_s']:7.1f} {r['cpu_s']:7.1f} {r['loadavg']:6.1f} {r['load_s']:5.1f} "
              f"{r['matching_s']:6.1f} "
              f"{r['mapping_s']:6.1f} "
              f"{r['labelling_s']:6.1f} {r['registered']:3d}/{r['frames']:<3d} {r['median_px']:7.3f} "
              f"{100 * r['within_3px']:6.2f}% {r['labels'] / max(r['pairs'], 1):6.0f} "
              f"{g.get('labels_per_pair', 0):7.0f} {r['peak_rss_mb']:8.0f}")
    if len(rows) > 1:
        a, b = rows[0], rows[-1]
        print(f"{a['recipe']} / {b['recipe']}: wall {a['wall_s'] / b['wall_s']:.2f}x, "
              f"cpu {a['cpu_s'] / b['cpu_s']:.2f}x")


def compare_matching(clip_dir: Path, n: int, reps: int = 2) -> list[dict]:
    """SIFT matching of the first ``n`` frames' SfM pairs, ``opencv`` and ``batched`` alternately."""
    from endomix.features.sift import SiftMatcher
    from endomix.ingest.clips import load_clip
    from endomix.labels.sfm.pairs import sfm_pairs

    clip = load_clip(clip_dir)
    frames = [clip.read_frame(i) for i in range(n)]
    mask = clip.fov_mask()
    pairs = sfm_pairs(n, 3, (5, 10, 15, 20), 20)
    rows = []
    for rep in range(reps):
        for name in ("opencv", "batched"):
            t, c = time.perf_counter(), time.process_time()
            g = SiftMatcher(matching=name).keypoint_graph(frames, [mask] * n, pairs)
            rows.append({"matching": name, "rep": rep, "pairs": int(len(pairs)), "wall_s": time.perf_counter() - t,
                         "cpu_s": time.process_time() - c, "matches": int(g.num_matches)})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def run(clip_dir: Path, matcher: str, n_frames: int | None) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_stages, args=(str(clip_dir), matcher, n_frames, q))
    p.start()
    res = q.get()
    p.join()
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--matchers", default="sift,loftr")
    ap.add_argument("--loftr-frames", type=int, default=20, help="LoFTR: match only this many frames and "
                    "extrapolate per pair (0 = all)")
    ap.add_argument("--recipes", default="", help="time whole reconstruct_clip runs of these SIFT recipes "
                    f"({', '.join(RECIPES)}) with accuracy, instead of --matchers")
    ap.add_argument("--clip", default="", help="--recipes: an existing clip folder (with --sim)")
    ap.add_argument("--sim", default="", help="--recipes: the simulator folder the clip was cut from")
    ap.add_argument("--profile", action="store_true", help="--recipes: cProfile each run, print the top 15")
    ap.add_argument("--concurrent", action="store_true", help="--recipes: run them at the same time (same load)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--compare-matching", type=int, default=0, metavar="N",
                    help="with --clip: time SIFT matching (opencv vs batched) on the first N frames' pairs")
    args = ap.parse_args()
    if args.compare_matching:
        compare_matching(Path(args.clip), args.compare_matching)
        return
    if args.recipes:
        _recipes(args)
        return
    from endomix.labels.sfm.pairs import sfm_pairs

    with tempfile.TemporaryDirectory() as tmp:
        clip = Path(tmp) / "clip"
        t = time.perf_counter()
        make_clip(Path(tmp) / "sim", clip, args.frames, args.size, args.seed)
        print(f"simulated {args.frames} frames at {args.size}x{args.size} in {time.perf_counter() - t:.1f} s")
        rows = []
        for m in args.matchers.split(","):
            n = args.loftr_frames if m != "sift" and 0 < args.loftr_frames < args.frames else None
            r = run(clip, m, n)
            if n is not None:
                full = len(sfm_pairs(args.frames))
                r["note"] = (f"matched {n} frames ({r['pairs']} pairs); matching_s extrapolated to {full} "
                             "pairs; mapping/labelling on the subset with random weights")
                r["matching_s_per_pair"] = r["matching_s"] / max(r["pairs"], 1)
                r["matching_s"] = r["matching_s_per_pair"] * full
            rows.append(r)
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'matcher':8} {'frames':>6} {'pairs':>6} {'match s':>8} {'map s':>7} {'label s':>8} {'reg':>5} "
          f"{'corr/pair':>9} {'peak MB':>8}")
    for r in rows:
        print(f"{r['matcher']:8} {r['frames']:6d} {r['pairs']:6d} {r['matching_s']:8.1f} "
              f"{r['mapping_s']:7.1f} "
              f"{r.get('labelling_s', float('nan')):8.2f} {r.get('registered', 0):5d} "
              f"{r.get('corr_per_pair_mean', 0):9.1f} {r['peak_rss_mb']:8.0f}")
        for k in ("note", "failed"):
            if k in r:
                print(f"  {k}: {r[k]}")


if __name__ == "__main__":
    main()
