"""Every command's --help of both command lines, rendered as in a pipe at 80 columns (COLUMNS=80,
stdout not a terminal), reads well: option names whole, choices shown as choices, flags without a
type, usage lines naming arguments in capitals, lines filled greedily (a line only breaks where
the next word would not fit: no sentence cut by a hard line break of the source)."""

import os
import re
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import typer

from meshgpt_data.cli import app as data_app
from meshgpt_model.cli import app as model_app

BIN = Path(sys.executable).parent
#: click's formatter fills min(COLUMNS, 80) - 2 columns.
WIDTH = 78


def command_paths(app, name: str) -> list[tuple[str, tuple[str, ...], object]]:
    """(program, subcommand path, click command) for the group and every command under it."""
    out = []

    def walk(cmd, path):
        out.append((name, path, cmd))
        for sub, child in sorted(getattr(cmd, "commands", {}).items()):
            walk(child, (*path, sub))

    walk(typer.main.get_command(app), ())
    return out


COMMANDS = command_paths(data_app, "meshgpt-data") + command_paths(model_app, "meshgpt-model")


def render(program: str, path: tuple[str, ...]) -> str:
    env = {**os.environ, "COLUMNS": "80", "LINES": "40"}
    env.pop("TERMINAL_WIDTH", None)
    r = subprocess.run([str(BIN / program), *path, "--help"], env=env, capture_output=True, text=True, timeout=60,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_every_command_is_covered():
    names = {(p, path) for p, path, _ in COMMANDS}
    for needed in [("meshgpt-data", ("decimate",)), ("meshgpt-model", ("train", "autoencoder")),
                   ("meshgpt-model", ("evaluate", "generation")), ("meshgpt-model", ("study", "create"))]:
        assert needed in names
    assert len(COMMANDS) >= 30


def literal_choices(param) -> tuple | None:
    """The values of an option declared ``Literal[...]`` (or ``Optional[Literal[...]]``)."""
    annotation = param.type_descriptor.annotation
    for candidate in (annotation, *typing.get_args(annotation)):
        if typing.get_origin(candidate) is typing.Literal:
            return typing.get_args(candidate)
    return None


def greedy_breaks(lines: list[str]) -> list[str]:
    """Line pairs where a break came early: the next line continues the same text column, and
    its first word would have fit on the line before."""
    bad, listing = [], False
    for a, b in zip(lines, lines[1:]):
        if a and not a.startswith(" ") and a.endswith(":"):
            listing = True  # "Options:", "Arguments:", "Commands:": rows of a definition list follow
        if not a.strip() or not b.strip():
            continue
        col = len(b) - len(b.lstrip())
        if col == 0 or len(a) <= col or a[col - 1] != " " or a[col] == " ":
            continue  # b does not continue a's text column
        if listing and col <= 4:
            continue  # a new row of the list
        first = b.split()[0]
        if len(a.rstrip()) + 1 + len(first) <= WIDTH:
            bad.append(f"{a!r} / {b!r}")
    return bad


@pytest.mark.slow
@pytest.mark.parametrize("program,path,cmd", COMMANDS, ids=[" ".join((p, *path)) for p, path, _ in COMMANDS])
def test_help_reads_well_at_80_columns(program, path, cmd):
    text = render(program, path)
    lines = text.splitlines()
    assert all(len(line) <= 80 for line in lines), [line for line in lines if len(line) > 80]
    assert "…" not in text and "<bool>" not in text and "╭" not in text  # nothing cut, no rich boxes
    usage = lines[0]
    assert usage.startswith(f"Usage: {program}") and "{" not in usage
    for param in cmd.params:
        if param.param_type_name == "argument":
            assert (param.metavar or param.name).upper() in usage, usage
            continue
        for opt in [*param.opts, *param.secondary_opts]:
            assert re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", text), f"{opt} is cut or missing"
        choices = literal_choices(param)
        if choices:
            shown = "<" + "|".join(str(c) for c in choices) + ">"
            assert shown in text, f"{param.opts[0]}: choices not shown as {shown}"
    assert greedy_breaks(lines) == []
    commands = [line for line in lines if re.match(r"^  [a-z]+ {2,}\S", line)] if "Commands:" in text else []
    assert not any(line.endswith("...") for line in commands), commands  # short help not truncated


def test_a_bad_choice_is_refused_with_the_list():
    for program, args, choices in [
        ("meshgpt-model", ["train", "gpt", "--data", ".", "--autoencoder", ".", "--out", "x", "--preset", "huge"],
         ["'tiny'", "'paper'", "'paper-800'"]),
        ("meshgpt-data", ["export", ".", "--out", "x", "--format", "stl"], ["'obj'", "'ply'", "'npz'"]),
    ]:
        r = subprocess.run([str(BIN / program), *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and all(c in r.stderr for c in choices), r.stderr
