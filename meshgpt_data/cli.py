"""The ``meshgpt-data`` command line: a thin Typer layer over the library functions."""

from __future__ import annotations

import errno
import json
import sys
import warnings
from collections import Counter
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer
from rich.console import Console
from rich.table import Table

from .formats.limits import MAX_FACES
from .console.app import App, add_version_option, counted, replaceable_output
from .console.signals import Terminated, sigterm_stops

app = App(name="meshgpt-data", pretty_exceptions_enable=False, add_completion=True)
add_version_option(app, "meshgpt-data", "Prepare ShapeNet-style mesh collections for MeshGPT: sample data, planar "
                   "decimation with Hausdorff selection, sharded zarr datasets, export.")
err = Console(stderr=True, soft_wrap=True, highlight=False)  # one line per message, whatever the width


def _fail(message: str, code: int = 2) -> None:
    # soft_wrap: one error, one line, however narrow the terminal (scripts grep for it)
    err.print(f"[bold red]error:[/] {message}", soft_wrap=True)
    raise typer.Exit(code)


def os_error_text(e: OSError, out: Path | None = None) -> str:
    """One line for an error of the file system (disk full, permission denied, ...). ``out``:
    the output directory of the command, if any: only a path in it gets the advice to choose
    another ``--out``."""
    where = f": {e.filename}" if e.filename else ""
    text = f"{e.strerror or e}{where}"
    if e.errno == errno.ENOSPC:
        text += " (disk full: finished work is kept; free space and rerun the same command)"
    elif e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        in_out = out is None or not e.filename or _inside(Path(str(e.filename)), out)
        text += (" (no permission to write there; choose another --out)" if in_out
                 else " (no permission to read it)")
    return text


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.absolute().relative_to(folder.absolute())
        return True
    except ValueError:
        return folder.absolute().is_relative_to(path.absolute())  # a parent of --out


@contextmanager
def user_errors(out: Path | None = None):
    """Turn the errors a user's environment causes into one line and exit code 1 (a damaged
    dataset: exit code 2); warnings from the library (e.g. a suspicious source tree) become one
    line each on stderr."""
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = lambda message, *args, **kwargs: err.print(
            f"[yellow]warning:[/] {message}", soft_wrap=True
        )
        from .formats.spec import FormatError

        try:
            yield
        except OSError as e:
            _fail(os_error_text(e, out), code=1)
        except FormatError as e:  # a damaged or hand-edited dataset
            _fail(str(e))


def parse_memory(text: str) -> int:
    """Bytes from ``"8G"``, ``"512M"``, ``"2.5GiB"``, ``"1073741824"`` or ``"0"`` (no cap)."""
    units = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
    t = text.strip().upper().removesuffix("IB").removesuffix("B")
    unit = t[-1:] if t[-1:] in units and t[-1:] else ""
    try:
        return int(float(t[: len(t) - len(unit)]) * units[unit])
    except ValueError:
        raise typer.BadParameter(f"{text!r} is not a size like 8G, 512M or 0", param_hint="'--worker-memory'") from None


def parse_angles(text: str) -> tuple[float, ...]:
    """``"1-60"`` (inclusive integer range), ``"1,5,10.5"`` or a mix like ``"1-10,15,30"``."""
    angles: list[float] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part[1:]:
                lo, hi = (int(x) for x in part.split("-", 1))
                if lo > hi:
                    raise typer.BadParameter(f"the range {part!r} runs backwards; write it low to high ({hi}-{lo})", param_hint="'--angles'")
                angles.extend(float(a) for a in range(lo, hi + 1))
            else:
                angles.append(float(part))
        except ValueError:
            raise typer.BadParameter(
                f"{part!r} is not an angle or a range of whole degrees (examples: '1-60', '1,5,10.5', '1-10,15,30')",
                param_hint="'--angles'",
            ) from None
    if not angles:
        raise typer.BadParameter("no angles given (examples: '1-60', '1,5,10.5')", param_hint="'--angles'")
    return tuple(sorted(set(angles)))


#: ``--delimit`` words: Blender's dissolve delimit flags, lower case (``none``: the empty set).
DELIMIT_FLAGS = ("normal", "material", "seam", "sharp", "uv")


