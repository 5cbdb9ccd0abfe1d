"""The ``meshgpt-model`` command line. Training, sampling and evaluation land here next; for now it
reports what the model side would run on."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(
    name="meshgpt-model",
    help="Train and use MeshGPT models on datasets written by meshgpt-data.",
    no_args_is_help=True,
    add_completion=False,
)


def environment() -> dict:
    """Versions of the model stack and the devices torch can use."""
    try:
        import torch
    except ImportError:
        return {"torch": None, "hint": "pip install 'meshgpt[model]' -c constraints/cpu.txt"}
    cuda = torch.cuda.is_available()
    return {
        "torch": torch.__version__,
        "cuda": cuda,
        "cuda_version": torch.version.cuda,
        "devices": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if cuda else [],
        "threads": torch.get_num_threads(),
    }


@app.callback()
def main() -> None:
    """Train and use MeshGPT models."""


@app.command()
def plot(
    run: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="A training run directory.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG to write (default RUN/curves.png).")] = None,
) -> None:
    """Draw the loss and triangle-accuracy curves of a run to PNG."""
    from .plots import plot_run

    try:
        path = plot_run(run, out)
    except FileNotFoundError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"wrote {path}", err=True)


@app.command()
def env(as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False) -> None:
    """Show the torch version and the devices training would use."""
    info = environment()
    if as_json:
        typer.echo(json.dumps(info))
    else:
        for k, v in info.items():
            typer.echo(f"{k}: {v}")
