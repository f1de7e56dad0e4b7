"""`endomix match`: dense EndoMatcher matches for a pair of images or every pair of a sequence."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, check_out_folder, emit_json, run, table


def register(app: typer.Typer) -> None:
    @app.command("match")
    def match(
        images: Annotated[list[Path] | None, typer.Argument(help="Two images: source and target.")] = None,
        sequence: Annotated[Path | None, typer.Option(
            "--sequence", help="Match every pair of this image or clip folder up to --max-gap.")] = None,
        max_gap: Annotated[int, typer.Option("--max-gap", help="Sequence pairs: at most this many frames "
                                             "apart, by position in the folder.")] = 20,
        checkpoint: Annotated[Path | None, typer.Option("--checkpoint", help="EndoMatcher checkpoint from "
                                                        "`endomix train`.")] = None,
        method: Annotated[str, typer.Option("--method", help="endomatcher (default; needs --checkpoint), or "
                                            "disk-lightglue / aliked-lightglue (offline weights, no "
                                            "checkpoint).")] = "endomatcher",
        preset: Annotated[str | None, typer.Option("--preset", help="tiny|base (--random-weights).")] = None,
        random_weights: Annotated[bool, typer.Option("--random-weights", help="Random weights instead of a "
                                                     "checkpoint: plumbing and speed tests only.")] = False,
        config: Annotated[Path | None, typer.Option("--config", help="TOML with a [match] table.")] = None,
        size: Annotated[int | None, typer.Option("--size", help="Long side N of the square model "
                                                 "input, px (default: the model's).")] = None,
        keypoints: Annotated[str | None, typer.Option("--keypoints", help="sift (default) or grid.")] = None,
        grid_stride: Annotated[int | None, typer.Option("--grid-stride", help="Grid spacing, px.")] = None,
        max_keypoints: Annotated[int | None, typer.Option("--max-keypoints", help="Default 10000.")] = None,
        mode: Annotated[str | None, typer.Option("--mode", help="dense (default) or coarse-to-fine.")] = None,
        window: Annotated[int | None, typer.Option("--window", help="Coarse-to-fine refinement radius, px "
                                                   "(default 8: a 17x17 window).")] = None,
        cross_check: Annotated[float | None, typer.Option("--cross-check", help="Cycle-consistency radius, "
                                                          "model-input px (default 5).")] = None,
        ransac: Annotated[bool | None, typer.Option("--ransac/--no-ransac", help="Geometric verification "
                                                    "(default off).")] = None,
        ransac_method: Annotated[str | None, typer.Option("--ransac-method", help="fundamental (default) or "
                                                          "homography.")] = None,
        ransac_threshold: Annotated[float | None, typer.Option(
            "--ransac-threshold", help="px in the original images (default 5).")] = None,
        chunk: Annotated[int | None, typer.Option("--chunk", help="Keypoints per heatmap block (default "
                                                  "512).")] = None,
        fov: Annotated[str | None, typer.Option("--fov", help="auto (estimate the FOV mask, default) or "
                                                "none.")] = None,
        mask0: Annotated[Path | None, typer.Option("--mask0", help="FOV mask PNG of the source.")] = None,
        mask1: Annotated[Path | None, typer.Option("--mask1", help="FOV mask PNG of the target.")] = None,
        device: Annotated[str | None, typer.Option("--device", help="auto (default), cpu or cuda.")] = None,
        out: Annotated[Path | None, typer.Option("--out", "-o", help="Matches: a .npz or .h5 file for a pair; a "
                                                 "folder for a sequence.")] = None,
        out_format: Annotated[str, typer.Option("--format", help="Sequence files: npz or h5.")] = "npz",
        png: Annotated[Path | None, typer.Option("--png", help="Visualisation: a .png for a pair; a folder "
                                                 "for a sequence.")] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Match images with EndoMatcher: heatmap argmax per keypoint, cycle check, optional RANSAC.

        Example: endomix match a.png b.png --checkpoint runs/demo/best.pt --ransac --out m.npz --png m.png

        Example: endomix match --sequence frames/ --max-gap 5 --checkpoint best.pt --out matches/

        Example: endomix match --method disk-lightglue a.png b.png --ransac --png m.png
        """

        def body() -> None:
            from endomix.config import load_config
            from endomix.errors import InputError

            _check_sizes(images, sequence)  # before torch is imported: a bomb costs no more than its header
            from matcher.inference import MatchConfig, load_model, match_files

            overrides = {"input_size": size, "keypoints": keypoints, "grid_stride": grid_stride,
                         "max_keypoints": max_keypoints, "mode": mode, "window": window,
                         "cross_check": cross_check, "ransac": ransac, "ransac_method": ransac_method,
                         "ransac_threshold": ransac_threshold, "chunk": chunk, "fov": fov, "device": device}
            cfg = load_config(MatchConfig, config, overrides, section="match" if config else None)
            if (sequence is None) == (not images):
                raise InputError("pass either two images (A.png B.png) or --sequence DIR")
            if images and len(images) != 2:
                raise InputError(f"pass exactly two images, got {len(images)}")
            if sequence is not None:
                check_out_folder(out)
            if out_format not in ("npz", "h5"):
                raise InputError(f"--format must be npz or h5, got {out_format!r}")
            if checkpoint is not None and random_weights:
                raise InputError("--checkpoint and --random-weights exclude each other")
            if method not in ("endomatcher", "disk-lightglue", "aliked-lightglue"):
                raise InputError(f"--method must be endomatcher, disk-lightglue or aliked-lightglue, got {method!r}")
            if method != "endomatcher":
                if checkpoint is not None or random_weights:
                    raise InputError(f"--method {method} uses its own weights; drop --checkpoint/--random-weights")
                from matcher.eval.baselines import LightGlueBaseline

                model = LightGlueBaseline(method.split("-")[0], None, cfg.input_size or 384, cfg.device)
                info = {"method": method, **model.inner.weights_files}
            else:
                model, info = load_model(checkpoint, preset, random_weights, cfg.device)
            rows = match_files(model, cfg, images=images, sequence=sequence, max_gap=max_gap, out=out,
                               out_format=out_format, png=png, mask0=mask0, mask1=mask1, weights=info)
            if json_out:
                emit_json({"weights": info, "pairs": rows})
            else:
                typer.echo(table(rows, ["source", "target", "N_keypoints", "N_pt", "N_inlier", "seconds"]))

        run(body, verbose, quiet)


def _check_sizes(images: list[Path] | None, sequence: Path | None) -> None:
    """Refuse an image over the pixel budget from its header, before any model is loaded."""
    from endomix.imagefiles import check_image_file

    files = list(images or [])
    if sequence is not None and sequence.is_dir():
        folder = sequence / "frames" if (sequence / "frames").is_dir() else sequence
        files += sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp",
                                                                           ".tif", ".tiff"))
    for f in files:
        check_image_file(f)
