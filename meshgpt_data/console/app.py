"""Help pages for both command lines that read well in a pipe at 80 columns.

:class:`App` is a ``typer.Typer`` whose help uses click's plain two-column layout instead of
rich's boxed table (whose six columns leave a long option name cut to ``--commitment-we…`` and
its text ~26 characters at 80 columns): option names stay whole, choices show as
``<tiny|paper>``, flags show no type, docstrings are re-wrapped into paragraphs (a hard line
break in the source never splits a sentence), usage lines name arguments in capitals
(``SRC``), and text is wrapped between words only, never at a hyphen (``--min-lr`` stays one
word).
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence

import typer
from typer.core import TyperArgument, TyperCommand, TyperGroup

_BaseFormatter = typer.Context.formatter_class


def wrap_text(text: str, width: int, initial_indent: str = "", subsequent_indent: str = "",
              preserve_paragraphs: bool = False) -> str:
    """Like click's ``wrap_text``, but breaking lines between words only (no hyphen breaks, no
    split words). Paragraphs are separated by blank lines; one whose first line is ``\\b`` is
    kept as written."""
    wrapper = textwrap.TextWrapper(width, initial_indent=initial_indent, subsequent_indent=subsequent_indent,
                                   break_on_hyphens=False, break_long_words=False, replace_whitespace=False)
    text = text.expandtabs()
    if not preserve_paragraphs:
        return wrapper.fill(" ".join(text.split()))
    out = []
    for block in textwrap.dedent(text).split("\n\n"):
        lines = block.strip("\n").splitlines()
        if not lines:
            continue
        if lines[0].strip() == "\b":
            out.append("\n".join(initial_indent + line for line in lines[1:]))
        else:
            out.append(wrapper.fill(" ".join(block.split())))
    return "\n\n".join(out)


class HelpFormatter(_BaseFormatter):
    """click's formatter with :func:`wrap_text` for paragraphs and the option list."""

    def write_text(self, text: str) -> None:
        indent = " " * self.current_indent
        self.write(wrap_text(text, self.width, indent, indent, preserve_paragraphs=True))
        self.write("\n")

    def write_dl(self, rows: Sequence[tuple[str, str]], col_max: int = 30, col_spacing: int = 2) -> None:
        rows = [tuple(r) + ("",) * (2 - len(r)) for r in rows]
        first_col = min(max((len(r[0]) for r in rows), default=0), col_max) + col_spacing
        for first, second in rows:
            self.write(f"{'':>{self.current_indent}}{first}")
            if not second:
                self.write("\n")
                continue
            if len(first) <= first_col - col_spacing:
                self.write(" " * (first_col - len(first)))
            else:
                self.write("\n" + " " * (first_col + self.current_indent))
            lines = wrap_text(second, max(self.width - first_col - 2, 10), preserve_paragraphs=True).splitlines()
            self.write(f"{lines[0] if lines else ''}\n")
            for line in lines[1:]:
                self.write(f"{'':>{first_col + self.current_indent}}{line}\n")


class HelpContext(typer.Context):
    formatter_class = HelpFormatter


def _usage_name(param: TyperArgument) -> str:
    name = (param.metavar or param.name or "").upper()
    name = name if param.required else f"[{name}]"
    return name + ("..." if param.nargs != 1 else "")


class Command(TyperCommand):
    """A command with :class:`HelpFormatter` help and ``SRC`` / ``[SRC]`` in its usage line."""

    context_class = HelpContext

    def collect_usage_pieces(self, ctx) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        return pieces + [_usage_name(p) for p in self.get_params(ctx) if isinstance(p, TyperArgument)]


class Group(TyperGroup):
    """A command group with :class:`HelpFormatter` help."""

    context_class = HelpContext


class App(typer.Typer):
    """``typer.Typer`` with plain help (no rich boxes), :class:`Group` and :class:`Command`,
    and ``no_args_is_help``; shell completion (``--install-completion``) where
    ``add_completion=True`` is given (the two top-level CLIs)."""

    def __init__(self, **kwargs):
        kwargs.setdefault("cls", Group)
        kwargs.setdefault("rich_markup_mode", None)
        kwargs.setdefault("add_completion", False)
        kwargs.setdefault("no_args_is_help", True)
        super().__init__(**kwargs)

    def command(self, *args, **kwargs):
        kwargs.setdefault("cls", Command)
        return super().command(*args, **kwargs)

    def __call__(self, *args, **kwargs):
        """Run the CLI; a command whose optional dependency is not installed ends with one line
        naming the extra that brings it (exit 1), not a traceback."""
        try:
            return super().__call__(*args, **kwargs)
        except ModuleNotFoundError as e:
            extra = EXTRAS.get((e.name or "").split(".")[0])
            if extra is None:
                raise
            import sys

            print(f"error: this command needs {e.name}, which the install left out: "
                  f"pip install 'meshgpt[{extra}]' (the README's install has every extra)", file=sys.stderr)
            raise SystemExit(1) from None


#: Optional imports -> the extra of pyproject.toml that installs them.
EXTRAS = {
    **dict.fromkeys(("bpy", "pymeshlab", "trimesh", "pebble", "PIL", "matplotlib", "scipy", "mapbox_earcut"), "decimate"),
    **dict.fromkeys(("torch", "torch_geometric", "safetensors", "vector_quantize_pytorch"), "model"),
    "flask": "web",
    "ray": "ray",
}


_IRREGULAR = {"vertex": "vertices", "index": "indices"}


def plural(word: str, n: int) -> str:
    """``word`` for one, its plural otherwise (``mesh`` -> ``meshes``, ``model`` -> ``models``)."""
    if n == 1:
        return word
    head, _, last = word.rpartition(" ")
    if last in _IRREGULAR:
        last = _IRREGULAR[last]
    elif last.endswith(("s", "sh", "ch", "x")):
        last += "es"
    else:
        last += "s"
    return f"{head} {last}" if head else last


def counted(n: int, word: str) -> str:
    """``"1 mesh"``, ``"3 meshes"``, ``"1,024 faces"``."""
    return f"{n:,} {plural(word, n)}"


def package_version() -> str:
    """The installed version of this project (``meshgpt``), or ``unknown`` from a bare checkout."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("meshgpt")
    except PackageNotFoundError:
        return "unknown"


def add_version_option(app: typer.Typer, name: str, help: str) -> None:
    """The top-level callback of ``app``: its ``help`` and ``--version`` (prints ``NAME VERSION``
    and exits)."""

    def show(value: bool) -> None:
        if value:
            typer.echo(f"{name} {package_version()}")
            raise typer.Exit()

    @app.callback(help=help)
    def main(version: bool = typer.Option(False, "--version", callback=show, is_eager=True,
                                          help="Print the version and exit.")) -> None:
        pass


def replaceable_output(out, overwrite: bool, what: str, marker: str = "manifest.jsonl") -> str | None:
    """The rule of commands that write a folder of files (export, sample, complete): an empty or
    new ``out`` is fine; a non-empty one needs ``overwrite`` and must hold an earlier output of
    the same kind (``marker`` in it), which is then deleted. Returns the reason to refuse, or
    None when ``out`` is ready."""
    import shutil
    from pathlib import Path

    out = Path(out)
    if out.exists() and not out.is_dir():
        return f"--out {out} is a file; {what} are written into a folder"
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            return f"--out {out} is not empty; write into an empty folder, or add --overwrite to replace the {what} there"
        if not (out / marker).is_file():
            return f"--out {out} holds files that are not {what} (no {marker}); --overwrite replaces only those"
        shutil.rmtree(out)
    return None
