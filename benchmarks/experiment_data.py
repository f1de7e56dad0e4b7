"""Does EndoMix data train a better matcher? The whole loop at CPU scale, in one command (issue 21).

    python benchmarks/experiment_data.py --out /work/scratch/expt              # data, train, eval, report
    python benchmarks/experiment_data.py --out OUT --only report               # tables and plots again

Target: the whole run within 90 minutes on 2 quiet cores (CPU only). Every step is a real ``endomix``
command (printed before it runs); a step whose output is complete (a ``.done-<step>`` marker next to
it) is skipped, so a re-run only redoes what is missing, and a training run that stopped resumes from
its ``last.pt``. Training and evaluation run ``--jobs`` commands at once (default 2, one thread each:
on 2 cores two 1-thread runs give 1.3x the pairs per second of one 2-thread run).

Data (all built by the toolkit from the built-in simulator and ../shared/data):

- SfM labels: ``simulate`` colon (seed 0) and bronchus (seed 1) -> ``clip`` -> ``build-sfm --matcher sift``;
- exact depth labels: ``simulate`` colon (seed 2) and bronchus (seed 3) -> ``build-depth --format generic``;
- synthetic homography pairs: ``build-synthetic`` from the real surgery video's frames and the
  simulated clips' frames;
- validation (never a test set): exact depth labels and synthetic pairs of a simulated colon (seed 4)
  and bronchus (seed 5).

Arms (pipelines/experiment_{a,b,c,d}.toml, tiny preset, 128 px, batch 4, 600 steps, seeds 0, 1, 2):
(a) synthetic only, (b) the EndoMix mix with MGDA, (c) progressive (synthetic, then real labels with the
ResNet frozen), (d) real labels only ("Endo-Real"). The target warp (``p_warp = 1``) is decided on the
validation set: arms (a) and (b) are trained at seed 0 with and without it; (a) keeps the better for
itself, (b) for the arms with real labels (b, c, d).

Held-out evaluation (never used in training or for any choice), every method at 256 px: a simulated
bronchus of its own seed (9) with exact depth labels; the SimCol3D sample with its ground-truth depth;
the bladder sequence's SfM labels; synthetic pairs of the bladder frames; the real sinus sequence
(../shared/data/sinus-liu) labelled from its authors' reference reconstruction (``build-sfm
--from-model``). No arm sees a bladder, sinus or SimCol3D frame.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
SINUS = SHARED / "sinus-liu" / "bag_1" / "_start_004259_end_004629_stride_25_segment_13"
ARMS = ("a", "b", "c", "d")
SEEDS = (0, 1, 2)
ARM_NAMES = {"a": "a-synthetic", "b": "b-mix", "c": "c-progressive", "d": "d-real"}
SETS = ("sim-bronchus9", "simcol3d", "bladder-sfm", "bladder-synthetic", "sinus-liu")
#: The real held-out sets (the goal's "real" ones): the bladder's SfM labels and the sinus reference.
REAL_SETS = ("bladder-sfm", "sinus-liu")
#: The warp (shift and zoom of the target image) tried on the validation set.
WARP = "data.augment.p_warp=1.0"


@dataclass(frozen=True)
class Step:
    """One ``endomix`` command and the folder (or file) it completes."""

    name: str
    argv: tuple[str, ...]
    output: Path
    phase: str  # data | train | eval | report
    resumable: bool = False  # training: re-run with --resume when unfinished
    stdout: Path | None = None  # where the command's stdout goes (train --json: the epoch table)


def _sim(o: Path, name: str, scene: str, seed: int, size: str, video: bool) -> Step:
    argv = ("simulate", "--out", f"{o}/sim/{name}", "--frames", "60", "--size", size, "--seed", str(seed),
            "--scene", scene, "--threads", "2", *(() if video else ("--no-video",)))
    return Step(f"simulate-{name}", argv, o / "sim" / name, "data")


def data_steps(o: Path, size: int) -> list[Step]:
    """Simulate, clip and label: the training data, the validation set and the held-out sets."""
    s = str(size)
    steps = [_sim(o, "colon0", "colon", 0, s, True), _sim(o, "bronchus1", "bronchus", 1, s, True)]
    # Both videos are called video.mp4: linked under their scene names so the clip ids differ.
    steps.append(Step("clip-sim", ("clip", f"{o}/videos", "--out", f"{o}/clips/sim", "--seconds", "2", "--fps",
                                   "30", "--size", s), o / "clips" / "sim", "data"))
    steps.append(Step("build-sfm", ("build-sfm", f"{o}/clips/sim", "--out", f"{o}/data/sfm", "--matcher", "sift",
                                    "--max-gap", "20", "--domain", "sim-sfm", "--seed", "0"),
                      o / "data" / "sfm", "data"))
    for name, scene, seed in (("colon2", "colon", 2), ("bronchus3", "bronchus", 3), ("bronchus9", "bronchus", 9),
                              ("colon4", "colon", 4), ("bronchus5", "bronchus", 5)):
        steps.append(_sim(o, name, scene, seed, s, False))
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
    # Validation: its own simulator seeds, both label kinds the arms train on.
    steps.append(Step("val-depth", ("build-depth", f"{o}/sim/colon4", f"{o}/sim/bronchus5", "--format", "generic",
                                    "--out", f"{o}/val/depth", "--max-gap", "20", "--pair-stride", "8",
                                    "--points-per-pair", "200", "--domain", "val-depth", "--seed", "2"),
                      o / "val" / "depth", "data"))
    steps.append(Step("val-synthetic", ("build-synthetic", f"{o}/sim/colon4/frames", f"{o}/sim/bronchus5/frames",
                                        "--out", f"{o}/val/synthetic", "--pairs-per-image", "1", "--video-stride",
                                        "4", "--size", "160", "--domain", "val-synthetic", "--seed", "2"),
                      o / "val" / "synthetic", "data"))
    # Held-out sets: their own simulator seed, SimCol3D (exact depth), the bladder (SfM and synthetic pairs)
    # and the real sinus sequence with its authors' reference reconstruction.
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
    steps.append(Step("heldout-bladder-synthetic", ("build-synthetic", f"{o}/clips/bladder", "--out",
                                                    f"{o}/heldout/bladder-synthetic", "--pairs-per-image", "2",
                                                    "--video-stride", "1", "--size", s, "--domain",
                                                    "heldout-bladder-synthetic", "--seed", "3"),
                      o / "heldout" / "bladder-synthetic", "data"))
    steps.append(Step("heldout-sinus", ("build-sfm", "--from-model", str(SINUS), "--model-format", "ddl",
                                        "--size", s, "--max-gap", "20", "--out", f"{o}/heldout/sinus-liu",
                                        "--domain", "heldout-sinus"), o / "heldout" / "sinus-liu", "data"))
    return steps


def run_name(arm: str, seed: int, warp: bool) -> str:
    return f"{arm}{'-warp' if warp else ''}-s{seed}"


def train_data(o: Path, arm: str) -> tuple[str, ...]:
    d = f"{o}/data"
    synthetic = (f"{d}/synthetic-real", f"{d}/synthetic-sim")
    real = (f"{d}/sfm", f"{d}/depth")
    return {"a": synthetic, "b": synthetic + real, "c": synthetic + real, "d": real}[arm]


def train_step(o: Path, arm: str, seed: int, warp: bool, steps: int | None) -> Step:
    name = run_name(arm, seed, warp)
    argv = ("train", "--config", str(REPO / "pipelines" / f"experiment_{arm}.toml"), "--data", *train_data(o, arm),
            # One flag per folder: a second folder after one --val would be read as training data.
            "--val", f"{o}/val/depth", "--val", f"{o}/val/synthetic", "--out", f"{o}/runs/{name}", "--device", "cpu",
            "--seed", str(seed), "--json", *(("--set", WARP) if warp else ()))
    if steps is not None:
        argv += ("--max-steps", str(steps))
    return Step(f"train-{name}", argv, o / "runs" / name, "train", resumable=True,
                stdout=o / "runs" / f"{name}.json")


def pilot_steps(o: Path, steps: int | None) -> list[Step]:
    """Seed 0 of arms (a) and (b), with and without the warp: the validation set decides."""
    return [train_step(o, arm, 0, warp, steps) for arm in ("a", "b") for warp in (False, True)]


def history(o: Path, name: str) -> list[dict]:
    """The run's validation curve (``history.jsonl``, one line per epoch)."""
    path = o / "runs" / name / "history.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def val_score(o: Path, name: str, last: int = 3) -> float:
    """Mean validation PCK@10 over the last ``last`` epochs (less noisy than the best epoch)."""
    rows = [r["val"]["mean"]["pck@10"] for r in history(o, name) if "mean" in r.get("val", {})]
    return sum(rows[-last:]) / len(rows[-last:]) if rows else float("nan")


