"""`endomix stats`: per-domain counts of datasets, the paper's Table I."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, markdown_table, run, table


def _empty(dataset: object, man: dict) -> str:
    shards, fails = len(man.get("shards") or []), len(man.get("failures") or [])
    return (f"{dataset} is empty: it holds no pairs ({shards} shard(s), {fails} failed input(s); see its "
            "manifest's failures); rebuild it, or pass a dataset that holds pairs")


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
            from endomix.errors import EndomixError, InputError
            from endomix.report.stats import (
                COLUMNS,
                QUALITY_COLUMNS,
                dataset_stats,
                quality_rows,
                stats_rows,
                write_plots,
            )
            from endomix.shards.reader import check_checksums, load_manifest

            good, failed = [], []
            for d in datasets:  # one bad dataset must not hide the others' numbers
                try:
                    check_checksums(d)
                    man = load_manifest(d)
                    if not (man.get("totals") or {}).get("pairs"):
                        raise InputError(_empty(d, man))
                    good.append(d)
                except EndomixError as exc:
                    failed.append({"dataset": str(d), "error": str(exc)})
            if not good:
                raise InputError(failed[0]["error"] if len(failed) == 1 else
                                 f"all {len(failed)} datasets failed; first: {failed[0]['error']}")
            stats = dataset_stats(good)
            if not stats["total"]["pairs"]:  # a manifest that counts pairs its shards do not hold
                raise InputError(_empty(", ".join(str(d) for d in good), {}))
            if plots is not None:
                stats["plots"] = [str(p) for p in write_plots(good, plots)]
            stats["failed"] = failed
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
            for f in failed:
                typer.echo(f"failed {f['dataset']}: {f['error']}", err=True)
            if failed:
                raise InputError(f"{len(failed)} of {len(datasets)} datasets failed (listed above)")

        run(body, verbose, quiet)
