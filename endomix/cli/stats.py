"""`endomix stats`: per-domain counts of datasets, the paper's Table I."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, markdown_table, run, table


def register(app: typer.Typer) -> None:
    @app.command("stats")
    def stats_cmd(
        datasets: Annotated[list[Path], typer.Argument(help="Dataset folders (each with manifest.json).")],
        markdown: Annotated[bool, typer.Option("--markdown", help="Print a markdown table.")] = False,
        plots: Annotated[Path | None, typer.Option("--plots", help="Write PNG histograms into this folder.")
                         ] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Per-domain sequences, frames, pairs, correspondences per pair, frame gaps and size on disk.

        Example: endomix stats data/synthetic data/c3vd --markdown --plots reports/stats
        """

        def body() -> None:
            from endomix.report.stats import (
                COLUMNS,
                QUALITY_COLUMNS,
                dataset_stats,
                quality_rows,
                stats_rows,
                write_plots,
            )

            stats = dataset_stats(datasets)
            if plots is not None:
                stats["plots"] = [str(p) for p in write_plots(datasets, plots)]
            if json_out:
                emit_json(stats)
            elif markdown:
                typer.echo(markdown_table(stats_rows(stats), COLUMNS))
            else:
                typer.echo(table(stats_rows(stats), COLUMNS))
            if not json_out and quality_rows(stats):
                typer.echo("\nlabel quality (SfM; track length, triangulation angle in degrees, point error in px):")
                fmt = markdown_table if markdown else table
                typer.echo(fmt(quality_rows(stats), QUALITY_COLUMNS))

        run(body, verbose, quiet)
