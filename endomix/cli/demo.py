"""`endomix demo`: the whole flow on simulated data."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import Quiet, Verbose, run, table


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
        from endomix.demo import demo_steps, run_demo

        def body() -> None:
            times = run_demo(out, quick, ("--verbose",) if verbose else ())
            typer.echo("\nDemo finished. Outputs:")
            for step in demo_steps(out, quick):
                typer.echo(f"  {step.name:16s} {step.output}")
            typer.echo("\n" + table([{"step": n, "seconds": round(t, 1)} for n, t in times]))

        run(body, verbose, quiet)
