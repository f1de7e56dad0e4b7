"""`endomix build-synthetic`: homography-warp pairs from real frames, written as shards."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, finish_build, run
from endomix.errors import EndomixError

OptInt = int | None
OptFloat = float | None


def register(app: typer.Typer) -> None:
    @app.command("build-synthetic")
    def build_synthetic_cmd(
        sources: Annotated[list[Path], typer.Argument(
            help="Clip folders or clips roots, image folders, images or videos.")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Dataset folder to write (or resume).")],
        config: Annotated[Path | None, typer.Option(
            "--config", help="TOML recipe with a [build_synthetic] table.")] = None,
        pairs_per_image: Annotated[OptInt, typer.Option(help="Warps drawn per source frame.")] = None,
        seed: Annotated[OptInt, typer.Option(help="Build seed (unit i: SeedSequence([seed, i])).")] = None,
        size: Annotated[OptInt, typer.Option(help="Long side N of the output frames, px: square crops, so "
                                             "NxN (default 384).")] = None,
        domain: Annotated[str | None, typer.Option(help="Domain name written into the shards.")] = None,
        corr_per_pair: Annotated[OptInt, typer.Option(help="Correspondences sampled per pair.")] = None,
        corner_perturb: Annotated[OptFloat, typer.Option(help="Corner moves U(-p, p) x size.")] = None,
        translation: Annotated[OptFloat, typer.Option(help="Translation U(-t, t) x size.")] = None,
        rotation: Annotated[OptFloat, typer.Option("--rotation", help="Rotation U(-r, r), degrees.")] = None,
        scale: Annotated[OptFloat, typer.Option(help="Scale log-uniform in [1/s, s].")] = None,
        min_overlap: Annotated[OptFloat, typer.Option(
            help="Share of the source FOV that must land in the target FOV.")] = None,
        max_retries: Annotated[OptInt, typer.Option(help="Draws per pair before it is skipped.")] = None,
        elastic: Annotated[bool | None, typer.Option(
            "--elastic/--no-elastic", help="Add a smooth elastic field after the homography.")] = None,
        elastic_alpha: Annotated[OptFloat, typer.Option(help="Elastic field's largest shift, px.")] = None,
        elastic_sigma: Annotated[OptFloat, typer.Option(help="Elastic field's smoothness, px.")] = None,
        encoding: Annotated[str | None, typer.Option(help="Frame encoding: png, jpeg or raw.")] = None,
        images_per_shard: Annotated[OptInt, typer.Option(help="Source frames per shard.")] = None,
        video_stride: Annotated[OptInt, typer.Option(help="Use every k-th frame of video and clip sources.")] = None,
        workers: Annotated[OptInt, typer.Option(help="Worker processes (same bytes for any).")] = None,
        executor: Annotated[str | None, typer.Option(help="local or ray.")] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Warp real frames with random homographies into exactly labelled pairs.

        Example: endomix build-synthetic data/clips /path/to/images --out data/synthetic --pairs-per-image 4
        """

        def body() -> None:
            from endomix.config import load_config
            from endomix.labels.synthetic import SyntheticConfig, build_synthetic, failed_pairs, failed_sources

            overrides = {
                "pairs_per_image": pairs_per_image, "seed": seed, "size": size, "domain": domain,
                "corr_per_pair": corr_per_pair, "corner_perturb": corner_perturb, "translation": translation,
                "rotation_deg": rotation, "scale": scale, "min_overlap": min_overlap,
                "max_retries": max_retries, "elastic": elastic, "elastic_alpha": elastic_alpha,
                "elastic_sigma": elastic_sigma, "encoding": encoding, "images_per_shard": images_per_shard,
                "video_stride": video_stride, "workers": workers, "executor": executor,
            }
            section = "build_synthetic" if config else None
            cfg = load_config(SyntheticConfig, config, overrides, section=section)
            man = build_synthetic(sources, out, cfg)
            t = man["totals"]
            summary = {
                "out": str(out), "shards": len(man["shards"]), "clips": t["clips"], "frames": t["frames"],
                "pairs": t["pairs"], "correspondences": t["correspondences"],
                "requested_pairs": man["synthetic"]["requested_pairs"], "failed_pairs": failed_pairs(man),
                "failed_units": len(man["failures"]), "failed_inputs": man.get("input_failures", []),
            }
            if json_out:
                emit_json(summary)
            else:
                typer.echo(f"{out}: {t['pairs']} pairs ({t['correspondences']} correspondences) from "
                           f"{t['clips']} source frames in {len(man['shards'])} shard(s); "
                           f"{summary['failed_pairs']} of {summary['requested_pairs']} pairs skipped, "
                           f"{summary['failed_units']} source(s) failed")
            finish_build(man, out)
            bad = failed_sources(man)
            if bad:
                # A source frame that could not be used is a failed input, even inside a good folder.
                raise EndomixError(f"{len(bad)} source frame(s) failed; first: {bad[0]['unit']}: "
                                   f"{bad[0]['reason']}; the others were built into {out}")

        run(body, verbose, quiet)
