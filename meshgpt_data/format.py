"""The on-disk format of a decimated dataset: one source of truth for writer, reader and docs.

A dataset is a directory::

    DATASET/
      index.json                 # format, version, provenance, shard list (written atomically)
      shards/shard-00000.zarr/   # zarr v3 groups, one per block of models (appear atomically)
      staging/                   # per-model results of a run in progress (gone when complete)
      logs/workers.log           # what Blender and the workers printed

Each shard is a zarr v3 group holding the arrays in :data:`SHARD_ARRAYS` in CSR layout (ragged
data concatenated, plus ``offsets``) and, in its attributes, the per-model strings, the rejected
models of its block and a SHA-256 checksum of every array. ``datasets.md`` documents the same
thing for humans; a test keeps the two in step.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_NAME = "meshgpt-decimated"
FORMAT_VERSION = 1
TOKENIZED_FORMAT_NAME = "meshgpt-tokenized"
TOKENIZED_FORMAT_VERSION = 1
#: Every format this code reads, with the one version it reads.
FORMATS: dict[str, int] = {FORMAT_NAME: FORMAT_VERSION, TOKENIZED_FORMAT_NAME: TOKENIZED_FORMAT_VERSION}
INDEX_FILE = "index.json"
SHARDS_DIR = "shards"
STAGING_DIR = "staging"
LOGS_DIR = "logs"

#: Reasons a model is rejected. Every rejection in a dataset carries one of these and a detail.
REJECTION_REASONS: dict[str, str] = {
    "missing": "the model's mesh file is not there (no models/ folder, no file, a directory)",
    "unreadable": "the file could not be parsed as a mesh (garbage, unsupported content)",
    "empty": "the file holds no vertices or no faces",
    "invalid_geometry": "NaN/Inf coordinates, face indices out of range, zero extent, "
    "or every face degenerate",
    "too_many_faces": "the selected decimation variant has more than max_faces faces",
    "crashed": "the worker died (e.g. Blender segfaulted) or raised an unexpected error",
    "timeout": "processing took longer than the per-model timeout",
}


@dataclass(frozen=True)
class ArraySpec:
    name: str
    dtype: str
    shape: str
    meaning: str


#: Arrays of one shard. M: kept models in the shard, N: variants, V/F: total vertices/faces.
SHARD_ARRAYS: tuple[ArraySpec, ...] = (
    ArraySpec("model_source_faces", "int32", "(M,)", "faces of the source file, as read"),
    ArraySpec("model_source_vertices", "int32", "(M,)", "vertices of the source file, as read"),
    ArraySpec(
        "model_variant_offsets",
        "int64",
        "(M+1,)",
        "model m owns variants [o[m], o[m+1]); the first of them is the selected variant",
    ),
    ArraySpec(
        "variant_angle",
        "float32",
        "(N,)",
        "smallest dissolve angle (degrees) giving this variant; 0 = the cleaned original",
    ),
    ArraySpec(
        "variant_hausdorff",
        "float64",
        "(N,)",
        "symmetric Hausdorff distance to the cleaned original, canonical units",
    ),
    ArraySpec(
        "variant_vertex_offsets",
        "int64",
        "(N+1,)",
        "variant n owns vertices [o[n], o[n+1])",
    ),
    ArraySpec(
        "variant_face_offsets", "int64", "(N+1,)", "variant n owns faces [o[n], o[n+1])"
    ),
    ArraySpec(
        "vertices",
        "float32",
        "(V, 3)",
        "vertex coordinates in the canonical frame (z up, bbox centred, longest side 1)",
    ),
    ArraySpec(
        "faces",
        "int32",
        "(F, 3)",
        "triangle corner indices into the variant's own vertices (0-based), counter-clockwise",
    ),
)

#: Keys of a shard group's attributes.
SHARD_ATTRIBUTES: dict[str, str] = {
    "format": f'always "{FORMAT_NAME}"',
    "version": "format version (integer)",
    "shard": "the shard's name, e.g. shard-00000",
    "model_ids": "list of M model ids, in the order of the model arrays",
    "model_categories": "list of M category names",
    "model_sources": "list of M source paths, relative to the source root",
    "rejections": "list of {id, category, reason, detail} for rejected models of this block",
    "checksums": "{array name: SHA-256 hex digest of the array's C-order bytes}",
}


class FormatError(RuntimeError):
    """The directory is not a dataset of a format/version this code can read."""


def shard_name(index: int) -> str:
    return f"shard-{index:05d}"


def array_checksum(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()


@contextmanager
def atomic_open(path: Path, mode: str = "w"):
    """Open ``path`` for writing so readers see either the old file or the whole new one.

    Writes go to a temporary file beside it (``.<name>.*.tmp``), fsynced and renamed on success,
    removed on failure.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def read_index(dataset: Path, expected: str | None = None) -> dict[str, Any]:
    """Read and check ``index.json`` (of format ``expected``, or any format this code reads);
    raises :class:`FormatError` with a clear message."""
    path = Path(dataset) / INDEX_FILE
    if not path.is_file():
        raise FormatError(f"{dataset} is not a meshgpt dataset: {INDEX_FILE} not found")
    try:
        index = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise FormatError(f"{path} is unreadable: {e}") from e
    check_version(index, str(path), expected)
    return index


def check_version(meta: dict[str, Any], where: str, expected: str | None = FORMAT_NAME) -> None:
    """Raise :class:`FormatError` unless ``meta`` names a format (``expected``, or any known one
    when None) at the version this code reads. Not an assert: ``python -O`` must not skip it."""
    name = meta.get("format")
    if (expected is not None and name != expected) or name not in FORMATS:
        wanted = expected or " or ".join(map(repr, FORMATS))
        raise FormatError(f"{where}: format is {name!r}, expected {wanted}")
    version = meta.get("version")
    if version != FORMATS[name]:
        raise FormatError(
            f"{where}: format version {version!r} is not supported by this meshgpt "
            f"(reads {name} version {FORMATS[name]}); use the meshgpt release that wrote it, "
            "or re-run the stage"
        )
