"""`endomix eval`: the paper's matching metrics for EndoMatcher checkpoints, SIFT and LoFTR, in one table."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, markdown_table, run, table


def _fmt_rows(rows: list[dict], columns: list[str]) -> list[dict]:
    """None (a metric a method cannot give) as n/a; counts as integers where they are."""
    out = []
    for r in rows:
        out.append({c: ("n/a" if r.get(c) is None else r.get(c)) for c in columns})
    return out


def register(app: typer.Typer) -> None:
    @app.command("eval")
    def evaluate_cmd(
        checkpoint: Annotated[list[Path] | None, typer.Option(
            "--checkpoint", help="EndoMatcher checkpoint (repeatable: one row each).")] = None,
        random_preset: Annotated[list[str] | None, typer.Option(
            "--random-preset", help="EndoMatcher row with random weights (tiny|base): plumbing.")] = None,
        sift: Annotated[bool, typer.Option("--sift", help="Add SIFT + FLANN (ratio test 0.8).")] = False,
        loftr: Annotated[bool, typer.Option("--loftr", help="Add LoFTR (kornia).")] = False,
        disk_lightglue: Annotated[bool, typer.Option("--disk-lightglue", help="Add DISK + LightGlue (offline "
                                                     "weights, endomix doctor).")] = False,
        aliked_lightglue: Annotated[bool, typer.Option("--aliked-lightglue", help="Add ALIKED + LightGlue.")] = False,
        loftr_weights: Annotated[str | None, typer.Option(
            "--weights", help="LoFTR weights file (default: kornia's cache).")] = None,
        loftr_weights_old: Annotated[str | None, typer.Option(
            "--loftr-weights", hidden=True, help="Deprecated name of --weights.")] = None,
        loftr_random: Annotated[bool, typer.Option(
            "--loftr-random", help="LoFTR with random weights: plumbing and speed only.")] = False,
        sequence: Annotated[list[Path] | None, typer.Option(
            "--sequence", help="Unlabelled image folder: N_pt, N_inlier, KR (repeatable).")] = None,
        data: Annotated[list[Path] | None, typer.Option(
            "--data", help="EndoMix dataset: PCK (labels), HEA (homographies) (repeatable).")] = None,
        motion: Annotated[list[Path] | None, typer.Option(
            "--motion", help="Motion-direction label file (.json/.csv): MDPA (repeatable).")] = None,
        depth: Annotated[list[Path] | None, typer.Option(
            "--depth", help="Sequence with depth and poses (e.g. `endomix simulate` output): exact ground "
            "truth (repeatable).")] = None,
        depth_format: Annotated[str | None, typer.Option(
            "--depth-format", help="Layout of --depth folders: generic (default), simcol3d, c3vd, endoslam.")] = None,
        png: Annotated[Path | None, typer.Option(
            "--png", help="Folder for match pictures of the first ground-truth pairs (correct/wrong).")] = None,
        identity: Annotated[bool | None, typer.Option(
            "--identity/--no-identity", help="The identity row x_t = x_s (default on).")] = None,
        config: Annotated[Path | None, typer.Option("--config", help="TOML with an [eval] table.")] = None,
        max_gap: Annotated[int | None, typer.Option("--max-gap", help="Sequence pairs up to this gap "
                                                    "(default 20).")] = None,
        size: Annotated[int | None, typer.Option("--size", help="Long side N of the square input of every "
                                                 "method, px (default 384).")] = None,
        max_pairs: Annotated[int | None, typer.Option("--max-pairs", help="At most this many pairs per "
                                                      "source (evenly spaced); 0 = all.")] = None,
        mode: Annotated[str | None, typer.Option("--mode", help="dense or coarse-to-fine.")] = None,
        keypoints: Annotated[str | None, typer.Option("--keypoints", help="sift or grid.")] = None,
        chunk: Annotated[int | None, typer.Option("--chunk", help="EndoMatcher heatmap block.")] = None,
        device: Annotated[str | None, typer.Option("--device", help="auto (default), cpu or cuda.")] = None,
        markdown: Annotated[bool, typer.Option("--markdown", help="Print a markdown table.")] = False,
        out: Annotated[Path | None, typer.Option("--out", "-o", help="Also write the full report as JSON.")
                       ] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Evaluate matchers against ground truth (precision, coverage, pose AUC, PCK, HEA) and the paper's metrics.

        Example: endomix eval --checkpoint runs/demo/best.pt --sift --loftr --sequence frames/ --max-gap 20

        Example: endomix eval --checkpoint best.pt --data data/synthetic --motion labels.json --markdown

        Example: endomix eval --checkpoint best.pt --sift --depth sim/bronchus9 --png pngs/
        """

        def body() -> None:
            import json
            import os

            from endomix.config import load_config
            from endomix.errors import InputError
            from matcher.eval import EvalConfig, build_methods, evaluate

            overrides = {"max_gap": max_gap, "input_size": size, "max_pairs": max_pairs, "device": device,
                         "match.mode": mode, "match.keypoints": keypoints, "match.chunk": chunk,
                         "depth_format": depth_format, "identity": identity}
            cfg = load_config(EvalConfig, config, overrides, section="eval" if config else None)
            if loftr_random and not loftr:
                raise InputError("--loftr-random needs --loftr")
            weights = loftr_weights
            if loftr_weights_old is not None:
                import logging

                logging.getLogger("endomix").warning("--loftr-weights is deprecated; use --weights")
                weights = weights or loftr_weights_old
            learned = [f for f, on in (("disk", disk_lightglue), ("aliked", aliked_lightglue)) if on]
            methods = build_methods(cfg, checkpoint or [], random_preset or [], sift, loftr, weights,
                                    loftr_random, learned)
            rep = evaluate(methods, cfg, sequence or [], data or [], motion or [], depth or [], png)
            full = {"rows": rep.rows, "columns": rep.columns, "buckets": rep.buckets,
                    "bucket_columns": rep.bucket_columns, "details": rep.details, "data": rep.data,
                    "config": rep.config}
            if out is not None:
                out.parent.mkdir(parents=True, exist_ok=True)
                from endomix.paths import atomic_write, temp_path

                atomic_write(out, json.dumps(full, indent=2, sort_keys=True, default=str),
                             temp_path(out, str(os.getpid())))
            if json_out:
                emit_json(full)
            else:
                fmt = markdown_table if markdown else table
                typer.echo(fmt(_fmt_rows(rep.rows, rep.columns), rep.columns))
                if rep.buckets:
                    typer.echo("\nby frame gap:")
                    typer.echo(fmt(_fmt_rows(rep.buckets, rep.bucket_columns), rep.bucket_columns))
                typer.echo(f"\nwithout ground truth (RANSAC self-consistency, speed): "
                           f"{', '.join(rep.data['no_ground_truth'])}; the rest is against ground truth "
                           "(docs/evaluation.md)")

        run(body, verbose, quiet)
