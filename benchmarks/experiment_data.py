"""Does EndoMix data train a better matcher? The whole loop at CPU scale, in one command.

    python benchmarks/experiment_data.py --out /work/scratch/expt            # data, train, eval
    python benchmarks/experiment_data.py --out OUT --only eval               # re-run the evaluation

Target: the full run within 90 minutes on 2 quiet cores (CPU only). Every step is a real
``endomix`` command (printed before it runs); a step whose output is complete (a ``.done-<step>``
marker next to it) is skipped, so a re-run only redoes what is missing, and a training run that
stopped resumes from its ``last.pt``.

Data (all built by the toolkit from the built-in simulator and ../shared/data):

- SfM labels: ``simulate`` colon (seed 0) and bronchus (seed 1) -> ``clip`` -> ``build-sfm --matcher sift``;
- exact depth labels: ``simulate`` colon (seed 2) and bronchus (seed 3) -> ``build-depth --format generic``;
- synthetic homography pairs: ``build-synthetic`` from the real surgery video's frames and the
  simulated clips' frames.

Training (pipelines/experiment_*.toml, tiny preset, 128 px, batch 4, 60 steps, seed 0 for every arm):
(a) synthetic pairs only, (b) the EndoMix mix (SfM + depth + synthetic, MGDA), (c) (b) with the
progressive schedule (synthetic first, then real labels with the ResNet frozen).

Held-out evaluation (never used in training), every method at 256 px: a simulated bronchus of its
own seed (9) with exact depth labels; the SimCol3D sample with its ground-truth depth labels; the
bladder sequence's SfM labels. Leakage: no bladder frame is used in training by any arm, because the
bladder set is the evaluation set; the real frames of the synthetic pairs come from the surgery
video instead (see docs/results.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
ARMS = ("a", "b", "c")
#: Row names of the arms in the eval tables: the checkpoint is linked as models/<name>.pt.
ARM_NAMES = {"a": "a-synthetic", "b": "b-mix", "c": "c-progressive"}
SETS = ("sim-bronchus9", "simcol3d", "bladder-sfm")


@dataclass(frozen=True)
class Step:
    """One ``endomix`` command and the folder it completes."""

    name: str
    argv: tuple[str, ...]
    output: Path
    phase: str  # data | train | eval-baselines | eval
    resumable: bool = False  # training: re-run with --resume when unfinished


def data_steps(o: Path, size: int) -> list[Step]:
    """Simulate, clip and label: the training data and the held-out sets."""
    s = str(size)
    steps: list[Step] = []
    for name, scene, seed in (("colon0", "colon", 0), ("bronchus1", "bronchus", 1)):
        steps.append(Step(f"simulate-{name}", ("simulate", "--out", f"{o}/sim/{name}", "--frames", "60",
                                               "--size", s, "--seed", str(seed), "--scene", scene,
                                               "--threads", "2"), o / "sim" / name, "data"))
    # Both videos are called video.mp4: linked under their scene names so the clip ids differ.
    steps.append(Step("clip-sim", ("clip", f"{o}/videos", "--out", f"{o}/clips/sim", "--seconds", "2", "--fps",
                                   "30", "--size", s), o / "clips" / "sim", "data"))
    steps.append(Step("build-sfm", ("build-sfm", f"{o}/clips/sim", "--out",
                                    f"{o}/data/sfm", "--matcher", "sift", "--max-gap", "20", "--domain",
                                    "sim-sfm", "--seed", "0"), o / "data" / "sfm", "data"))
    for name, scene, seed in (("colon2", "colon", 2), ("bronchus3", "bronchus", 3), ("bronchus9", "bronchus", 9)):
        steps.append(Step(f"simulate-{name}", ("simulate", "--out", f"{o}/sim/{name}", "--frames", "60",
                                               "--size", s, "--seed", str(seed), "--scene", scene,
                                               "--no-video", "--threads", "2"), o / "sim" / name, "data"))
    steps.append(Step("build-depth", ("build-depth", f"{o}/sim/colon2", f"{o}/sim/bronchus3", "--format",
                                      "generic", "--out", f"{o}/data/depth", "--max-gap", "20",
                                      "--points-per-pair", "500", "--pair-stride", "2", "--domain", "sim-depth",
                                      "--seed", "0"), o / "data" / "depth", "data"))
    steps.append(Step("clip-surgery", ("clip", str(SHARED / "surgery-video" / "short_source.mp4"), "--out",
                                       f"{o}/clips/surgery", "--seconds", "2", "--fps", "10", "--size", s),
                      o / "clips" / "surgery", "data"))
    steps.append(Step("build-synthetic-real", ("build-synthetic", f"{o}/clips/surgery", "--out",
                                               f"{o}/data/synthetic-real", "--pairs-per-image", "6",
                                               "--video-stride", "1", "--size", "160", "--domain",
                                               "synthetic-surgery", "--seed", "0"),
                      o / "data" / "synthetic-real", "data"))
    steps.append(Step("build-synthetic-sim", ("build-synthetic", f"{o}/clips/sim",
                                              "--out", f"{o}/data/synthetic-sim", "--pairs-per-image", "2",
                                              "--video-stride", "3", "--size", "160", "--domain",
                                              "synthetic-sim", "--seed", "0"),
                      o / "data" / "synthetic-sim", "data"))
    # Held-out sets: their own simulator seed, SimCol3D (exact depth) and the bladder sequence (SfM).
    steps.append(Step("heldout-sim", ("build-depth", f"{o}/sim/bronchus9", "--format", "generic", "--out",
                                      f"{o}/heldout/sim-bronchus9", "--max-gap", "20", "--pair-stride", "4",
                                      "--points-per-pair", "500", "--domain", "heldout-sim", "--seed", "1"),
                      o / "heldout" / "sim-bronchus9", "data"))
    steps.append(Step("heldout-simcol3d", ("build-depth", str(SHARED / "simcol3d-colon"), "--format", "simcol3d",
                                           "--out", f"{o}/heldout/simcol3d", "--size", s, "--min-gap", "3",
                                           "--max-gap", "9", "--points-per-pair", "500", "--seed", "1"),
                      o / "heldout" / "simcol3d", "data"))
    steps.append(Step("clip-bladder", ("clip", str(SHARED / "bladder-cystoscopy"), "--out", f"{o}/clips/bladder",
                                       "--seconds", "100", "--fps", "1", "--keep-tail"),
                      o / "clips" / "bladder", "data"))
    steps.append(Step("heldout-bladder", ("build-sfm", f"{o}/clips/bladder", "--out", f"{o}/heldout/bladder-sfm",
                                          "--matcher", "sift", "--max-gap", "10", "--domain", "heldout-bladder",
                                          "--seed", "0"), o / "heldout" / "bladder-sfm", "data"))
    return steps


def train_steps(o: Path, steps: int | None) -> list[Step]:
    """One training run per arm, same seed and steps (the recipes fix both)."""
    d = f"{o}/data"
    data = {"a": (f"{d}/synthetic-real", f"{d}/synthetic-sim"),
            "b": (f"{d}/synthetic-real", f"{d}/synthetic-sim", f"{d}/sfm", f"{d}/depth"),
            "c": (f"{d}/synthetic-real", f"{d}/synthetic-sim", f"{d}/sfm", f"{d}/depth")}
    out = []
    for arm in ARMS:
        argv = ("train", "--config", str(REPO / "pipelines" / f"experiment_{arm}.toml"), "--data", *data[arm],
                "--out", f"{o}/runs/{arm}", "--device", "cpu")
        if steps is not None:
            argv += ("--max-steps", str(steps))
        out.append(Step(f"train-{arm}", argv, o / "runs" / arm, "train", resumable=True))
    return out


def eval_steps(o: Path, size: int, max_pairs: int, extra: tuple[str, ...], arms: str = "abc") -> list[Step]:
    """Per held-out set, ``endomix eval`` tables at ``size``: one of the baselines (identity, SIFT, an
    untrained tiny model, plus ``extra`` methods) and one per trained arm, so that they can run in
    parallel and the baselines while the arms still train; the report joins them (same pairs)."""
    common = ("--config", str(REPO / "pipelines" / "experiment_eval.toml"), "--size", str(size), "--max-pairs",
              str(max_pairs), "--device", "cpu")
    out = []
    for name in SETS:
        data = ("--data", f"{o}/heldout/{name}")
        out.append(Step(f"eval-baselines-{name}", ("eval", "--random-preset", "tiny", "--sift", *extra, *data,
                                                   *common, "--out", f"{o}/eval/baselines-{name}.json"),
                        o / "eval" / f"baselines-{name}", "eval-baselines"))
        for arm in arms:
            tag = f"{ARM_NAMES[arm]}-{name}"
            out.append(Step(f"eval-{tag}", ("eval", "--checkpoint", f"{o}/models/{ARM_NAMES[arm]}.pt",
                                            "--no-identity", *data, *common, "--out", f"{o}/eval/{tag}.json"),
                            o / "eval" / tag, "eval"))
    return out


def link_videos(o: Path) -> None:
    """``videos/<scene>.mp4`` -> ``sim/<scene>/video.mp4``, so that ``clip`` names the clips by scene."""
    (o / "videos").mkdir(parents=True, exist_ok=True)
    for name in ("colon0", "bronchus1"):
        link = o / "videos" / f"{name}.mp4"
        if not link.exists():
            link.symlink_to(o / "sim" / name / "video.mp4")


def link_models(o: Path) -> None:
    """``models/<arm name>.pt`` -> ``runs/<arm>/last.pt``, so that the eval rows are named by arm."""
    (o / "models").mkdir(parents=True, exist_ok=True)
    for arm, name in ARM_NAMES.items():
        link = o / "models" / f"{name}.pt"
        if not link.is_symlink():
            with contextlib.suppress(FileExistsError):  # parallel eval runs link the same files
                link.symlink_to(o / "runs" / arm / "last.pt")


def run_step(step: Step, threads: int, force: bool) -> float | None:
    """Run one step unless its marker says it is done; returns seconds, or None when skipped."""
    marker = step.output.parent / f".done-{step.output.name}"
    if marker.exists() and not force:
        print(f"[skip] {step.name}: {step.output} is complete", flush=True)
        return None
    argv = list(step.argv)
    if step.name == "clip-sim":
        link_videos(step.output.parents[1])
    if step.phase == "eval":
        link_models(step.output.parents[1])
    if step.resumable and (step.output / "last.pt").exists():
        argv.append("--resume")
    print(f"\n$ endomix {' '.join(shlex.quote(a) for a in argv)}", flush=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    step.output.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    res = subprocess.run([sys.executable, "-m", "endomix", *argv], env=env, check=False)
    dt = time.time() - t0
    if res.returncode != 0:
        raise SystemExit(f"step '{step.name}' failed (exit {res.returncode}); its message is above. Re-run: "
                         "finished steps are skipped")
    marker.write_text(f"{dt:.1f} s\n")
    print(f"[done] {step.name} in {dt:.0f} s", flush=True)
    return dt


#: Columns of the results tables, in order, where the eval report has them.
TABLE_COLUMNS = ("P@3", "correct@3", "AUC@5", "AUC@10", "AUC@20", "PCK@5", "PCK@10", "PCK@20")
PLOT_METRICS = (("P@3", "precision @ 3 px (%)"), ("AUC@10", "pose AUC @ 10 deg (%)"), ("PCK@10", "PCK @ 10 px (%)"))


def _cell(v: object) -> str:
    if v is None:
        return "n/a"
    return f"{v:.1f}" if isinstance(v, float) else str(v)


def _markdown(rows: list[dict], columns: list[str]) -> list[str]:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(r.get(c)) for c in columns) + " |" for r in rows]
    return lines


def report(o: Path, plot: Path | None) -> str:
    """Markdown tables (overall and by gap bucket, per held-out set) from ``eval/*.json``; optional PNG."""
    reports = {}
    for name in SETS:
        files = [o / "eval" / f"baselines-{name}.json", *(o / "eval" / f"{ARM_NAMES[a]}-{name}.json" for a in ARMS)]
        parts = [json.loads(f.read_text()) for f in files if f.is_file()]
        if parts:
            reports[name] = {"columns": parts[0]["columns"], "bucket_columns": parts[0].get("bucket_columns", []),
                             "rows": [r for p in parts for r in p["rows"]],
                             "buckets": [r for p in parts for r in p.get("buckets", [])]}
    if not reports:
        raise SystemExit(f"no evaluation found under {o / 'eval'}; run the eval phase first")
    lines = []
    for name, rep in reports.items():
        cols = ["method", *[c for c in TABLE_COLUMNS if c in rep["columns"]]]
        lines += [f"### {name}", "", *_markdown(rep["rows"], cols), ""]
        if rep.get("buckets"):
            bcols = ["method", "gap", "gt_pairs", *[c for c in TABLE_COLUMNS if c in rep["bucket_columns"]]]
            lines += [f"{name}, by frame gap:", "", *_markdown(rep["buckets"], bcols), ""]
    if plot is not None:
        _plot(reports, plot)
        lines.append(f"plot: {plot}")
    return "\n".join(lines)


def _plot(reports: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    metrics = [(k, label) for k, label in PLOT_METRICS
               if any(k in rep["columns"] for rep in reports.values())][:2]
    methods = list(dict.fromkeys(r["method"] for rep in reports.values() for r in rep["rows"]))
    fig, axes = plt.subplots(1, len(metrics), figsize=(6.5 * len(metrics), 4.2), squeeze=False)
    width = 0.8 / len(methods)
    x = np.arange(len(reports))
    for ax, (key, label) in zip(axes[0], metrics, strict=True):
        for i, m in enumerate(methods):
            vals = []
            for rep in reports.values():
                row = next((r for r in rep["rows"] if r["method"] == m), {})
                v = row.get(key)
                vals.append(np.nan if v is None else float(v))
            ax.bar(x + (i - (len(methods) - 1) / 2) * width, vals, width, label=m)
        ax.set_xticks(x, list(reports))
        ax.set_ylabel(label)
        ax.set_title(label + " by held-out set")
        ax.grid(axis="y", alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="upper right")
    fig.suptitle("EndoMix experiment: tiny EndoMatcher, same steps and seed (n/a bars are absent)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    """Command line: build the data, train the three arms, evaluate (or one phase of it)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="work folder (data, runs, eval JSON)")
    ap.add_argument("--only", choices=("data", "train", "eval-baselines", "eval", "report"), action="append",
                    help="run only this phase (repeatable); default: all five, in order")
    ap.add_argument("--arms", default="abc", help="training arms to run (default abc)")
    ap.add_argument("--sets", default=",".join(SETS), help=f"held-out sets to evaluate (default {','.join(SETS)})")
    ap.add_argument("--sim-size", type=int, default=256, help="simulated / labelled frame side, px (256)")
    ap.add_argument("--eval-size", type=int, default=256, help="input side of every method at eval (256)")
    ap.add_argument("--eval-pairs", type=int, default=20, help="pairs per held-out set, evenly spaced (20)")
    ap.add_argument("--steps", type=int, default=None, help="cap the optimiser steps of each arm (default: recipe)")
    ap.add_argument("--threads", type=int, default=2, help="torch/OpenMP threads per command (2)")
    ap.add_argument("--eval-extra", default="", help="extra flags for `endomix eval` (e.g. '--disk-lightglue')")
    ap.add_argument("--force-eval", action="store_true", help="re-run the evaluation even where it is done")
    ap.add_argument("--plot", type=Path, default=REPO / "docs" / "img" / "experiment_results.png",
                    help="PNG of the report phase (default docs/img/experiment_results.png)")
    a = ap.parse_args(argv)
    phases = set(a.only or ("data", "train", "eval-baselines", "eval", "report"))
    o = a.out.resolve()
    plan = []
    if "data" in phases:
        plan += data_steps(o, a.sim_size)
    if "train" in phases:
        plan += [s for s in train_steps(o, a.steps) if s.name[-1] in a.arms]
    sets = a.sets.split(",")
    plan += [s for s in eval_steps(o, a.eval_size, a.eval_pairs, tuple(shlex.split(a.eval_extra)), a.arms)
             if s.phase in phases and s.output.name.endswith(tuple(sets))]
    t0 = time.time()
    for step in plan:
        run_step(step, a.threads, force=a.force_eval and step.phase.startswith("eval"))
    print(f"\nall steps done in {(time.time() - t0) / 60:.1f} min", flush=True)
    if "report" in phases:
        print(report(o, a.plot))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
