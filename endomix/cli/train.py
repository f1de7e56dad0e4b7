"""`endomix train`: train EndoMatcher with a staged recipe (also `torchrun ... -m endomix train`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, check_out_folder, emit_json, run, table


def _readable(row: dict) -> dict:
    """An epoch row for the table: lr in scientific notation (3e-4 is not 0.000), '-' for no PCK."""
    out = dict(row)
    out["lr"] = f"{row['lr']:.2e}"
    for k in ("pck@5", "pck@10", "pck@20"):
        v = row.get(k)
        if isinstance(v, float) and v != v:
            out[k] = "-"
    return out


def _no_validation_notes(validation: dict, epochs: list[dict]) -> list[str]:
    """Why a stage's PCK columns are '-': one line per stage that had no validation pairs."""
    lines = []
    for stage, split in validation.items():
        if split.get("val_pairs", 1) > 0 or not any(r["stage"] == stage for r in epochs):
            continue
        reasons = list(split.get("no_val_reason", {}).values())
        why = "; ".join(reasons) if reasons else "val_fraction is 0 in the recipe"
        lines.append(f"stage {stage}: no validation pairs, so PCK is '-' ({why})")
    return lines


def register(app: typer.Typer) -> None:
    @app.command("train")
    def train_cmd(
        config: Annotated[
            Path,
            typer.Option("--config", "-c", help="Training recipe (TOML), e.g. pipelines/train_paper.toml."),
        ],
        out: Annotated[
            Path, typer.Option("--out", "-o", help="Run folder: checkpoints and TensorBoard logs.")
        ],
        data: Annotated[
            list[Path] | None,
            typer.Option(
                "--data",
                "-d",
                help="A dataset folder; repeat the flag or list more folders after the options.",
            ),
        ] = None,
        extra_data: Annotated[
            list[Path] | None, typer.Argument(help="More dataset folders.", show_default=False)
        ] = None,
        val: Annotated[
            list[Path] | None,
            typer.Option(
                "--val", help="Validate on these datasets instead of a held-out split of the training data."
            ),
        ] = None,
        resume: Annotated[
            bool, typer.Option("--resume", help="Continue the run in --out from last.pt.")
        ] = False,
        init: Annotated[
            Path | None,
            typer.Option("--init", help="Start from this checkpoint's weights (e.g. from import-weights)."),
        ] = None,
        device: Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
        bf16: Annotated[
            bool, typer.Option("--bf16", help="bfloat16 autocast (CUDA; CPU works too).")
        ] = False,
        max_steps: Annotated[
            int | None,
            typer.Option(
                "--max-steps", help="Stop after N optimiser steps in total (quick runs; --resume continues)."
            ),
        ] = None,
        seed: Annotated[int | None, typer.Option("--seed", help="Override the recipe's seed.")] = None,
        workers: Annotated[int | None, typer.Option("--workers", help="Override data.workers.")] = None,
        settings: Annotated[
            list[str] | None,
            typer.Option(
                "--set",
                help="Override a recipe key outside [[stages]]: KEY=VALUE with a dotted key and a TOML value, "
                "e.g. --set data.augment.p_warp=0.5 (repeatable).",
            ),
        ] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Train EndoMatcher stage by stage (synthetic, then real) with MGDA across domains.

        Example: endomix train --config pipelines/train_demo.toml --data data/synthetic --out runs/demo

        Several processes: torchrun --nproc_per_node 4 -m endomix train --config ... --data ... --out ...
        """
        from endomix.config import parse_settings
        from endomix.errors import InputError

        def body() -> None:
            from endomix.malloc import keep_freed_memory
            from matcher.model import count_parameters
            from matcher.train import RunOptions, Trainer, load_train_config

            keep_freed_memory()  # the same tensors every step: reuse their memory (20% faster on CPU)

            check_out_folder(out)
            datasets = [*(data or []), *(extra_data or [])]
            if not datasets:
                raise InputError("no training data: pass one or more datasets with --data")
            if max_steps is not None and max_steps < 1:
                raise InputError("--max-steps must be at least 1")
            cfg = load_train_config(config, {**parse_settings(settings or []), "seed": seed, "data.workers": workers})
            opts = RunOptions(
                device=device, bf16=bf16, max_steps=max_steps or 0, resume=resume, val_data=tuple(val or ()),
                init=init,
            )
            trainer = Trainer(cfg, datasets, out, opts)
            if trainer.dist.main and not json_out:
                typer.echo(
                    f"EndoMatcher '{cfg.model.preset}' at {cfg.input_size}x{cfg.input_size}: "
                    f"{count_parameters(trainer.model):,} parameters",
                    err=True,
                )
            result = trainer.run()
            if not trainer.dist.main:
                return
            if json_out:
                emit_json(
                    {
                        "out": str(result.out),
                        "parameters": result.parameters,
                        # NaN (no validation) is not JSON: null instead.
                        "epochs": [
                            {k: (None if isinstance(v, float) and v != v else v) for k, v in r.items()}
                            for r in result.epochs
                        ],
                        "global_step": result.global_step,
                        "best_pck@10": result.best if result.best >= 0 else None,
                        "best_pck@10_by_stage": result.best_by_stage,
                        "checkpoints": result.checkpoints,
                        "stopped_early": result.stopped_early,
                    }
                )
                return
            typer.echo(
                table(
                    [_readable(r) for r in result.epochs],
                    ["stage", "epoch", "steps", "loss", "lr", "pck@5", "pck@10", "pck@20", "seconds"],
                )
                if result.epochs
                else "(no epoch ran)"
            )
            for line in _no_validation_notes(result.validation, result.epochs):
                typer.echo(line)
            for name, path in result.checkpoints.items():
                typer.echo(f"{name}: {path}")
            if result.stopped_early:
                typer.echo(f"stopped at step {result.global_step} (--max-steps); continue with --resume")

        run(body, verbose, quiet)
