"""A model checkpoint directory: ``model.safetensors`` (weights and buffers; a tensor shared by
several modules stored once) and ``config.json`` ``{"format": ..., "version": ..., "config":
{...}}``, whose format and version a reader checks before it builds anything."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors.torch import save_model
from torch import nn

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


def checkpoint_meta(fmt: str, version: int, config: dict) -> dict:
    """The ``config.json`` contents."""
    return {"format": fmt, "version": version, "config": config}


def save_model_dir(model: nn.Module, directory: str | Path, meta: dict) -> Path:
    """Write ``model``'s weights and ``meta`` (:func:`checkpoint_meta`) into ``directory``
    (created if needed); returns it."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    save_model(model, str(directory / WEIGHTS_FILE), metadata={"format": meta["format"]})
    (directory / CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return directory


def read_model_config(directory: str | Path, fmt: str, version: int) -> dict:
    """The saved config of the checkpoint in ``directory``; ValueError when it is another format
    or version than this code reads."""
    directory = Path(directory)
    meta = json.loads((directory / CONFIG_FILE).read_text())
    if meta.get("format") != fmt:
        raise ValueError(f"{directory} is not a {fmt} checkpoint (format {meta.get('format')!r})")
    if meta.get("version") != version:
        raise ValueError(f"{directory} has checkpoint version {meta.get('version')!r}; this code reads version {version}")
    return meta["config"]
