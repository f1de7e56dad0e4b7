"""`endomix build-mix`: every domain of a mix file (pipelines/endomix6.toml) built with its recipe."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, check_out_folder, emit_json, run, table


def register(app: typer.Typer) -> None:
    @app.command("build-mix")
    def build_mix_cmd(
        mix_file: Annotated[Path, typer.Argument(help="Mix file: [mix] settings and one [[sources]] table per "
                                                 "domain (domain, kind, recipe, input).")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Folder of the datasets (OUT/<domain>) and the "
                                          "clips (OUT/clips/<domain>); resumable.")],
        root: Annotated[Path | None, typer.Option("--root", help="Where relative inputs are (default: the "
                                                  "current folder).")] = None,
        only: Annotated[list[str] | None, typer.Option("--only", help="Build only this domain (repeatable).")
                        ] = None,
        workers: Annotated[int, typer.Option("--workers", help="Work units in parallel (local processes or Ray "
                                             "CPUs).")] = 1,
        executor: Annotated[str, typer.Option("--executor", help="local or ray.")] = "local",
        ray_address: Annotated[str | None, typer.Option("--ray-address", help="Join this Ray cluster (every "
                                                        "machine must see --out).")] = None,
        markdown: Annotated[bool, typer.Option("--markdown", help="Print Table I as markdown.")] = False,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Build every source of a mix with its recipe (depth, SfM, synthetic), then Table I and verify.

        Finished, verified domains are skipped. A missing input is named, the others are built, exit 2.

        Example: endomix build-mix pipelines/endomix6.toml --out data/ --workers 2
        """

        def body() -> None:
            from endomix.cli.common import markdown_table
            from endomix.errors import InputError
            from endomix.executors import ExecutorConfig
            from endomix.labels.mix import build_mix
            from endomix.report.stats import COLUMNS, stats_rows

            check_out_folder(out)
            ex = ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address)  # type: ignore[arg-type]
            report = build_mix(mix_file, out, ex, root=root, only=only or None)
            if json_out:
                emit_json(report)
            else:
                rows = [{"domain": e["domain"], "kind": e["kind"], "status": e["status"],
                         "pairs": (e.get("totals") or {}).get("pairs", ""), "seconds": e["seconds"]}
                        for e in report["sources"]]
                typer.echo(table(rows, ["domain", "kind", "status", "pairs", "seconds"]))
                if report["stats"] is not None:
                    typer.echo("\nTable I:")
                    fmt = markdown_table if markdown else table
                    typer.echo(fmt(stats_rows(report["stats"]), COLUMNS))
                typer.echo("\nverify:" if report["verify"] else "\nverify: no dataset was built")
                for d, probs in report["verify"].items():
                    typer.echo(f"  {d}: {'ok' if not probs else f'{len(probs)} problem(s): {probs[0]}'}")
            for e in report["sources"]:
                if e["status"] == "failed":
                    typer.echo(f"failed {e['domain']}: {e['error']}", err=True)
            if report["failed"]:
                n, total = len(report["failed"]), len(report["sources"])
                rest = f"the others are in {out}" if n < total else "none was built"
                raise InputError(f"{n} of {total} source(s) failed (listed above: {', '.join(report['failed'])}); "
                                 f"{rest}")

        run(body, verbose, quiet)
