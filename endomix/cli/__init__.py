"""The ``endomix`` command line: one sub-command per stage, each a thin wrapper on a function API.

Command modules live beside this file and each exposes ``register(app)``: one command per file.
Heavy imports (torch, pycolmap) happen inside the commands, so ``endomix --help`` stays fast.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="endomix",
    help="Endo-Mix6 correspondence labels and EndoMatcher training for endoscopic image matching.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)



@app.callback()
def _root() -> None:
    """Endo-Mix6 correspondence labels and EndoMatcher training for endoscopic image matching.

    Stages, in the order data flows: simulate | clip -> build-synthetic | build-depth | build-sfm ->
    stats | verify | audit -> train -> match | eval. `endomix doctor` says what this machine can do.
    """


# Order is the data flow: video -> clips -> labels -> shards -> training -> evaluation.
_COMMAND_MODULES = [
    "simulate",
    "clip",
    "build_synthetic",
    "build_depth",
    "build_sfm",
    "stats",
    "verify",
    "audit",
    "train",
    "import_weights",
    "match",
    "evaluate",
    "doctor",
    "demo",
]

for _name in _COMMAND_MODULES:
    importlib.import_module(f"endomix.cli.{_name}").register(app)


def main() -> None:
    """Console-script entry point."""
    app()