def warp_decision(o: Path) -> dict[str, bool]:
    """Per arm, whether it trains with the warp: (a) from its own pilot, (b, c, d) from (b)'s."""
    path = o / "runs" / "warp_decision.json"
    if path.is_file():
        return json.loads(path.read_text())["warp"]
    scores = {name: val_score(o, name) for name in ("a-s0", "a-warp-s0", "b-s0", "b-warp-s0")}
    if any(math.isnan(v) for v in scores.values()):
        raise SystemExit(f"the warp pilot is incomplete (validation PCK@10 {scores}); run the train phase")
    a = scores["a-warp-s0"] > scores["a-s0"]
    b = scores["b-warp-s0"] > scores["b-s0"]
    decision = {"a": a, "b": b, "c": b, "d": b}
    path.write_text(json.dumps({"warp": decision, "val_pck10_last3": scores,
                                "rule": "warp where its mean validation PCK@10 over the last 3 epochs is higher; "
                                        "(a) from its own pilot, (b), (c), (d) from (b)'s"}, indent=1) + "\n")
    print(f"[warp] validation PCK@10 (last 3 epochs) {scores} -> warp {decision}", flush=True)
    return decision


def main_train_steps(o: Path, steps: int | None, arms: str, seeds: tuple[int, ...]) -> list[Step]:
    warp = warp_decision(o)
    return [train_step(o, arm, seed, warp[arm], steps) for seed in seeds for arm in arms
            if not (seed == 0 and arm in "ab")]


