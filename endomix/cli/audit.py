"""`endomix audit`: labels compared with ground truth (SfM labels vs the simulator's exact geometry)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, run, table


def register(app: typer.Typer) -> None:
    @app.command("audit")
    def audit_cmd(
        dataset: Annotated[Path, typer.Argument(help="Dataset folder (with manifest.json).")],
        ground_truth: Annotated[
            list[Path] | None,
            typer.Option(
                "--ground-truth", "-g", help="Ground-truth folder the clips came from (repeatable)."
            ),
        ] = None,
        gt_format: Annotated[str, typer.Option("--gt-format", help="generic | simcol3d (depth and poses), or "
                                               "ddl | colmap (a reference reconstruction: 2-D check of the "
                                               "labels against its points and cameras).")] = "generic",
        images: Annotated[Path | None, typer.Option("--images", help="--gt-format colmap: the reference's "
                                                    "image folder (default: images/ next to or above it).")] = None,
        max_pairs: Annotated[
            int | None, typer.Option("--max-pairs", help="Score at most N pairs per clip.")
        ] = None,
        radius: Annotated[float | None, typer.Option("--radius", help="Coverage radius in pixels.")] = None,
        rel_threshold: Annotated[
            float | None,
            typer.Option("--rel-threshold", help="Ground-truth occlusion check: relative depth tolerance."),
        ] = None,
        seed: Annotated[int | None, typer.Option("--seed", help="Seed of the pair sampling.")] = None,
        plots: Annotated[
            Path | None, typer.Option("--plots", help="Write error histogram + CDF PNG here.")
        ] = None,
        overlay: Annotated[
            Path | None,
            typer.Option("--overlay", help="Draw labels of sampled pairs and per-frame points as PNGs here."),
        ] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Score labels against ground truth: pixel error, density, coverage, trajectory after alignment.

        Example: endomix audit data/sim_sfm --ground-truth data/sim/colon_000 --plots audit/ --json

        Against a reference reconstruction: endomix audit data/sfm --ground-truth SEQ --gt-format ddl
        """

        def body() -> None:
            from endomix.config import load_config
            from endomix.errors import InputError
            from endomix.report.audit import (
                GAP_COLUMNS,
                AuditConfig,
                audit_dataset,
                gap_rows,
                table_rows,
                write_overlays,
                write_plots,
            )

            cfg = load_config(
                AuditConfig,
                None,
                {
                    "gt_format": gt_format,
                    "max_pairs": max_pairs,
                    "radius": radius,
                    "rel_threshold": rel_threshold,
                    "seed": seed,
                },
            )
            if gt_format in ("ddl", "colmap"):
                from endomix.report.audit import REFERENCE_COLUMNS, audit_against_reference, reference_rows

                if not ground_truth:
                    raise InputError(f"--gt-format {gt_format} needs --ground-truth: the reference model's folder")
                if plots is not None or overlay is not None:
                    raise InputError(f"--plots and --overlay are not drawn with --gt-format {gt_format}")
                summary = audit_against_reference(dataset, list(ground_truth), gt_format, images, max_pairs,
                                                  seed if seed is not None else 0)
                if json_out:
                    emit_json(summary)
                    return
                rows, gaps = reference_rows(summary)
                typer.echo(table(rows, REFERENCE_COLUMNS))
                typer.echo("\nby gap (full-resolution and clip px):")
                typer.echo(table(gaps))
                for c in summary["clips"]:
                    fl = c["floor"]
                    floor = (f"{fl['reference_reprojection_median_px']:.3f} px (the reference's median "
                             "reprojection error)" if fl["reference_reprojection_median_px"] is not None
                             else fl["reference_reprojection_note"])
                    typer.echo(f"  {c['clip']}: floor {floor}; local affine fit residual "
                               f"{fl['affine_fit_residual_median_full_px']} full px")
                return
            if images is not None:
                raise InputError("--images goes with --gt-format colmap or ddl")
            if not ground_truth and plots is not None:
                raise InputError("--plots needs --ground-truth (there is no error to plot without it)")
            res = audit_dataset(dataset, ground_truth, cfg)
            if plots is not None:
                res.summary["plots"] = [str(p) for p in write_plots(res.errors, plots)]
            if overlay is not None:
                res.summary["overlays"] = [
                    str(p)
                    for p in write_overlays(
                        dataset, overlay, max_pairs=min(cfg.max_pairs or 8, 8), seed=cfg.seed
                    )
                ]
            if json_out:
                emit_json(res.summary)
            else:
                rows, cols = table_rows(res.summary)
                typer.echo(table(rows, cols))
                for r in res.summary["clips"]:
                    for fl in r.get("flags", []):
                        typer.echo(f"  {r['clip']}: {fl}")
                if gap_rows(res.summary):
                    typer.echo("\nby gap (all clips):")
                    typer.echo(table(gap_rows(res.summary), GAP_COLUMNS))
                for key in ("plots", "overlays"):
                    if key in res.summary:
                        typer.echo(
                            f"{key}: {len(res.summary[key])} PNG(s) in {plots if key == 'plots' else overlay}"
                        )

        run(body, verbose, quiet)
