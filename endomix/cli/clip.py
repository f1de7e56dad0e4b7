"""``endomix clip``: raw videos or image folders -> fixed-length clips with field-of-view masks."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, run, table
from endomix.config import load_config
from endomix.errors import InputError


def register(app: typer.Typer) -> None:
    """Add the ``clip`` command to ``app``."""

    @app.command("clip")
    def clip_cmd(
        inputs: Annotated[
            list[Path],
            typer.Argument(help="Videos (mp4/avi/mkv/mov), image-sequence folders, or folders of videos."),
        ],
        out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (the clips root).")],
        seconds: Annotated[float | None, typer.Option(help="Clip length in seconds (default 5).")] = None,
        fps: Annotated[float | None, typer.Option(help="Output frame rate (default 30).")] = None,
        size: Annotated[
            str | None,
            typer.Option(help="Resize: long side (e.g. 384) or exact WxH (e.g. 384x384) (default: keep)."),
        ] = None,
        keep_tail: Annotated[
            bool | None,
            typer.Option(
                "--keep-tail/--drop-tail",
                help="Keep the last clip when it is shorter than --seconds (default: drop).",
            ),
        ] = None,
        source_fps: Annotated[
            float | None, typer.Option(help="Frame rate of image-folder inputs (default: --fps).")
        ] = None,
        backend: Annotated[
            str | None, typer.Option(help="Video reader: auto (OpenCV, PyAV fallback), opencv or pyav.")
        ] = None,
        strict: Annotated[
            bool | None, typer.Option("--strict/--no-strict", help="Fail (exit 2) if any input fails.")
        ] = None,
        mask: Annotated[
            Path | None,
            typer.Option(help="A known FOV mask (PNG, white inside; the source's size or aspect) instead of "
                         "detecting one."),
        ] = None,
        config: Annotated[
            Path | None, typer.Option(help="TOML recipe with a [clip] table; flags override it.")
        ] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Cut videos into clips of --seconds at --fps, with a field-of-view mask per clip.

        Frames are resampled by timestamp (nearest source frame, no interpolation); a last clip shorter than --seconds is dropped unless --keep-tail. Failed inputs are listed at the end; the exit code is 2 only if every input failed (any, with --strict). Re-running the same command skips complete clips. See docs/clips.md.

        Example: endomix clip surgery.mp4 frames_dir/ --out clips --seconds 5 --fps 30 --size 384
        """  # noqa: E501 - typer shows each docstring paragraph as one line

        def body() -> None:
            from endomix.ingest.clips import ClipConfig, make_clips

            overrides = {
                "seconds": seconds,
                "fps": fps,
                "size": int(size) if size is not None and size.strip().isdigit() else size,
                "keep_tail": keep_tail,
                "source_fps": source_fps,
                "backend": backend,
                "strict": strict,
                "mask": str(mask.resolve()) if mask is not None else None,
            }
            cfg = load_config(ClipConfig, config, overrides, section="clip" if config is not None else None)
            command = shlex.join(
                ["endomix", "clip", *map(str, inputs), "--out", str(out)]
                + [
                    f"--{k.replace('_', '-')}={v}"
                    for k, v in overrides.items()
                    if v is not None and k != "keep_tail"
                ]
                + ([] if keep_tail is None else ["--keep-tail" if keep_tail else "--drop-tail"])
                + ([] if config is None else ["--config", str(config)])
            )
            report = make_clips(inputs, out, cfg, command=command)
            if json_out:
                emit_json(report.to_dict())
            else:
                rows = [
                    {
                        "input": r["input"],
                        "kind": r.get("kind", "-"),
                        "frames": r.get("source_frames", "-"),
                        "seconds": r.get("duration_s", "-"),
                        "clips": r.get("clips", 0),
                        "new": r.get("written", 0),
                        "skipped": r.get("skipped", 0),
                        "fov": r.get("fov", "-"),
                        "status": r["status"],
                    }
                    for r in report.inputs
                ]
                typer.echo(table(rows))
                typer.echo(
                    f"{len(report.clips)} clips in {out} ({len(report.written)} written, "
                    f"{len(report.skipped)} already complete)"
                )
                if report.failures:
                    typer.echo(f"\n{len(report.failures)} failed input(s):")
                    typer.echo(table(report.failures, ["input", "error"]))
            if report.all_failed:
                raise InputError(
                    f"all {len(report.failures)} inputs failed; first: {report.failures[0]['error']}"
                )
            if cfg.strict and report.failures:
                raise InputError(f"{len(report.failures)} input(s) failed and --strict is set")

        run(body, verbose, quiet)