def parse_delimit(text: str) -> tuple[str, ...]:
    """``"none"`` (or empty) for no delimit, else comma-separated flags such as ``"normal"``."""
    if text.strip().lower() in ("", "none"):
        return ()
    words = [part.strip().lower() for part in text.split(",") if part.strip()]
    unknown = [w for w in words if w not in DELIMIT_FLAGS]
    if unknown:
        raise typer.BadParameter(
            f"{', '.join(repr(w) for w in unknown)} is not a delimit flag; use none or a comma-separated "
            f"list of {', '.join(DELIMIT_FLAGS)}",
            param_hint="'--delimit'",
        )
    return tuple(w.upper() for w in words)


@app.command()
def sample(
    out: Annotated[Path, typer.Argument(metavar="OUT", help="Directory to write the ShapeNetCore v2-style tree to.")],
    count: Annotated[int, typer.Option(min=1, help="Models per category (chair, table, bench, lamp).")] = 3,
    seed: Annotated[int, typer.Option(help="Seed; the same seed writes byte-identical files.")] = 0,
    low_poly: Annotated[bool, typer.Option("--low-poly", help="Build each model from two to four boxes (24 to 48 triangles, no over-tessellation): a family small enough to learn on a CPU (pipelines/micro_meshgpt.sh).")] = False,
) -> None:
    """Write a small sample tree of furniture in the ShapeNet layout.

    Procedurally generated, over-tessellated models as Y-up OBJ files with materials, UVs and seams split, like ShapeNet's, in the paper's four
    fine-tuning categories. Some models stay above 800 faces after decimation, on purpose.
    With --low-poly, the same categories built from a few boxes instead.
    """
    from .toolkit.sample import write_sample_tree

    with user_errors():
        ids = write_sample_tree(out, count=count, seed=seed, low_poly=low_poly)
    err.print(f"wrote {counted(len(ids), 'model')} to {out}")


def _stopped(e: KeyboardInterrupt, work: str = "models") -> None:
    if isinstance(e, Terminated):
        stopped = "workers stopped; " if work == "models" else ""
        err.print(f"[yellow]terminated[/] (SIGTERM): {stopped}finished {work} are saved; "
                  "rerun the same command to resume", soft_wrap=True)
        raise typer.Exit(143) from None
    err.print(f"[yellow]interrupted[/]: finished {work} are saved; rerun the same command to resume")
    raise typer.Exit(130) from None


def parse_retry(text: str) -> tuple[str, ...]:
    """``"timeout,crashed"`` -> ("timeout", "crashed"); ``"all"``: every retryable reason."""
    from .formats.spec import RETRYABLE_REASONS

    words = tuple(w.strip().lower() for w in text.split(",") if w.strip())
    if words == ("all",):
        return RETRYABLE_REASONS
    unknown = [w for w in words if w not in RETRYABLE_REASONS]
    if unknown:
        raise typer.BadParameter(
            f"{', '.join(unknown)}: only {', '.join(RETRYABLE_REASONS)} (or 'all') can be retried",
            param_hint="'--retry'",
        )
    return words