def final_runs(o: Path, arms: str, seeds: tuple[int, ...]) -> dict[str, str]:
    """{row name: run name} of the runs that make the results (the warp decision applied)."""
    warp = warp_decision(o)
    return {f"{ARM_NAMES[a]}-s{s}": run_name(a, s, warp[a]) for a in arms for s in seeds}


def eval_steps(o: Path, size: int, max_pairs: int, arms: str, seeds: tuple[int, ...], sets: list[str]) -> list[Step]:
    """Per held-out set, one ``endomix eval`` of every trained run (its best validation checkpoint), the
    untrained model, the identity, SIFT and DISK / ALIKED + LightGlue on the same pairs."""
    runs = final_runs(o, arms, seeds)
    checkpoints = [f"{o}/models/{row}.pt" for row in runs]
    out = []
    for name in sets:
        argv = ("eval", *sum((("--checkpoint", c) for c in checkpoints), ()), "--random-preset", "tiny", "--sift",
                "--disk-lightglue", "--aliked-lightglue", "--data", f"{o}/heldout/{name}", "--config",
                str(REPO / "pipelines" / "experiment_eval.toml"), "--size", str(size), "--max-pairs",
                str(max_pairs), "--device", "cpu", "--out", f"{o}/eval/{name}.json")
        out.append(Step(f"eval-{name}", argv, o / "eval" / name, "eval"))
    return out


def link_videos(o: Path) -> None:
    """``videos/<scene>.mp4`` -> ``sim/<scene>/video.mp4``, so that ``clip`` names the clips by scene."""
    (o / "videos").mkdir(parents=True, exist_ok=True)
    for name in ("colon0", "bronchus1"):
        link = o / "videos" / f"{name}.mp4"
        if not link.exists():
            link.symlink_to(o / "sim" / name / "video.mp4")


def link_models(o: Path, arms: str, seeds: tuple[int, ...]) -> None:
    """``models/<arm>-s<seed>.pt`` -> ``runs/<run>/best.pt``, so that the eval rows are named by arm and seed."""
    (o / "models").mkdir(parents=True, exist_ok=True)
    for row, run in final_runs(o, arms, seeds).items():
        link = o / "models" / f"{row}.pt"
        with contextlib.suppress(FileNotFoundError):
            link.unlink()
        link.symlink_to(o / "runs" / run / "best.pt")


