"""What a training run directory holds, read without torch (JSON only), so that the command line
answers a wrong kind of run or a run about to be overwritten at once, before the heavy imports.

A run directory (``--out`` of ``train``) holds ``checkpoint/`` (``config.json`` names the kind:
:data:`KINDS`), ``metrics.csv``, ``train_config.json``, ``tensorboard/`` and, for the
autoencoder, ``data.json``; ``plot`` adds ``curves.png``. :func:`prepare_out` is the rule for
``train``: a directory that holds a run is continued with ``--resume`` or replaced with
``--overwrite``, never silently trained over (its ``metrics.csv`` would mix two runs).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

#: ``config.json`` "format" of each checkpoint kind (:mod:`meshgpt_model.nn.autoencoder`,
#: :mod:`meshgpt_model.train.gpt_run` and :mod:`meshgpt_model.nn.gpt` write them).
KINDS = {
    "meshgpt-autoencoder": "autoencoder",
    "meshgpt-gpt-run": "gpt",
    "meshgpt-gpt": "bare-gpt",
}

#: What ``train`` (and ``plot``) write into a run directory; ``--overwrite`` removes these only.
RUN_FILES = ("checkpoint", "checkpoint.tmp", "checkpoint.old", "metrics.csv", "train_config.json",
             "data.json", "tensorboard", "curves.png")

#: How the messages name each kind.
NAMES = {"autoencoder": "an autoencoder run", "gpt": "a GPT run", "bare-gpt": "a bare GPT checkpoint (GPT.save, without its autoencoder)"}


class RunError(ValueError):
    """A run directory that does not fit the command (wrong kind, nothing to resume, a run in the way)."""


def checkpoint_config(run: str | Path) -> Path | None:
    """``run/checkpoint/config.json`` or ``run/config.json`` (``run`` is the checkpoint), if present."""
    run = Path(run)
    for candidate in (run / "checkpoint" / "config.json", run / "config.json"):
        if candidate.is_file():
            return candidate
    return None


def run_kind(run: str | Path) -> str | None:
    """``"autoencoder"``, ``"gpt"``, ``"bare-gpt"``, ``"unknown"`` (a config.json of another
    format) or None (no checkpoint)."""
    config = checkpoint_config(run)
    if config is None:
        return None
    try:
        meta = json.loads(config.read_text())
    except (OSError, ValueError):
        return "unknown"
    return KINDS.get(meta.get("format") if isinstance(meta, dict) else None, "unknown")


def _step(out: Path) -> int | None:
    try:
        return int(json.loads((out / "checkpoint" / "trainer.json").read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _train_hint(kind: str, run: Path) -> str:
    if kind == "gpt":
        return "train one with `meshgpt-model train gpt --data DATA --autoencoder AE_RUN --out runs/gpt`"
    return "train one with `meshgpt-model train autoencoder --data DATA --out runs/ae`"


def require_run(run: str | Path, kind: str, command: str) -> None:
    """RunError unless ``run`` holds a checkpoint of ``kind`` ("autoencoder" or "gpt"), with a
    message that says what it is and what ``command`` needs."""
    run = Path(run)
    found = run_kind(run)
    want = NAMES[kind]
    if found == kind:
        return
    if found is None:
        raise RunError(f"{run} holds no trained model (no checkpoint/config.json); {command} needs {want} "
                       f"({_train_hint(kind, run)})")
    what = NAMES.get(found, "a checkpoint of another format")
    advice = _train_hint(kind, run)
    if kind == "gpt" and found == "autoencoder":
        advice = (f"train one on its codes with `meshgpt-model train gpt --data DATA --autoencoder {run} "
                  f"--out runs/gpt`, then run `{command} runs/gpt`")
    raise RunError(f"{run} is {what}; {command} needs {want} ({advice})")


def holds_run(out: str | Path) -> list[str]:
    """The names of :data:`RUN_FILES` present in ``out``."""
    out = Path(out)
    return [name for name in RUN_FILES if (out / name).exists()]


def prepare_out(out: str | Path, kind: str, resume: bool = False, overwrite: bool = False) -> None:
    """The rule for ``train`` into ``out``: RunError when ``out`` holds a run and neither
    ``resume`` nor ``overwrite`` is given, when ``resume`` finds nothing to resume or a run of
    another kind; with ``overwrite``, removes :data:`RUN_FILES` (nothing else in ``out``)."""
    out = Path(out)
    train = f"train {kind}"
    if resume and overwrite:
        raise RunError("give --resume (continue the run in --out) or --overwrite (replace it), not both")
    if out.exists() and not out.is_dir():
        raise RunError(f"--out {out} is a file, not a run directory")
    present = holds_run(out)
    found = run_kind(out)
    if overwrite:
        if int(os.environ.get("RANK", "0")) != 0:
            return  # under torchrun only rank 0 clears the run (before the process group's first barrier)
        for name in present:
            path = out / name
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        return
    if resume:
        if not (out / "checkpoint" / "trainer.json").is_file():
            if present:
                raise RunError(f"--resume: {out} has no checkpoint to resume from (its run stopped before saving one); "
                               "start again with --overwrite")
            raise RunError(f"--resume: {out} has no checkpoint to resume from")
        if found != kind:
            raise RunError(f"--resume: {out} is {NAMES.get(found, 'a checkpoint of another format')}; "
                           f"{train} --resume continues {NAMES[kind]}")
        return
    if present:
        step = _step(out)
        what = NAMES.get(found, "a training run") if found else "the log of a run that saved no checkpoint"
        at = f" at step {step}" if step is not None else ""
        if found == kind:
            advice = "pass --resume to continue it, --overwrite to replace it, or choose another --out"
        elif found is None:
            advice = "nothing to resume; pass --overwrite to replace it or choose another --out"
        else:
            advice = "choose another --out (or --overwrite to replace it)"
        raise RunError(f"{out} already holds {what}{at}; {advice}")