@app.command()
def decimate(
    src: Annotated[
        Path,
        typer.Argument(
            exists=True, file_okay=False, metavar="SRC", help="ShapeNetCore v2 root (synset folders) or a folder of OBJ/PLY/OFF/STL/GLB."
        ),
    ],
    out: Annotated[Path, typer.Option(help="Dataset directory to write (or resume).")] = Path("data/decimated"),
    category: Annotated[
        Optional[list[str]], typer.Option(metavar="NAME", help="Only this category: name or synset id (repeatable).")
    ] = None,
    limit: Annotated[int, typer.Option(min=0, help="Process only N models, spread over the categories (0: all).")] = 0,
    delta: Annotated[float, typer.Option(help="Hausdorff threshold, canonical units (longest side 1).")] = 0.01,
    max_faces: Annotated[int, typer.Option(min=1, help="Keep a model only if its selected variant has at most this many faces.")] = MAX_FACES,
    angles: Annotated[str, typer.Option(help="Dissolve angles in degrees: a range '1-60', a list '1,5,10', or both.")] = "1-60",
    up_axis: Annotated[Literal["x", "y", "z"], typer.Option(help="Vertical axis of the source files (ShapeNet: y); it becomes z.")] = "y",
    delimit: Annotated[str, typer.Option(metavar="<none|normal|...>", help="Blender dissolve delimit: none (default, the Decimate modifier's) or normal, which stops at edges of inconsistent winding; also material, seam, sharp, uv, comma-separated.")] = "none",
    hausdorff_samples: Annotated[int, typer.Option(min=0, help="Edge+face samples per direction, besides every vertex.")] = 4000,
    shard_size: Annotated[int, typer.Option(min=1, help="Models per shard.")] = 256,
    timeout: Annotated[float, typer.Option(min=1, help="Seconds per model before it is recorded as 'timeout'.")] = 300.0,
    max_source_faces: Annotated[int, typer.Option(min=0, help="Reject source files with more faces than this as 'too_large', before Blender (0: no limit).")] = 100_000,
    worker_memory: Annotated[str, typer.Option(help="Address-space cap per worker process (RLIMIT_AS), e.g. 8G, 4096M; a model that exceeds it is 'worker_memory' (or 'crashed' when Blender aborts), retried by a rerun with a larger cap. 0: no cap.")] = "8G",
    workers: Annotated[Optional[int], typer.Option(min=1, help="Worker processes (default: all cores).")] = None,
    ray: Annotated[Optional[str], typer.Option("--ray", help="Run on an existing Ray cluster at this address (e.g. 'auto', 'host:6379').")] = None,
    select: Annotated[Literal["paper", "within-limit"], typer.Option("--select", help="paper: the variant with the largest Hausdorff distance below --delta, then drop models over --max-faces; within-limit: the largest below --delta among the variants within --max-faces.")] = "paper",
    retry: Annotated[str, typer.Option(help="Also process again the earlier results with these reasons, whatever the limits: comma-separated from timeout, crashed, worker_memory, or 'all'. (They are retried anyway when --timeout / --worker-memory was raised.)")] = "",
    plan: Annotated[bool, typer.Option("--plan", "--dry-run", help="Write nothing: discover, show per category what a run would reuse and process, the rejections already known, and a cost estimate from timing --plan-sample models.")] = False,
    plan_sample: Annotated[int, typer.Option(min=0, help="With --plan: how many models to time (spread over the categories; 0: no estimate).")] = 6,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Delete an existing dataset in --out and start again (a rerun without it reuses every result whose source is unchanged).")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON summary on stdout (progress stays on stderr).")] = False,
    progress: Annotated[bool, typer.Option(help="Show progress on stderr: a live bar on a terminal, else a log line every --log-every seconds.")] = True,
    log_every: Annotated[float, typer.Option(min=0, help="Without a terminal: seconds between progress lines (0: only the first and last).")] = 30.0,
) -> None:
    """Decimate every model and select a variant by Hausdorff distance.

    Writes a sharded zarr dataset. Each model is cleaned and moved to the canonical frame (z up, longest side 1), dissolved in
    Blender at every angle, measured against the original (pymeshlab Hausdorff), and the variant
    with the largest distance below --delta is selected; models whose selection has more than
    --max-faces faces are rejected with a reason.

    Rerunning over the same --out resumes: results whose source is unchanged (size, mtime,
    SHA-256) are reused, new models and changed sources are processed, removed ones are dropped,
    and timeouts / crashes are retried when --timeout / --worker-memory was raised (or with
    --retry). The result equals a fresh run over the same tree, for any worker count.
    """
    from .decimate.config import DecimateConfig
    from .decimate.discovery import DiscoveryError
    from .decimate.stage import DecimateError, decimate_tree
    from .console.progress import make_progress

    try:
        config = DecimateConfig(
            angles=parse_angles(angles),
            delta=delta,
            max_faces=max_faces,
            selection=select,
            up_axis=up_axis,
            delimit=parse_delimit(delimit),
            hausdorff_samples=hausdorff_samples,
            shard_size=shard_size,
            timeout=timeout,
            max_source_faces=max_source_faces,
            worker_memory=parse_memory(worker_memory),
            categories=tuple(category or ()),
            limit=limit,
        )
    except ValueError as e:
        _fail(str(e))
    retry_reasons = parse_retry(retry)
    if plan:
        _decimate_plan(src, out, config, workers, retry_reasons, plan_sample, as_json, progress, log_every)
        return
    hook = make_progress(err, progress, log_every, "decimate")
    try:
        with user_errors(out), sigterm_stops():
            if hook:
                with hook:
                    summary = decimate_tree(src, out, config, workers=workers, ray_address=ray, overwrite=overwrite, progress=hook, retry=retry_reasons)
            else:
                summary = decimate_tree(src, out, config, workers=workers, ray_address=ray, overwrite=overwrite, retry=retry_reasons)
    except (DecimateError, DiscoveryError) as e:
        _fail(str(e))
    except KeyboardInterrupt as e:
        _stopped(e)
    report = summary.to_dict()
    if as_json:
        sys.stdout.write(json.dumps(report) + "\n")
        return
    table = Table(title=f"decimate → {out}", show_header=True)
    table.add_column("")
    table.add_column("models", justify="right")
    for key in ("discovered", "kept", "rejected", "resumed", "processed"):
        table.add_row(key, str(report[key]))
    for key in ("new", "changed", "retried"):
        if report[key]:
            table.add_row(f"  processed: {key}", str(report[key]))
    if report["removed"]:
        table.add_row("removed (no longer in the source)", str(report["removed"]))
    for reason, n in report["rejection_counts"].items():
        table.add_row(f"  rejected: {reason}", str(n))
    table.add_row("seconds", f"{report['seconds']:.1f}")
    Console().print(table)


