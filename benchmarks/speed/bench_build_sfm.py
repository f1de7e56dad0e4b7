"""The default ``build-sfm`` of one simulated clip, timed as a user runs it and every label scored.

For each simulator scene/seed (``--scenes colon:5,bronchus:62``) and clip size (``--sizes 384``) and
length (``--frames 150``): simulate, ``endomix clip`` (5 s at 30 fps), then ``endomix build-sfm
--matcher sift --max-gap 20`` (plus ``--flags`` / ``--recipe``) in a child process, each recipe in
its own fresh output folder; then ``endomix audit --ground-truth --json`` scores every label. A row:
wall seconds, CPU seconds, peak RSS of the build, the stage seconds the build logged (load,
matching, mapping, refinement, completion, labelling), registered frames, labels per pair at gaps
1-5 / 6-10 / 11-20, the share of scored labels within 3 px, the median error and the focal error.

``--checkout DIR`` runs the build from another checkout of EndoMix (its own package first on the
path, this machine's interpreter), so that a before/after pair comes from one run on one machine:

    python benchmarks/speed/bench_build_sfm.py --scenes colon:5 --recipes default,fast
    python benchmarks/speed/bench_build_sfm.py --scenes colon:5 --checkout /work/base --label before

``--recipes``: ``default`` (no flags), ``fast`` (``pipelines/sfm_fast.toml``) or any recipe path.
On a shared machine compare rows of one run only; the load average is printed with each row.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
STAGES = ("load", "matching", "mapping", "refinement", "completion", "labelling")
STAGE_LINE = re.compile(r": load ([\d.]+) s, matching ([\d.]+) s, mapping ([\d.]+) s, "
                        r"(?:refinement ([\d.]+) s, completion ([\d.]+) s, )?labelling ([\d.]+) s")


def endomix(args: list[str], checkout: Path) -> str:
    """``python -m endomix ARGS`` from ``checkout``; its stdout and stderr. Exits on failure."""
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    proc = subprocess.run([sys.executable, "-m", "endomix", *args], env=env, capture_output=True, text=True,
                          cwd=str(checkout))
    if proc.returncode != 0:
        raise SystemExit(f"endomix {args[0]} failed ({proc.returncode}): {proc.stderr[-800:]}")
    return proc.stdout


def measured(args: list[str], checkout: Path, log: Path) -> dict:
    """One build in its own child, measured by os.wait4 (its own CPU and peak RSS only)."""
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    load0 = os.getloadavg()[0]
    t = time.perf_counter()
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "endomix", *args], env=env, stdout=subprocess.DEVNULL,
                                stderr=fh, cwd=str(checkout))
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"build-sfm failed: {log.read_text()[-800:]}")
    m = STAGE_LINE.search(log.read_text(errors="replace"))
    stages = dict(zip(STAGES, (float(x or 0) for x in m.groups()), strict=True)) if m else {}
    return {"wall_s": round(wall, 1), "cpu_s": round(usage.ru_utime + usage.ru_stime, 1),
            "peak_rss_gb": round(usage.ru_maxrss / 2**20, 2), "stage_s": stages,
            "loadavg": round((load0 + os.getloadavg()[0]) / 2, 2)}


def quality(dataset: Path, sim: Path) -> dict:
    """Every label scored by ``endomix audit --ground-truth`` (this checkout's audit, for all rows)."""
    out = endomix(["audit", str(dataset), "--ground-truth", str(sim), "--json", "-q"], ROOT)
    return json.loads(out[out.index("{"):])


def summary(audit: dict) -> dict:
    """The issue's figures from an audit report (keys as ``report/audit/score.py`` writes them)."""
    out = {}
    flat = json.dumps(audit)
    for key in ("err_within_3px", "err_median", "focal_rel_err"):
        m = re.search(rf'"{key}[a-z_]*": (-?[\d.eE+-]+)', flat)
        if m:
            out[key] = float(m.group(1))
    gaps = {}
    for row in _find(audit, "by_gap"):
        gaps[str(row.get("gap"))] = {"labels_per_pair": row.get("labels_per_pair"),
                                     "within_3px": row.get("err_within_3px")}
    out["by_gap"] = gaps
    return out


def _find(obj, key):
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k == key and isinstance(v, list):
                return v
            r = _find(v, key)
            if r:
                return r
    elif isinstance(obj, list):
        for v in obj:
            r = _find(v, key)
            if r:
                return r
    return []


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="colon:5", help="scene:seed,... simulated clips")
    ap.add_argument("--sizes", default="384")
    ap.add_argument("--frames", default="150")
    ap.add_argument("--recipes", default="default", help="default, fast or recipe paths, comma-separated")
    ap.add_argument("--flags", default="", help="extra build-sfm flags for every row")
    ap.add_argument("--checkout", default=str(ROOT), help="the EndoMix checkout whose build-sfm runs")
    ap.add_argument("--label", default="", help="a name for the rows (e.g. before/after)")
    ap.add_argument("--work", default="/tmp/bench_build_sfm")
    ap.add_argument("--json", default="", help="append the rows to this JSON file")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    checkout = Path(args.checkout).resolve()
    rows = []
    for sc in args.scenes.split(","):
        scene, seed = sc.split(":")
        for size in map(int, args.sizes.split(",")):
            for frames in map(int, args.frames.split(",")):
                base = work / f"{scene}{seed}_{size}_{frames}"
                sim, clips = base / "sim", base / "clips"
                if not (sim / "video.mp4").exists():
                    endomix(["simulate", "--out", str(sim), "--frames", str(frames), "--size", str(size),
                             "--scene", scene, "--seed", seed, "--overwrite", "-q"], ROOT)
                if not (clips / "clips.json").exists():
                    endomix(["clip", str(sim / "video.mp4"), "--out", str(clips), "--seconds", str(frames / 30),
                             "--size", str(size), "-q"], ROOT)
                for recipe in args.recipes.split(","):
                    rflags = [] if recipe == "default" else [
                        "--config", str(ROOT / "pipelines" / "sfm_fast.toml") if recipe == "fast" else recipe]
                    out = base / f"sfm_{args.label or 'run'}_{Path(recipe).stem}"
                    subprocess.run(["rm", "-rf", str(out)], check=True)
                    cmd = ["build-sfm", str(clips), "--out", str(out), "--matcher", "sift", "--max-gap", "20",
                           *rflags, *args.flags.split()]
                    row = {"label": args.label, "scene": scene, "seed": int(seed), "size": size, "frames": frames,
                           "recipe": recipe, "command": "endomix " + " ".join(cmd),
                           **measured(cmd, checkout, out.with_suffix(".log"))}
                    row.update(summary(quality(out, sim)))
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    if args.json:
        p = Path(args.json)
        old = json.loads(p.read_text()) if p.exists() else []
        p.write_text(json.dumps(old + rows, indent=1))


if __name__ == "__main__":
    main()
