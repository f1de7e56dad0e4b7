"""`endomix import-weights`: the authors' released EndoMatcher checkpoint as an EndoMix checkpoint."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, run, table


def register(app: typer.Typer) -> None:
    @app.command("import-weights")
    def import_weights(
        src: Annotated[Path, typer.Argument(help="The authors' checkpoint (.pt/.pth), read weights_only.")],
        out: Annotated[Path, typer.Option("--out", "-o", help="The EndoMix checkpoint to write (.pt).")],
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Map and check every key of the authors' EndoMatcher weights; write an 'authors' preset checkpoint.

        The file: README of github.com/Beryl2000/EndoMatcher, "Pretrained EndoMatcher Model".

        The result loads in `match --checkpoint`, `eval --checkpoint` and `train --init` (recipe preset "authors").

        Example: endomix import-weights checkpoint/checkpoint_model_epoch_10.pt --out weights/authors.pt
        """

        def body() -> None:
            from matcher.import_weights import import_authors_checkpoint

            res = import_authors_checkpoint(src, out)
            row = {"source": str(src), "out": str(res.out), "preset": "authors", "tensors": res.tensors,
                   "parameters": res.parameters, "duplicates_dropped": res.duplicates_dropped, **res.meta}
            if json_out:
                emit_json(row)
            else:
                typer.echo(table([row], list(row)))

        run(body, verbose, quiet)
