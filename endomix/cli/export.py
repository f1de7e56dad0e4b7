"""`endomix export`: a build-sfm dataset in the layouts others read (Liu et al.'s ddl, COLMAP, hloc)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, check_out_folder, emit_json, run, table


def register(app: typer.Typer) -> None:
    @app.command("export")
    def export_cmd(
        dataset: Annotated[Path, typer.Argument(help="A dataset built by `endomix build-sfm`.")],
        fmt: Annotated[str, typer.Option("--format", "-f", help="ddl (Liu et al.'s SfM layout, read by the "
                                         "EndoMatcher authors' trainer), colmap (model, database.db, images) "
                                         "or hloc (features.h5, matches.h5 from the kept seed cache).")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Folder to write (one sub-folder per clip).")],
        cache_dir: Annotated[Path | None, typer.Option("--cache-dir", help="hloc: the build's seed cache folder "
                                                       "when it was not DATASET/cache.")] = None,
        clip: Annotated[list[str] | None, typer.Option("--clip", help="Export only this clip (repeatable).")
                        ] = None,
        jpeg_quality: Annotated[int, typer.Option("--jpeg-quality", help="ddl: JPEG quality of the frames.")
                                ] = 95,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Write each SfM clip of a dataset in another tool's layout (docs/interop.md).

        Example: endomix export data/scared --format ddl --out export/scared_ddl
        """

        def body() -> None:
            from endomix.errors import InputError
            from endomix.labels.sfm.export import export_dataset

            check_out_folder(out)
            index = export_dataset(dataset, fmt, out, cache_dir=cache_dir, clips=clip or None,
                                   jpeg_quality=jpeg_quality)
            if json_out:
                emit_json({"out": str(out), **index})
            else:
                cols = {"ddl": ["clip", "folder", "views", "points", "undistorted"],
                        "colmap": ["clip", "folder", "images", "database"],
                        "hloc": ["clip", "folder", "images", "pairs", "descriptors"]}[fmt]
                typer.echo(table([{c: e[c] for c in cols} for e in index["clips"]], cols))
                typer.echo(f"{out}: {len(index['clips'])} clip(s) in {fmt} layout; index {out / 'export.json'}")
                for f in index["failures"]:
                    typer.echo(f"failed {f['clip']}: {f['error']}", err=True)
            if index["failures"]:
                raise InputError(f"{len(index['failures'])} clip(s) could not be exported (listed above); the "
                                 f"others are in {out}")

        run(body, verbose, quiet)
