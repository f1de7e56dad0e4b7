"""``endomix simulate``: a procedural endoscope clip with exact depth and poses."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, run, table


def register(app: typer.Typer) -> None:
    """Add the ``simulate`` command to ``app``."""

    @app.command("simulate")
    def simulate_cmd(
        out: Annotated[
            Path, typer.Option("--out", "-o", help="Output folder (generic ground-truth layout).")
        ],
        config: Annotated[
            Path | None, typer.Option("--config", "-c", help="TOML recipe with a [simulate] table.")
        ] = None,
        frames: Annotated[int | None, typer.Option(help="Number of frames [150].")] = None,
        fps: Annotated[float | None, typer.Option(help="Frame rate [30].")] = None,
        size: Annotated[int | None, typer.Option(help="Long side N of the square frames, px: NxN (default "
                                                 "384).")] = None,
        seed: Annotated[int | None, typer.Option(help="Seed of everything random [0].")] = None,
        scene: Annotated[str | None, typer.Option(help="colon | bronchus [colon].")] = None,
        fov_deg: Annotated[
            float | None, typer.Option("--fov-deg", help="Field of view across the circle [110].")
        ] = None,
        max_rotation_deg: Annotated[
            float | None, typer.Option("--max-rotation-deg", help="Largest rotation within a 5 s clip [70].")
        ] = None,
        speed: Annotated[float | None, typer.Option(help="Camera speed, mm/s [scene default].")] = None,
        video: Annotated[
            bool | None, typer.Option("--video/--no-video", help="Also write video.mp4 [yes].")
        ] = None,
        overwrite: Annotated[
            bool, typer.Option("--overwrite", help="Replace an existing --out folder.")
        ] = False,
        threads: Annotated[int | None, typer.Option(help="Render threads [CPUs, at most 4].")] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Render a textured lumen from a moving endoscope, with exact z-depth, poses and K.

        Example: endomix simulate --out sim/colon0 --frames 150 --size 384 --scene colon --seed 0
        """

        def body() -> None:
            from endomix.config import load_config
            from endomix.errors import InputError
            from endomix.simulate import SimulateConfig, simulate

            overrides = {
                "frames": frames,
                "fps": fps,
                "size": size,
                "seed": seed,
                "scene": scene,
                "fov_deg": fov_deg,
                "max_rotation_deg": max_rotation_deg,
                "speed": speed,
                "video": video,
            }
            cfg = load_config(SimulateConfig, config, overrides, section="simulate" if config else None)
            if threads is not None and threads < 1:
                raise InputError(f"--threads must be >= 1, got {threads}")
            summary = simulate(out, cfg, overwrite=overwrite, threads=threads)
            if json_out:
                emit_json(summary)
            else:
                keys = [
                    "out",
                    "scene",
                    "frames",
                    "size",
                    "seconds",
                    "frames_per_s",
                    "rotation_max_deg",
                    "translation_path_mm",
                ]
                typer.echo(table([{k: summary[k] for k in keys}]))

        run(body, verbose, quiet)
