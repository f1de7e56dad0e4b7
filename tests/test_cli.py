"""The CLI as a whole: every stage is listed and documented, and errors are one line."""

import os
import re

import pytest
import typer
from typer.testing import CliRunner

from endomix.cli import _COMMAND_MODULES, app
from endomix.cli.common import run, table
from endomix.errors import InputError

COMMANDS = ["simulate", "clip", "build-synthetic", "build-depth", "build-sfm", "build-mix", "stats", "verify",
            "audit", "export", "train", "import-weights", "match", "eval", "doctor", "demo"]


def test_every_stage_is_listed_in_data_flow_order():
    out = CliRunner().invoke(app, ["--help"], terminal_width=200).output
    out = out[out.index("Commands"):]  # the list, not the overview paragraph above it
    positions = [out.index(f" {c} ") for c in COMMANDS]
    assert positions == sorted(positions)
    assert len(_COMMAND_MODULES) == len(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help_with_an_example(command):
    res = CliRunner().invoke(app, [command, "--help"], terminal_width=200)
    assert res.exit_code == 0
    assert "Example" in res.output and "--verbose" in res.output and "--quiet" in res.output


def _raise(exc):
    def body():
        raise exc
    return body


def test_run_turns_errors_into_one_line_and_exit_codes(capsys):
    with pytest.raises(typer.Exit) as e:
        run(_raise(InputError("bad thing; do this")))
    assert e.value.exit_code == 2
    assert capsys.readouterr().err.strip() == "error: bad thing; do this"
    with pytest.raises(typer.Exit) as e:
        run(_raise(ZeroDivisionError("division by zero\nsecond line")))
    assert e.value.exit_code == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "ZeroDivisionError" in err and "--verbose" in err
    with pytest.raises(ZeroDivisionError):  # --verbose keeps the traceback
        run(_raise(ZeroDivisionError("x")), verbose=True)
    # OSErrors a user can fix (a read-only output, a full disk, a file in the way) are one line, exit 2.
    import errno

    for exc, text in [
        (OSError(errno.EROFS, "Read-only file system", "/data/out/x.h5"),
         "error: cannot write /data/out/x.h5: Read-only file system; fix its permissions or choose another --out"),
        (PermissionError(errno.EACCES, "Permission denied", "/data/out"),
         "error: cannot write /data/out: Permission denied; fix its permissions or choose another --out"),
        (FileExistsError(errno.EEXIST, "File exists", "/data/out"),
         "error: /data/out: File exists; choose another path"),
    ]:
        with pytest.raises(typer.Exit) as e:
            run(_raise(exc))
        assert e.value.exit_code == 2 and capsys.readouterr().err.strip() == text
    # Write errors name the folder and its free space (issue 22): full disk, file-size limit, I/O error.
    for code, text in [(errno.ENOSPC, r"no space left on / \([\d.]+ MB free\); free some space"),
                       (errno.EFBIG, r"cannot write in /data/out: a file grew past the file-size limit .*\([\d.]+ MB "
                                     r"free on /\)"),
                       (errno.EIO, r"cannot write in /data/out: an I/O error")]:
        with pytest.raises(typer.Exit) as e:
            run(_raise(OSError(code, os.strerror(code), "/data/out/x.h5")))
        err = capsys.readouterr().err.strip()
        assert e.value.exit_code == 2 and err.count("\n") == 0 and re.match("error: " + text, err), err


def test_table_aligns_columns():
    text = table([{"a": 1, "bb": 2.5}, {"a": 100, "bb": "x"}])
    lines = text.splitlines()
    assert lines[0] == "a    bb" and lines[2] == "1    2.500" and lines[3] == "100  x"


def _help_texts(command: str) -> list[str]:
    """The help of every option and argument of ``command``, as written in the source."""
    import click

    group = typer.main.get_command(app)
    cmd = group.get_command(click.Context(group), command)
    return [p.help for p in cmd.params if getattr(p, "help", None) and not getattr(p, "hidden", False)]


def _flat(text: str) -> str:
    for ch in "│╭╮╰╯─":
        text = text.replace(ch, " ")
    return " ".join(text.split())


@pytest.mark.parametrize("command", COMMANDS)
def test_every_option_help_is_shown_whole(command):
    res = CliRunner().invoke(app, [command, "--help"], terminal_width=400, env={"COLUMNS": "400"})
    shown = _flat(res.output)
    texts = _help_texts(command)
    assert texts
    for text in texts:
        plain = text.replace("\\[", "[")  # as written in the source (the CLI escapes "[" for Rich)
        assert " ".join(plain.split()) in shown, (command, plain)
    if command == "build-synthetic":  # the case that was eaten: "TOML recipe with a  table."
        assert "TOML recipe with a [build_synthetic] table." in shown


def test_version_and_top_level_example():
    from endomix import __version__

    res = CliRunner().invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"endomix {__version__}"
    out = CliRunner().invoke(app, ["--help"], terminal_width=200, env={"COLUMNS": "200"}).output
    assert "Example: endomix demo --out demo_out" in _flat(out) and "Stages, in the order data flows" in out


@pytest.mark.parametrize("command", COMMANDS)
def test_option_names_agree_across_commands(command):
    import click

    group = typer.main.get_command(app)
    cmd = group.get_command(click.Context(group), command)
    opts = {name: p for p in cmd.params for name in p.opts}
    if "--out" in opts:
        assert "-o" in opts["--out"].opts, command
    if "--size" in opts:
        assert opts["--size"].help.startswith(("Long side N", "Resize: long side")), command
    if "--weights" in opts:
        # --weights is for seed/baseline matcher weights only; EndoMatcher files go in --checkpoint.
        assert "LoFTR" in opts["--weights"].help and "EndoMatcher" not in opts["--weights"].help, command
    if command in ("match", "eval", "build-sfm"):
        assert "--checkpoint" in opts and "EndoMatcher" in opts["--checkpoint"].help


def test_build_sfm_model_file_names():
    from endomix.cli.build_sfm import model_file

    assert model_file("endomatcher", "best.pt", None) == "best.pt"
    assert model_file("loftr", None, "loftr.ckpt") == "loftr.ckpt"
    with pytest.raises(InputError, match="not both"):
        model_file("endomatcher", "a.pt", "b.pt")
    with pytest.raises(InputError, match="use it with --matcher endomatcher"):
        model_file("loftr", "best.pt", None)
    assert model_file("endomatcher", None, "old.pt") == "old.pt"  # deprecated spelling still works


def test_demo_steps_are_commands_and_their_recipe_exists(tmp_path):
    """The demo (endomix/cli/demo.py) runs registered commands, and its training recipe is found from
    where the module lives."""
    from endomix.cli.demo import demo_steps

    steps = demo_steps(tmp_path, quick=True)
    names = [s.argv[0] for s in steps]
    assert names == [s.name for s in steps] and set(names) <= set(COMMANDS)
    recipe = next(s.argv[s.argv.index("--config") + 1] for s in steps if s.name == "train")
    assert recipe.endswith("pipelines/train_demo.toml") and os.path.isfile(recipe)