def _decimate_plan(src, out, config, workers, retry, sample, as_json, progress, log_every) -> None:
    """``decimate --plan``: what a run would do, and what it would cost; writes nothing."""
    from .decimate.discovery import DiscoveryError
    from .decimate.stage import DecimateError, plan_tree
    from .console.progress import LineProgress, duration, plan_text

    hook = LineProgress(err, log_every, "plan") if progress else None
    try:
        with user_errors(out), sigterm_stops():
            report = plan_tree(src, out, config, workers=workers, retry=retry, sample=sample, progress=hook)
    except (DecimateError, DiscoveryError) as e:
        _fail(str(e))
    except KeyboardInterrupt as e:
        _stopped(e)
    if as_json:
        sys.stdout.write(json.dumps(report) + "\n")
        return
    console = Console()
    if report["refusal"]:
        console.print(f"[red]a run would be refused:[/] {report['refusal']}", soft_wrap=True)
    console.print("plan: " + plan_text(report["plan"]), soft_wrap=True, highlight=False)
    table = Table(title=f"decimate --plan: {src} → {out}")
    for col in ("category", "models", "done earlier", "unreadable by discovery", "to process"):
        table.add_column(col, justify="left" if col == "category" else "right")
    for name, c in report["categories"].items():
        table.add_row(name or "(root)", str(c["models"]), str(c["reuse"]), str(c["problem"]), str(c["to_process"]))
    console.print(table)
    if report["known_rejections"]:
        console.print("rejections already known: " + ", ".join(f"{k} {v}" for k, v in report["known_rejections"].items()))
    if report["removed_ids"]:
        console.print(f"would remove {len(report['removed_ids'])} models no longer in the source: "
                      + ", ".join(report["removed_ids"][:5]) + (" ..." if len(report["removed_ids"]) > 5 else ""))
    est = report["estimate"]
    if est:
        for m in report["sample"]:
            console.print(f"  sampled {m['id']} ({m['category'] or 'root'}): {m['seconds']:.2f} s, "
                          + ("kept" if m["kept"] else f"rejected {m['reason']}"), highlight=False)
        console.print(
            f"estimate: {est['models']:,} models × {est['seconds_per_model_mean']:.2f} s "
            f"(sampled {est['sampled']}: {est['seconds_per_model_min']:.2f}–{est['seconds_per_model_max']:.2f} s) "
            f"/ {report['workers']} workers ≈ [bold]{duration(est['wall_seconds'])}[/] "
            f"({est['cpu_seconds'] / 3600:.2f} CPU hours)", soft_wrap=True, highlight=False,
        )
    elif report["plan"]["to_process"]:
        console.print("no estimate (--plan-sample 0)")