def _launch(step: Step, threads: int, force: bool) -> subprocess.Popen | None:
    marker = step.output.parent / f".done-{step.output.name}"
    if marker.exists() and not force:
        print(f"[skip] {step.name}: {step.output} is complete", flush=True)
        return None
    argv = list(step.argv)
    if step.name == "clip-sim":
        link_videos(step.output.parents[1])
    if step.resumable and (step.output / "last.pt").exists():
        argv.append("--resume")
    print(f"\n$ endomix {' '.join(shlex.quote(a) for a in argv)}", flush=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    step.output.parent.mkdir(parents=True, exist_ok=True)
    out = open(step.stdout, "w") if step.stdout is not None else None  # noqa: SIM115 (closed in _finish)
    proc = subprocess.Popen([sys.executable, "-m", "endomix", *argv], env=env, stdout=out)
    proc.step, proc.t0, proc.out = step, time.time(), out  # type: ignore[attr-defined]
    return proc


def _finish(proc: subprocess.Popen) -> float:
    rc = proc.wait()
    step, dt = proc.step, time.time() - proc.t0  # type: ignore[attr-defined]
    if proc.out is not None:  # type: ignore[attr-defined]
        proc.out.close()  # type: ignore[attr-defined]
    if rc != 0:
        raise SystemExit(f"step '{step.name}' failed (exit {rc}); its message is above. Re-run: finished steps "
                         "are skipped")
    (step.output.parent / f".done-{step.output.name}").write_text(f"{dt:.1f} s\n")
    print(f"[done] {step.name} in {dt:.0f} s (load {os.getloadavg()[0]:.2f})", flush=True)
    return dt


def run_steps(steps: list[Step], threads: int, jobs: int, force: bool = False) -> None:
    """Run ``steps`` with at most ``jobs`` at once, in order; the first failure stops the rest."""
    running: list[subprocess.Popen] = []
    try:
        for step in steps:
            while len(running) >= jobs:
                done = next((p for p in running if p.poll() is not None), None)
                if done is None:
                    time.sleep(1.0)
                    continue
                running.remove(done)
                _finish(done)
            proc = _launch(step, threads, force)
            if proc is not None:
                running.append(proc)
        while running:
            _finish(running.pop(0))
    finally:
        for p in running:
            p.terminate()


# ---- report ----

#: Columns of the results tables, in order, where the eval report has them.
METRICS = ("P@1", "P@3", "P@5", "correct@3", "AUC@5", "AUC@10", "AUC@20")


def _mean_sd(values: list[float]) -> tuple[float, float]:
    n = len(values)
    m = sum(values) / n
    sd = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return m, sd


def summarise(o: Path, arms: str, seeds: tuple[int, ...], sets: list[str]) -> dict:
    """Per set: each arm's mean and sample SD over seeds, and the reference rows (one value each)."""
    out: dict = {}
    for name in sets:
        path = o / "eval" / f"{name}.json"
        if not path.is_file():
            continue
        rep = json.loads(path.read_text())
        rows = {r["method"]: r for r in rep["rows"]}
        cols = [c for c in METRICS if c in rep["columns"]]
        table: dict[str, dict] = {}
        for arm in arms:
            per_seed = [rows.get(f"EndoMatcher ({ARM_NAMES[arm]}-s{s})") for s in seeds]
            per_seed = [r for r in per_seed if r is not None]
            if per_seed:
                table[ARM_NAMES[arm]] = {c: _mean_sd([float(r[c]) for r in per_seed if r.get(c) is not None])
                                         for c in cols} | {"seeds": len(per_seed)}
        for method, r in rows.items():
            if not method.startswith("EndoMatcher (") or "random" in method:
                table[method] = {c: (float(r[c]), None) for c in cols if r.get(c) is not None} | {"seeds": 1}
        out[name] = {"pairs": rows and next(iter(rows.values())).get("pairs"), "columns": cols, "rows": table}
    return out


def _fmt(cell: tuple[float, float | None] | None) -> str:
    if cell is None:
        return "n/a"
    m, sd = cell
    return f"{m:.1f}" if sd is None else f"{m:.1f} ± {sd:.1f}"


def report(o: Path, arms: str, seeds: tuple[int, ...], sets: list[str], img: Path | None) -> str:
    """Markdown tables (mean ± SD over seeds) per held-out set, the goal check and the curve plot."""
    summary = summarise(o, arms, seeds, sets)
    if not summary:
        raise SystemExit(f"no evaluation found under {o / 'eval'}; run the eval phase first")
    lines = []
    for name, s in summary.items():
        cols = s["columns"]
        lines += [f"### {name} ({s['pairs']} pairs)", "", "| method | " + " | ".join(cols) + " |",
                  "|---|" + "---|" * len(cols)]
        for method, row in s["rows"].items():
            lines.append(f"| {method} | " + " | ".join(_fmt(row.get(c)) for c in cols) + " |")
        lines.append("")
    lines += goal_lines(summary)
    decision = o / "runs" / "warp_decision.json"
    if decision.is_file():
        lines += ["", f"warp decision: `{decision.read_text().strip()}`"]
    (o / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    if img is not None:
        plot_curves(o, arms, seeds, img / "experiment_curves.png")
        plot_results(summary, img / "experiment_results.png")
        lines.append(f"plots: {img / 'experiment_curves.png'}, {img / 'experiment_results.png'}")
    return "\n".join(lines)


def goal_lines(summary: dict) -> list[str]:
    """The issue's two goals, checked on the numbers: (b) or (c) above (a) and (d) by more than the seed
    spread on the real held-out sets; the best arm above SIFT on P@3 somewhere."""
    lines = ["Goal check (P@3, mean ± SD over seeds):"]
    for name in REAL_SETS:
        rows = summary.get(name, {}).get("rows", {})
        if not all(ARM_NAMES[a] in rows for a in "abcd"):
            continue
        for mix in ("b", "c"):
            m, sd = rows[ARM_NAMES[mix]]["P@3"]
            beats = all(m - sd > rows[ARM_NAMES[o]]["P@3"][0] + rows[ARM_NAMES[o]]["P@3"][1] for o in "ad")
            verdict = "beats both beyond the spread" if beats else "no"
            lines.append(f"- {name}: ({mix}) {m:.1f} ± {sd:.1f} vs (a) {_fmt(rows[ARM_NAMES['a']]['P@3'])}, "
                         f"(d) {_fmt(rows[ARM_NAMES['d']]['P@3'])}: {verdict}")
    for name, s in summary.items():
        rows = s["rows"]
        arms = {k: v["P@3"][0] for k, v in rows.items() if k in ARM_NAMES.values() and "P@3" in v}
        sift = next((v["P@3"][0] for k, v in rows.items() if k.startswith("SIFT") and "P@3" in v), None)
        if arms and sift is not None:
            best = max(arms, key=arms.get)
            lines.append(f"- {name}: best arm {best} P@3 {arms[best]:.1f} vs SIFT {sift:.1f}: "
                         f"{'above' if arms[best] > sift else 'below'}")
    return lines


def plot_curves(o: Path, arms: str, seeds: tuple[int, ...], path: Path) -> None:
    """Validation PCK@10 against the step for every run, one panel per validation domain (each stage
    validates on the domains of its own label types, so (a) has only the synthetic panel, (d) only the
    depth one and (c) moves from the first to the second at its stage change)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"a": "tab:blue", "b": "tab:orange", "c": "tab:green", "d": "tab:red"}
    domains = (("val-synthetic", "synthetic pairs of simulated frames"), ("val-depth", "exact depth labels"))
    fig, axes = plt.subplots(1, len(domains), figsize=(13, 4.5))
    for run_dir in sorted((o / "runs").glob("*-s[0-9]")):
        name = run_dir.name
        arm, warp = name[0], "-warp-" in name
        rows = history(o, name)
        if arm not in arms or not rows:
            continue
        for ax, (dom, _) in zip(axes, domains, strict=True):
            pts = [(r["global_step"], r["val"][dom]["pck@10"]) for r in rows
                   if r["val"].get(dom, {}).get("pck@10") is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), color=colours[arm], ls="--" if warp else "-", alpha=0.8,
                        marker=".", label=name)
    for ax, (dom, title) in zip(axes, domains, strict=True):
        ax.set_xlabel("optimiser step")
        ax.set_ylabel("validation PCK@10 (%, 128 px)")
        ax.set_title(f"{dom}: {title}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    fig.suptitle("Validation curves (simulated colon 4 + bronchus 5); dashed: with the target warp")
    fig.tight_layout()
    _save(fig, path)


def plot_results(summary: dict, path: Path) -> None:
    """P@3 per held-out set: each arm's mean with the seed SD as an error bar, and the reference rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    methods = list(dict.fromkeys(m for s in summary.values() for m in s["rows"]))
    fig, ax = plt.subplots(figsize=(13, 4.5))
    width = 0.8 / len(methods)
    x = np.arange(len(summary))
    for i, m in enumerate(methods):
        cells = [s["rows"].get(m, {}).get("P@3") for s in summary.values()]
        vals = [np.nan if c is None else c[0] for c in cells]
        err = [0 if c is None or c[1] is None else c[1] for c in cells]
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, vals, width, yerr=err, capsize=2, label=m)
    ax.set_xticks(x, list(summary))
    ax.set_ylabel("precision @ 3 px (%)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=6, ncol=3)
    ax.set_title("Held-out P@3: trained arms (mean ± SD over 3 seeds) and references")
    fig.tight_layout()
    _save(fig, path)


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    """Command line: build the data, train the arms, evaluate, report (or some phases of it)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="work folder (data, runs, eval JSON)")
    ap.add_argument("--only", choices=("data", "train", "eval", "report"), action="append",
                    help="run only this phase (repeatable); default: all four, in order")
    ap.add_argument("--arms", default="abcd", help="training arms (default abcd)")
    ap.add_argument("--seeds", default="0,1,2", help="training seeds (default 0,1,2)")
    ap.add_argument("--sets", default=",".join(SETS), help=f"held-out sets (default {','.join(SETS)})")
    ap.add_argument("--sim-size", type=int, default=256, help="simulated / labelled frame side, px (256)")
    ap.add_argument("--eval-size", type=int, default=256, help="input side of every method at eval (256)")
    ap.add_argument("--eval-pairs", type=int, default=20, help="pairs per held-out set, evenly spaced (20)")
    ap.add_argument("--steps", type=int, default=None, help="cap the optimiser steps of each run (default: recipe)")
    ap.add_argument("--jobs", type=int, default=2, help="commands at once in training and eval (2)")
    ap.add_argument("--threads", type=int, default=1, help="torch/OpenMP threads per command (1)")
    ap.add_argument("--force-eval", action="store_true", help="re-run the evaluation even where it is done")
    ap.add_argument("--img", type=Path, default=REPO / "docs" / "img", help="folder of the report's PNGs")
    a = ap.parse_args(argv)
    phases = set(a.only or ("data", "train", "eval", "report"))
    o = a.out.resolve()
    seeds = tuple(int(s) for s in a.seeds.split(","))
    sets = [s for s in a.sets.split(",") if s]
    bad = set(a.arms) - set(ARMS) or set(sets) - set(SETS)
    if bad:
        raise SystemExit(f"unknown arm or set {sorted(bad)}; arms {''.join(ARMS)}, sets {','.join(SETS)}")
    t0 = time.time()
    print(f"load average at start: {os.getloadavg()}", flush=True)
    if "data" in phases:
        run_steps(data_steps(o, a.sim_size), 2, 1)
    if "train" in phases:
        run_steps(pilot_steps(o, a.steps), a.threads, a.jobs)
        run_steps(main_train_steps(o, a.steps, a.arms, seeds), a.threads, a.jobs)
    if "eval" in phases:
        link_models(o, a.arms, seeds)
        run_steps(eval_steps(o, a.eval_size, a.eval_pairs, a.arms, seeds, sets), a.threads, a.jobs, a.force_eval)
    print(f"\nall steps done in {(time.time() - t0) / 60:.1f} min (load average now {os.getloadavg()})", flush=True)
    if "report" in phases:
        print(report(o, a.arms, seeds, sets, a.img))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
