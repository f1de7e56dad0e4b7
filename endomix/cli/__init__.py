"""The ``endomix`` command line: one sub-command per stage, each a thin wrapper on a function API.

Command modules live beside this file and each exposes ``register(app)``: one command per file.
Heavy imports (torch, pycolmap) happen inside the commands, so ``endomix --help`` stays fast.
"""

from __future__ import annotations

import importlib
import typing
from typing import Annotated

import typer
from typer.models import ArgumentInfo, OptionInfo

from endomix import __version__

app = typer.Typer(
    name="endomix",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)



def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"endomix {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                          help="Print the EndoMix version and exit.")] = False,
    max_pixels: Annotated[float | None, typer.Option(
        "--max-pixels", min=0.01, max=1e5,
        help="Refuse image frames larger than this many megapixels, before decoding them (default 40, "
             "which holds 4K and 8K endoscopes); e.g. endomix --max-pixels 100 match a.png b.png ...")] = None,
) -> None:
    """Endo-Mix6 correspondence labels and EndoMatcher training for endoscopic image matching.

    Stages, in the order data flows: simulate | clip -> build-synthetic | build-depth | build-sfm ->
    stats | verify | audit -> train -> match | eval. `endomix build-mix` builds a whole mix,
    `endomix export` writes SfM data for other tools. `endomix doctor` says what this machine can do.

    Example: endomix demo --out demo_out  (the whole flow on simulated data, about 2.5 minutes on 2 CPU
    cores; it prints each command it runs). Then: endomix COMMAND --help.
    """
    if max_pixels is not None:
        import os

        from endomix.imagefiles import MAX_MPX_ENV

        # An environment variable, so worker processes of any executor see the same budget.
        os.environ[MAX_MPX_ENV] = repr(float(max_pixels))


# Order is the data flow: video -> clips -> labels -> shards -> training -> evaluation.
_COMMAND_MODULES = [
    "simulate",
    "clip",
    "build_synthetic",
    "build_depth",
    "build_sfm",
    "build_mix",
    "stats",
    "verify",
    "audit",
    "export",
    "train",
    "import_weights",
    "match",
    "evaluate",
    "doctor",
    "demo",
]

for _name in _COMMAND_MODULES:
    importlib.import_module(f"endomix.cli.{_name}").register(app)


def _endomatcher_seed(cfg, device: str):
    """build-sfm's ``--matcher endomatcher``: the trained model from matcher/, imported only when asked for."""
    from endomix.errors import InputError

    try:
        from matcher.inference.seed import seed_matcher
    except ImportError:
        raise InputError("the endomatcher matcher needs a trained checkpoint and is provided by "
                         "matcher.inference, which this install lacks; use --matcher loftr or sift") from None
    return seed_matcher(cfg, device)


def register_seed_matchers() -> None:
    """Register the seed matchers that live above endomix.features (the EndoMatcher of matcher/)."""
    from endomix.features.matchers import register_matcher

    register_matcher("endomatcher", _endomatcher_seed)


register_seed_matchers()


def _escape_markup(typer_app: typer.Typer) -> None:
    """Escape Rich markup in every help text, so "[build_sfm]" or "[default]" is shown, not eaten as a tag.

    Typer renders help through Rich, which reads square brackets as style tags and drops them. Help
    strings are written as plain text, so they are escaped once here rather than by hand in each file.
    """
    from rich.markup import escape

    seen: set[int] = set()  # option objects shared by several commands (--verbose ...) are escaped once
    callbacks = [c.callback for c in typer_app.registered_commands] + [typer_app.registered_callback.callback]
    for fn in callbacks:
        if fn is None:
            continue
        if fn.__doc__:
            fn.__doc__ = escape(fn.__doc__)
        # String annotations (from __future__) would be evaluated again into fresh, unescaped objects:
        # keep the evaluated ones.
        hints = typing.get_type_hints(fn, include_extras=True)
        for hint in hints.values():
            for meta in getattr(hint, "__metadata__", ()):
                if isinstance(meta, (OptionInfo, ArgumentInfo)) and meta.help and id(meta) not in seen:
                    seen.add(id(meta))
                    meta.help = escape(meta.help)
        fn.__annotations__ = hints


_escape_markup(app)


def main() -> None:
    """Console-script entry point."""
    from endomix.malloc import limit_arenas

    limit_arenas()  # before any thread starts: bounded memory for the builds' thread pools
    app()