@app.command()
def tokenize(
    src: Annotated[Path, typer.Argument(exists=True, file_okay=False, metavar="SRC", help="A dataset written by decimate.")] = Path("data/decimated"),
    out: Annotated[Path, typer.Option(help="Tokenized dataset directory to write (or resume).")] = Path("data/tokenized"),
    levels: Annotated[int, typer.Option(min=2, max=65536, help="Discretization levels per axis (128 = 7 bits).")] = 128,
    max_faces: Annotated[int, typer.Option(min=1, help="Reject meshes with more faces after discretization.")] = MAX_FACES,
    test_fraction: Annotated[float, typer.Option(min=0.0, max=1.0, help="Test share of the fine-tuning categories (paper: 0.1).")] = 0.1,
    split_seed: Annotated[int, typer.Option(help="Seed of the id hash that assigns splits.")] = 0,
    finetune_category: Annotated[
        Optional[list[str]], typer.Option(metavar="NAME", help="Categories split train/test (synset or name, repeatable; default chair, table, bench, lamp).")
    ] = None,
    compression: Annotated[Literal["none", "lz4", "zstd"], typer.Option(help="Shard storage: none (memory-mapped by the reader, fastest), lz4 (about 1/3 the disk) or zstd.")] = "none",
    drop_faces: Annotated[str, typer.Option(help="Leave out faces that 7-bit discretization spoils: 'zero-area' (three distinct vertices on one grid line), 'flipped' (the discretized normal points against the original's), both comma-separated, or 'none' (default: keep them; datasets.md, 'Faces that discretization spoils').")] = "none",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Delete an existing tokenized dataset in --out first.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON summary on stdout.")] = False,
    progress: Annotated[bool, typer.Option(help="Show progress on stderr: a live bar on a terminal, else a log line every --log-every seconds.")] = True,
    log_every: Annotated[float, typer.Option(min=0, help="Without a terminal: seconds between progress lines.")] = 30.0,
) -> None:
    """Order and discretize every kept mesh into a training dataset.

    z-y-x vertex order, PolyGen face order, 7 bits, face adjacency and the paper's 9:1 split,
    into sharded zarr. Reports how many faces the discretization collapses to zero area or
    flips."""
    from .formats.spec import FormatError
    from .tokenize.stage import FINETUNE_SYNSETS, TokenizeConfig, TokenizeError, tokenize_dataset
    from .console.progress import make_progress

    drop = () if drop_faces.strip().lower() in ("", "none") else tuple(
        w.strip().lower().replace("-", "_") for w in drop_faces.split(",") if w.strip()
    )
    hook = make_progress(err, progress, log_every, "tokenize")
    try:
        config = TokenizeConfig(levels, max_faces, test_fraction, split_seed, tuple(finetune_category or FINETUNE_SYNSETS), compression, drop)
        with user_errors(out), sigterm_stops():
            if hook:
                with hook:
                    summary = tokenize_dataset(src, out, config, overwrite=overwrite, progress=hook)
            else:
                summary = tokenize_dataset(src, out, config, overwrite=overwrite)
    except (TokenizeError, FormatError, ValueError) as e:
        _fail(str(e))
    except KeyboardInterrupt as e:
        _stopped(e, "shards")
    report = summary.to_dict()
    if as_json:
        sys.stdout.write(json.dumps(report) + "\n")
    if report["models"] == 0:
        reasons = Counter(r.get("reason", "?") for r in report["rejections"])
        why = ", ".join(f"{n} {reason}" for reason, n in reasons.most_common()) or "the source holds none"
        _fail(f"no model kept: {report['rejected']} rejected ({why}); {out} holds an empty dataset", 1)
    if as_json:
        return
    table = Table(title=f"tokenize → {out}")
    table.add_column("")
    table.add_column("count", justify="right")
    for key in ("models", "meshes", "rejected", "dropped_variants", "resumed_shards"):
        table.add_row(key, str(report[key]))
    for split, n in report["splits"].items():
        table.add_row(f"  split: {split}", str(n))
    faces = report["faces"]
    if faces.get("faces_distinct"):
        for key, label in (("faces_zero_area", "zero-area"), ("faces_flipped", "flipped")):
            table.add_row(f"  faces {label}", f"{faces[key]} ({100 * faces[key] / faces['faces_distinct']:.2f} %)")
        if config.drop_faces:
            table.add_row("  faces dropped", str(faces["faces_dropped"]))
    Console().print(table)


