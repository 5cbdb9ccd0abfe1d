"""``meshgpt-model study create|serve|report``: a thin Typer layer over :mod:`.store` and
:mod:`.server` (registered by :mod:`meshgpt_model.cli`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from meshgpt_data.console.app import App

study_app = App(help="Run the paper's user study (Table 2). Pairs of meshes from two methods, votes, report.")


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


@study_app.command("create")
def create_cmd(
    a: Annotated[Path, typer.Option("--a", exists=True, file_okay=False, help="Folder of meshes from method A (e.g. meshgpt-model sample output); the report gives A's share.")],
    b: Annotated[Path, typer.Option("--b", exists=True, file_okay=False, help="Folder of meshes from method B (the baseline).")],
    out: Annotated[Path, typer.Option(help="The study file to write (SQLite; the shown meshes go to <out>.files/ beside it).")],
    pairs: Annotated[Optional[int], typer.Option(min=1, help="Number of pairs (default: as many as the smaller folder has meshes).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of every random choice: meshes, pairing, left/right, order.")] = 0,
    a_name: Annotated[Optional[str], typer.Option(help="Name of method A in the report (default: the folder's name).")] = None,
    b_name: Annotated[Optional[str], typer.Option(help="Name of method B in the report (default: the folder's name).")] = None,
    questions: Annotated[Literal["both", "split"], typer.Option(help="both: every pair asks about shape and triangulation; split: half the pairs each, as the paper did.")] = "both",
    render: Annotated[Literal["viewer", "cycles", "workbench"], typer.Option(help="viewer: interactive 3D only; cycles or workbench: also 8 fixed views by the project's renderer (meshgpt-model render), slower.")] = "viewer",
    render_size: Annotated[int, typer.Option(min=16, help="Pixels per rendered view.")] = 128,
    render_samples: Annotated[int, typer.Option(min=1, help="Cycles samples per pixel.")] = 32,
    up_axis: Annotated[Literal["x", "y", "z"], typer.Option(help="The files' vertical axis (samples are z-up).")] = "z",
    reference: Annotated[Optional[Path], typer.Option(exists=True, file_okay=False, help="Folder of real shapes (e.g. exported ground truth) shown on the first page, as the paper did.")] = None,
    reference_count: Annotated[int, typer.Option(min=1, help="How many reference shapes to show.")] = 4,
) -> None:
    """Create a study: pairs of meshes from two methods.

    Meshes are paired at random; left/right and the order are random per pair, all from --seed."""
    from .store import StudyError, create_study

    try:
        summary = create_study(a, b, out, pairs=pairs, seed=seed, a_name=a_name, b_name=b_name, questions=questions,
                               render=render, render_size=render_size, render_samples=render_samples, up_axis=up_axis,
                               reference=reference, reference_count=reference_count)
    except (StudyError, OSError) as e:
        _fail(str(e))
    for s in summary["skipped"]:
        typer.echo(f"skipped {s['method'].upper()} {s['name']}: {s['reason']} ({s['detail']})", err=True)
    refs = f", {summary['references']} reference shapes" if summary["references"] else ""
    typer.echo(f"wrote {out}: {summary['pairs']} pairs of {summary['meshes'] - summary['references']} meshes{refs}", err=True)


@study_app.command("serve")
def serve_cmd(
    study: Annotated[Path, typer.Argument(exists=True, dir_okay=False, metavar="STUDY", help="A study file (meshgpt-model study create).")],
    host: Annotated[str, typer.Option(help="Address to bind; the default serves this machine only.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=0, max=65535, help="Port (0: any free port).")] = 8766,
    per_participant: Annotated[Optional[int], typer.Option(min=1, help="Pairs shown to each participant (default: all).")] = None,
) -> None:
    """Serve a study to participants in their browsers.

    One pair per page; every vote is stored as it arrives (SQLite, WAL)."""
    from meshgpt_data.toolkit.browse.app import serve

    from .server import create_study_app
    from .store import StudyError

    try:
        app = create_study_app(study, per_participant)
    except (StudyError, ValueError, KeyError) as e:
        _fail(str(e))
    if host not in ("127.0.0.1", "localhost", "::1"):
        typer.echo(f"warning: serving on {host}: other machines can reach this study", err=True)
    try:
        serve(app, host=host, port=port, announce=lambda url: typer.echo(f"study at {url} (Ctrl-C to stop)", err=True))
    except OSError as e:  # port taken, address not on this machine
        _fail(f"cannot listen on {host}:{port}: {e.strerror or e}")


@study_app.command("report")
def report_cmd(
    studies: Annotated[list[Path], typer.Argument(exists=True, dir_okay=False, metavar="STUDY", help="One or more study files (one per baseline: the columns of Table 2).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON: one object per study (a list when several are given).")] = False,
) -> None:
    """Report the votes in the layout of the paper's Table 2.

    Per question: the share of votes preferring A with a 95 % Wilson interval, the votes and the
    participants."""
    from .store import StudyError, report_table, study_report

    try:
        reports = [study_report(s) for s in studies]
    except StudyError as e:
        _fail(str(e))
    if as_json:
        typer.echo(json.dumps(reports if len(reports) > 1 else reports[0]))
        return
    typer.echo(report_table(reports))
