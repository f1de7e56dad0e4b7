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
            "--loftr-weights", help="LoFTR outdoor checkpoint (default: kornia's cache).")] = None,
        loftr_random: Annotated[bool, typer.Option(
            "--loftr-random", help="LoFTR with random weights: plumbing and speed only.")] = False,
        sequence: Annotated[list[Path] | None, typer.Option(
            "--sequence", help="Unlabelled image folder: N_pt, N_inlier, KR (repeatable).")] = None,
        data: Annotated[list[Path] | None, typer.Option(
            "--data", help="EndoMix dataset: PCK (labels), HEA (homographies) (repeatable).")] = None,
        motion: Annotated[list[Path] | None, typer.Option(
            "--motion", help="Motion-direction label file (.json/.csv): MDPA (repeatable).")] = None,
        config: Annotated[Path | None, typer.Option("--config", help="TOML with an [eval] table.")] = None,
        max_gap: Annotated[int | None, typer.Option("--max-gap", help="Sequence pairs up to this gap "
                                                    "(default 20).")] = None,
        size: Annotated[int | None, typer.Option("--size", help="Input side for every method (default "
                                                 "384).")] = None,
        max_pairs: Annotated[int | None, typer.Option("--max-pairs", help="At most this many pairs per "
                                                      "source (evenly spaced); 0 = all.")] = None,
        mode: Annotated[str | None, typer.Option("--mode", help="dense or coarse-to-fine.")] = None,
        keypoints: Annotated[str | None, typer.Option("--keypoints", help="sift or grid.")] = None,
        chunk: Annotated[int | None, typer.Option("--chunk", help="EndoMatcher heatmap block.")] = None,
        device: Annotated[str | None, typer.Option("--device", help="auto (default), cpu or cuda.")] = None,
        markdown: Annotated[bool, typer.Option("--markdown", help="Print a markdown table.")] = False,
        out: Annotated[Path | None, typer.Option("--out", help="Also write the full report as JSON.")] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Evaluate matchers: N_pt / N_inlier / KR, PCK, HEA, MDPA and FPS, one row per method.

        Example: endomix eval --checkpoint runs/demo/best.pt --sift --loftr --sequence frames/ --max-gap 20

        Example: endomix eval --checkpoint best.pt --data data/synthetic --motion labels.json --markdown
        """

        def body() -> None:
            import json
            import os

            from endomix.config import load_config
            from endomix.errors import InputError
            from matcher.evaluate import EvalConfig, build_methods, evaluate

            overrides = {"max_gap": max_gap, "input_size": size, "max_pairs": max_pairs, "device": device,
                         "match.mode": mode, "match.keypoints": keypoints, "match.chunk": chunk}
            cfg = load_config(EvalConfig, config, overrides, section="eval" if config else None)
            if loftr_random and not loftr:
                raise InputError("--loftr-random needs --loftr")
            learned = [f for f, on in (("disk", disk_lightglue), ("aliked", aliked_lightglue)) if on]
            methods = build_methods(cfg, checkpoint or [], random_preset or [], sift, loftr, loftr_weights,
                                    loftr_random, learned)
            rep = evaluate(methods, cfg, sequence or [], data or [], motion or [])
            full = {"rows": rep.rows, "columns": rep.columns, "details": rep.details, "data": rep.data,
                    "config": rep.config}
            if out is not None:
                out.parent.mkdir(parents=True, exist_ok=True)
                tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
                tmp.write_text(json.dumps(full, indent=2, sort_keys=True, default=str))
                tmp.replace(out)
            if json_out:
                emit_json(full)
            elif markdown:
                typer.echo(markdown_table(_fmt_rows(rep.rows, rep.columns), rep.columns))
            else:
                typer.echo(table(_fmt_rows(rep.rows, rep.columns), rep.columns))

        run(body, verbose, quiet)
