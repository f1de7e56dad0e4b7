"""`endomix verify`: check a dataset's checksums and schema."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, run
from endomix.errors import InputError


def register(app: typer.Typer) -> None:
    @app.command("verify")
    def verify(
        datasets: Annotated[list[Path], typer.Argument(help="Dataset folders (each with manifest.json).")],
        shallow: Annotated[bool, typer.Option("--shallow", help="Skip the per-correspondence bounds check.")] = False,
        deep: Annotated[bool, typer.Option("--deep", help="Also decode every frame and check every label "
                                           "array (slow).")] = False,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Check checksums, schema and label sanity of datasets (--deep: decode every frame too).

        Example: endomix verify data/endomix6/synthetic
        """
        from endomix.shards.verify import verify_dataset

        def body() -> None:
            report = {str(d): verify_dataset(d, deep=not shallow, decode=deep) for d in datasets}
            if json_out:
                emit_json({"ok": not any(report.values()), "problems": report})
            else:
                for d, probs in report.items():
                    typer.echo(f"{d}: {'ok' if not probs else f'{len(probs)} problem(s)'}")
                    for p in probs:
                        typer.echo(f"  - {p}")
            bad = [d for d, p in report.items() if p]
            if bad:
                raise InputError(f"{len(bad)} dataset(s) failed verification: {', '.join(bad)}; rebuild them")

        run(body, verbose, quiet)