def _open_or_fail(dataset: Path):
    from .formats.spec import FormatError, read_index

    try:
        return read_index(dataset)
    except FormatError as e:
        _fail(str(e))


@app.command()
def info(
    dataset: Annotated[Path, typer.Argument(exists=True, file_okay=False, metavar="DATASET", help="Any dataset this project writes.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Show a dataset's counts, splits, categories and provenance.

    Also the face-count quantiles, and for a run that was stopped, what is staged for the next one."""
    from .toolkit.info import info as dataset_info

    _open_or_fail(dataset)
    with user_errors():
        report = dataset_info(dataset)
    if as_json:
        sys.stdout.write(json.dumps(report) + "\n")
        return
    console = Console()
    table = Table(title=f"{report['format']} v{report['version']}: {dataset}")
    table.add_column("")
    table.add_column("value", justify="right")
    for key in ("complete", "shards", "models", "meshes", "rejected"):
        table.add_row(key, str(report[key]))
    if report.get("staged", {}).get("models"):
        table.add_row("staged (not in a shard yet)", str(report["staged"]["models"]))
    for reason, n in report["rejection_counts"].items():
        table.add_row(f"  rejected: {reason}", str(n))
    for split, n in report.get("splits", {}).items():
        table.add_row(f"  split: {split}", str(n))
    for category, n in report["categories"].items():
        table.add_row(f"  category: {category}", str(n))
    for q, v in report["selected_faces_quantiles"].items():
        table.add_row(f"  faces q{q}", f"{v:g}")
    console.print(table)
    staged = report.get("staged", {})
    if not report["complete"]:
        held = (f"{counted(staged['models'], 'model')} finished and staged ({staged['kept']} kept, "
                f"{staged['rejected']} rejected), not yet in a shard" if staged.get("models") else "nothing staged yet")
        console.print(f"incomplete: a run was stopped; {held}. Rerun the same command to finish it "
                      "(finished models are reused).", soft_wrap=True, highlight=False)
    prov = report["provenance"]
    console.print(f"source: {prov['source_root']}")
    console.print("versions: " + ", ".join(f"{k} {v}" for k, v in {**prov["versions"], **prov["worker_versions"]}.items()))
    console.print("config: " + json.dumps({k: v for k, v in report["config"].items() if k != "angles"}))


@app.command()
def stats(
    dataset: Annotated[Path, typer.Argument(exists=True, file_okay=False, metavar="DATASET", help="Any dataset this project writes.")],
    plot: Annotated[Optional[Path], typer.Option(help="PNG file to write the histograms to.")] = None,
    slowest: Annotated[int, typer.Option(min=0, help="How many of the slowest models to list.")] = 10,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """Show where the decimate time went and what the selection cost.

    Seconds by stage, the slowest models, what the selection rule cost near the face limit, the
    quantization face counts of a tokenized dataset; with --plot, histograms per category
    (faces, vertices, chosen angle, Hausdorff distance, faces before vs after decimation)."""
    from .toolkit.stats import plot_stats, run_report

    _open_or_fail(dataset)
    with user_errors():
        report = run_report(dataset, slowest)
        if plot:
            report["plot"] = str(plot_stats(dataset, plot))
    if as_json:
        sys.stdout.write(json.dumps(report) + "\n")
        return
    console = Console()
    if "quantization" in report:
        q = report["quantization"]
        if q.get("zero_area_share") is not None:
            console.print(
                f"quantization: of {q['faces_distinct']:,} faces with 3 distinct vertices, {q['faces_zero_area']:,} zero-area "
                f"({100 * q['zero_area_share']:.2f} %), {q['faces_flipped']:,} flipped normals "
                f"({100 * q['flipped_share']:.2f} %); dropped: {', '.join(q['drop_faces']) or 'none'}",
                highlight=False,
            )
    if isinstance(report.get("timings"), str):
        console.print(report["timings"])
    if "time_by_stage" in report:
        table = Table(title=f"decimate time by stage ({report['models_timed']:,} models, "
                            f"{report['seconds_total'] / 3600:.2f} CPU hours)")
        table.add_column("stage")
        table.add_column("seconds", justify="right")
        table.add_column("share", justify="right")
        for step, v in report["time_by_stage"].items():
            table.add_row(step, f"{v['seconds']:.1f}", f"{100 * v['share']:.1f} %")
        console.print(table)
        if report["slowest"]:
            table = Table(title="slowest models")
            table.add_column("model")
            table.add_column("seconds", justify="right")
            table.add_column("outcome")
            for m in report["slowest"]:
                table.add_row(m["id"], f"{m['seconds']:.2f}", m["outcome"])
            console.print(table)
        sel = report["selection"]
        console.print(
            f"selection ({sel['rule']}): {sel['kept']:,} kept; {sel['rejected_with_variant_within_delta_and_limit']:,} "
            "rejected too_many_faces although a variant within delta fits the face limit "
            f"(--select within-limit keeps them); {sel['kept_with_fewer_faces_variant_within_delta']:,} kept "
            "with a variant within delta of fewer faces than the selected one",
            highlight=False,
        )
    if plot:
        err.print(f"wrote {report['plot']}")


@app.command()
def verify(
    dataset: Annotated[Path, typer.Argument(exists=True, file_okay=False, metavar="DATASET", help="Any dataset this project writes.")],
    quick: Annotated[bool, typer.Option("--quick", help="Checksums and array-level checks only, no per-mesh checks.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Check every checksum and invariant of a dataset.

    Names any truncated or corrupted shard. Exit code 0 if the dataset passes, 1 if it does not.
    """
    from .toolkit.verify import verify as verify_dataset

    report = verify_dataset(dataset, deep=not quick)
    if as_json:
        sys.stdout.write(json.dumps(report.to_dict()) + "\n")
    else:
        for problem in report.problems:
            err.print(f"[red]FAIL[/] {problem}")
        status = "[green]PASS[/]" if report.ok else f"[red]FAIL[/] ({len(report.problems)} problems)"
        err.print(f"{status} {dataset}: {report.shards} shards, {report.models} models, {report.meshes} meshes")
    raise typer.Exit(0 if report.ok else 1)


@app.command()
def preview(
    dataset: Annotated[Path, typer.Argument(exists=True, file_okay=False, metavar="DATASET", help="A decimated or tokenized dataset.")],
    out: Annotated[Path, typer.Option(help="PNG file to write.")],
    ids: Annotated[Optional[list[str]], typer.Option("--ids", metavar="ID", help="Model ids to show (repeatable; default: the first --count).")] = None,
    count: Annotated[int, typer.Option(min=1, help="How many models when --ids is not given.")] = 6,
    cell_size: Annotated[int, typer.Option(min=64, help="Pixels per cell.")] = 256,
) -> None:
    """Render a grid of models: original, decimated and quantized.

    One row per model, visible edges drawn, rendered by Blender."""
    from .toolkit.preview import preview as render_preview

    _open_or_fail(dataset)
    try:
        with user_errors():
            path = render_preview(dataset, out, ids=ids, count=count, cell_size=cell_size)
    except ValueError as e:
        _fail(str(e))
    err.print(f"wrote {path}")


@app.command()
def export(
    dataset: Annotated[Path, typer.Argument(exists=True, file_okay=False, metavar="DATASET", help="A decimated or tokenized dataset.")],
    out: Annotated[Path, typer.Option(help="Directory for <synset>/<model_id>.<ext> and manifest.jsonl.")],
    variants: Annotated[Literal["selected", "all"], typer.Option(help="selected: one mesh per model; all: every stored variant.")] = "selected",
    format: Annotated[Literal["obj", "ply", "npz"], typer.Option("--format", help="obj or ply (canonical frame, dequantized), or npz (arrays as stored).")] = "obj",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an earlier export in --out (a non-empty --out is refused without it).")] = False,
) -> None:
    """Write the kept meshes as files, with a manifest.jsonl.

    OBJ or PLY (for MeshLab or Blender) or NPZ."""
    from .toolkit.export import export_dataset

    if out.exists() and not out.is_dir():
        _fail(f"--out {out} is a file; export writes a folder (<synset>/<model_id>.{format} and manifest.jsonl)")
    refused = replaceable_output(out, overwrite, "exported meshes")
    if refused:
        _fail(refused)
    from .formats.spec import FormatError

    _open_or_fail(dataset)
    try:
        with user_errors():
            summary = export_dataset(dataset, out, variants=variants, format=format)
    except FormatError as e:
        _fail(str(e))
    err.print(f"wrote {counted(summary.files, format.upper() + ' file')} for {counted(summary.models, 'model')}; manifest {summary.manifest}")


@app.command()
def bench(
    src: Annotated[
        Optional[Path],
        typer.Argument(exists=True, file_okay=False, metavar="SRC", help="Source tree (default: the sample tree plus pymeshlab's real meshes)."),
    ] = None,
    workers: Annotated[str, typer.Option(help="Worker counts for the end-to-end runs, e.g. '1,2'.")] = "1,2",
    limit: Annotated[int, typer.Option(min=0, help="Only the first N models (0: all).")] = 0,
    hausdorff_samples: Annotated[int, typer.Option(min=0, help="Edge+face samples per direction.")] = 4000,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """Time the decimate stage against Blender's bare dissolve sweep.

    Per model (one worker): bare sweep vs the whole stage, split into load, dissolve, variant
    cleaning, Hausdorff and the rest. End to end: decimate wall time per worker count.
    """
    from .decimate.config import DecimateConfig
    from .toolkit.bench import run_benchmark

    counts = tuple(int(w) for w in workers.split(",") if w.strip())
    report = run_benchmark(src, counts, DecimateConfig(hausdorff_samples=hausdorff_samples), limit).to_dict()
    if as_json:
        sys.stdout.write(json.dumps(report) + "\n")
        return
    table = Table(title="per model, one worker (seconds)")
    for col in ("model", "faces", "kept", "bare sweep", "stage", "stage/sweep"):
        table.add_column(col, justify="right" if col != "model" else "left")
    for m in report["per_model"]:
        table.add_row(m["id"], str(m["faces"]), "yes" if m["kept"] else "no", f"{m['sweep_s']:.3f}",
                      f"{m['stage_s']:.3f}", f"{m['stage_s'] / m['sweep_s']:.2f}" if m["sweep_s"] else "-")
    console = Console()
    console.print(table)
    console.print(f"bare sweep total {report['bare_sweep_s']:.2f} s; stage total {report['stage_s']:.2f} s; "
                  f"stage/sweep = [bold]{report['stage_over_sweep']}[/]")
    console.print("stage split (s): " + ", ".join(f"{k} {v:.2f}" for k, v in report["stage_steps_s"].items()))
    for n, secs in report["end_to_end_s"].items():
        console.print(f"end to end, {n} worker(s): {secs:.2f} s (speed-up {report['speedup'].get(n)})")
    console.print(f"end to end with 1 worker / bare sweep = [bold]{report['end_to_end_1_worker_over_sweep']}[/]")


@app.command()
def browse(
    source: Annotated[Path, typer.Argument(exists=True, file_okay=False, metavar="SOURCE", help="A decimated or tokenized dataset, or a folder of mesh files (e.g. meshgpt-model sample output).")],
    port: Annotated[int, typer.Option(min=0, max=65535, help="Port to listen on (0: any free port).")] = 8765,
    host: Annotated[str, typer.Option(help="Address to bind; the default serves this machine only.")] = "127.0.0.1",
    up_axis: Annotated[Literal["x", "y", "z"], typer.Option(help="For a folder of meshes: the files' vertical axis.")] = "z",
) -> None:
    """Browse a dataset in a local web app, in 3D.

    The models with filters and paging; a model page shows the original, decimated and
    quantized meshes side by side in interactive 3D (three.js, bundled: works offline), with
    their figures and rejections. Meshes are read straight from the shards."""
    from .formats.spec import FormatError
    from .toolkit.browse import create_app, open_source, serve

    try:
        opened = open_source(source, up_axis=up_axis)
    except (FormatError, OSError, ValueError) as e:
        _fail(str(e))
    if host not in ("127.0.0.1", "localhost", "::1"):
        err.print(f"[yellow]warning:[/] serving on {host}: other machines can reach this viewer")
    try:
        serve(create_app(opened), host=host, port=port, announce=lambda url: err.print(f"browse {len(opened.catalog)} models at {url} (Ctrl-C to stop)"))
    except OSError as e:  # port taken, address not on this machine
        _fail(f"cannot listen on {host}:{port}: {e.strerror or e}")


if __name__ == "__main__":  # pragma: no cover
    app()
