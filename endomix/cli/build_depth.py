"""`endomix build-depth`: exact correspondences from ground-truth depth and poses."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, finish_build, run, table


def parse_size(text: str | None) -> int | list[int] | None:
    """'384' (the long side, aspect kept) to 384, '384x320' (exact width x height) to [384, 320]."""
    from endomix.ingest.clips import parse_size as parse

    spec = parse(text)
    if spec is None:
        return None
    return spec[1] if spec[0] == "long" else [spec[1], spec[2]]


def register(app: typer.Typer) -> None:
    @app.command("build-depth")
    def build_depth_cmd(
        sources: Annotated[list[Path], typer.Argument(help="Sequence folders in the chosen format.")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Dataset folder to write.")],
        fmt: Annotated[
            str | None, typer.Option("--format", "-f", help="simcol3d | c3vd | endoslam | generic.")
        ] = None,
        config: Annotated[
            Path | None, typer.Option("--config", "-c", help="TOML recipe with a [build_depth] table.")
        ] = None,
        size: Annotated[
            str | None, typer.Option("--size", help="Resize: long side N (aspect kept) or exact WxH (default: "
                                     "keep the source size).")
        ] = None,
        intrinsics: Annotated[
            Path | None, typer.Option("--intrinsics", help="K.txt replacing the dataset's intrinsics.")
        ] = None,
        mask: Annotated[
            Path | None, typer.Option("--mask", help="A known FOV mask (PNG, white inside) replacing the format's.")
        ] = None,
        depth_scale: Annotated[
            float | None, typer.Option("--depth-scale", help="Raw depth value -> depth factor.")
        ] = None,
        domain: Annotated[
            str | None, typer.Option("--domain", help="Domain name (default: the format).")
        ] = None,
        min_gap: Annotated[
            int | None, typer.Option("--min-gap", help="Smallest frame gap of a pair.")
        ] = None,
        max_gap: Annotated[int | None, typer.Option("--max-gap", help="Largest frame gap of a pair.")] = None,
        pair_stride: Annotated[
            int | None, typer.Option("--pair-stride", help="Every k-th frame is a source.")
        ] = None,
        points: Annotated[
            int | None, typer.Option("--points-per-pair", help="Correspondences per pair.")
        ] = None,
        rel_threshold: Annotated[
            float | None, typer.Option("--rel-threshold", help="Occlusion check: relative depth tolerance.")
        ] = None,
        frames_per_clip: Annotated[
            int | None, typer.Option("--frames-per-clip", help="Frames per chunk.")
        ] = None,
        seed: Annotated[int | None, typer.Option("--seed", help="Seed of the point sampling.")] = None,
        workers: Annotated[int | None, typer.Option("--workers", "-j", help="Parallel processes.")] = None,
        executor: Annotated[str | None, typer.Option("--executor", help="local | ray.")] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Label pairs of frames with exact correspondences from ground-truth depth and camera poses.

        Example: endomix build-depth raw/C3VD/cecum_t1_a --format c3vd --intrinsics K.txt --out data/c3vd
        """

        def body() -> None:
            from endomix.config import load_config
            from endomix.labels.depth import DepthLabelConfig, build_depth

            cfg = load_config(
                DepthLabelConfig,
                config,
                {
                    "format": fmt,
                    "size": parse_size(size),
                    "intrinsics": str(intrinsics) if intrinsics else None,
                    "depth_scale": depth_scale,
                    "mask": str(mask.resolve()) if mask is not None else None,
                    "domain": domain,
                    "min_gap": min_gap,
                    "max_gap": max_gap,
                    "pair_stride": pair_stride,
                    "points_per_pair": points,
                    "rel_threshold": rel_threshold,
                    "frames_per_clip": frames_per_clip,
                    "seed": seed,
                    "workers": workers,
                    "executor": executor,
                },
                section="build_depth" if config else None,
            )
            man = build_depth(sources, out, cfg)
            if json_out:
                emit_json({"dataset": str(out), "totals": man["totals"], "failures": man["failures"],
                           "failed_inputs": man.get("input_failures", [])})
            else:
                typer.echo(table([{"dataset": str(out), **man["totals"], "failures": len(man["failures"])}]))
                for f in man["failures"]:
                    typer.echo(f"  failed {f['unit']}: {f['reason']}", err=True)
            finish_build(man, out)

        run(body, verbose, quiet)
