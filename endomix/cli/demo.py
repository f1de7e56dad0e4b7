"""`endomix demo`: the whole flow on built-in simulated data, as the commands a user would type.

Each step is a real ``endomix`` command run in a subprocess, printed before it runs, so the demo
doubles as a worked example. Steps whose outputs are complete are skipped by the commands
themselves (they are resumable), so re-running the demo is cheap.
"""

from __future__ import annotations

import logging
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import Quiet, Verbose, run, table
from endomix.errors import EndomixError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoStep:
    """One command of the demo and the output it leaves."""

    name: str
    argv: tuple[str, ...]
    output: str


def demo_steps(out: Path, quick: bool = False) -> list[DemoStep]:
    """The demo's commands, in data-flow order."""
    o = str(out)
    frames = "60" if quick else "150"
    size = "192" if quick else "256"
    steps = [
        DemoStep("simulate", ("simulate", "--out", f"{o}/sim", "--frames", frames, "--size", size, "--seed", "0",
                              "--scene", "colon"), f"{o}/sim"),
        DemoStep("clip", ("clip", f"{o}/sim/video.mp4", "--out", f"{o}/clips", "--seconds", "2", "--fps", "30",
                          "--size", size), f"{o}/clips"),
        DemoStep("build-sfm", ("build-sfm", f"{o}/clips", "--out", f"{o}/data/sfm", "--matcher", "sift",
                               "--max-gap", "20", "--domain", "demo-sfm"), f"{o}/data/sfm"),
        DemoStep("build-synthetic", ("build-synthetic", f"{o}/clips", "--out", f"{o}/data/synthetic",
                                     "--pairs-per-image", "2", "--size", "128", "--video-stride", "5",
                                     "--domain", "demo-synthetic"), f"{o}/data/synthetic"),
        DemoStep("stats", ("stats", f"{o}/data/sfm", f"{o}/data/synthetic", "--plots", f"{o}/plots"),
                 f"{o}/plots"),
        DemoStep("audit", ("audit", f"{o}/data/sfm", "--ground-truth", f"{o}/sim", "--plots", f"{o}/plots"),
                 f"{o}/plots"),
        DemoStep("train", ("train", "--config", str(_pipelines() / "train_demo.toml"), "--data",
                           f"{o}/data/synthetic", f"{o}/data/sfm", "--out", f"{o}/run"), f"{o}/run"),
        DemoStep("match", ("match", f"{o}/sim/frames/000000.png", f"{o}/sim/frames/000010.png",
                           "--checkpoint", f"{o}/run/best.pt", "--ransac", "--out", f"{o}/match.npz", "--png",
                           f"{o}/match.png"), f"{o}/match.png"),
        DemoStep("eval", ("eval", "--checkpoint", f"{o}/run/best.pt", "--sift", "--data", f"{o}/data/synthetic",
                          "--sequence", f"{o}/clips/video_c0000/frames", "--max-gap", "5", "--size", "128",
                          "--max-pairs", "20"), "(table above)"),
    ]
    return steps


def _pipelines() -> Path:
    return Path(__file__).resolve().parents[2] / "pipelines"


def run_demo(out: Path, quick: bool = False, extra_flags: tuple[str, ...] = ()) -> list[tuple[str, float]]:
    """Run every demo step; returns (step, seconds). Stops at the first failing step."""
    out.mkdir(parents=True, exist_ok=True)
    times = []
    for step in demo_steps(out, quick):
        cmd = [sys.executable, "-m", "endomix", *step.argv, *extra_flags]
        log.info("\n$ endomix %s", " ".join(shlex.quote(a) for a in step.argv))
        t0 = time.time()
        res = subprocess.run(cmd, check=False)
        dt = time.time() - t0
        if res.returncode != 0:
            raise EndomixError(f"demo step '{step.name}' failed (exit {res.returncode}); its message is above. "
                               f"Fix it and re-run `make demo`: finished steps are skipped")
        times.append((step.name, dt))
    return times


def register(app: typer.Typer) -> None:
    @app.command("demo")
    def demo(
        out: Annotated[Path, typer.Option("--out", "-o", help="Folder for every demo output.")] = Path("demo_out"),
        quick: Annotated[bool, typer.Option("--quick", help="A smaller clip, for a faster run.")] = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Run simulate -> clip -> build-sfm -> build-synthetic -> stats -> audit -> train -> match -> eval.

        Example: endomix demo --out demo_out
        """

        def body() -> None:
            times = run_demo(out, quick, ("--verbose",) if verbose else ())
            typer.echo("\nDemo finished. Outputs:")
            for step in demo_steps(out, quick):
                typer.echo(f"  {step.name:16s} {step.output}")
            typer.echo("\n" + table([{"step": n, "seconds": round(t, 1)} for n, t in times]))

        run(body, verbose, quiet)
