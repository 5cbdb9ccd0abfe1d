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
#: Code sequences written by ``meshgpt-model encode`` (see meshgpt_model.autoencoder_run).
CODES_FORMAT_NAME = "meshgpt-codes"
CODES_FORMAT_VERSION = 1
#: Every format this code reads, with the one version it reads.
FORMATS: dict[str, int] = {
    FORMAT_NAME: FORMAT_VERSION,
    TOKENIZED_FORMAT_NAME: TOKENIZED_FORMAT_VERSION,
    CODES_FORMAT_NAME: CODES_FORMAT_VERSION,
}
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


#: Splits of a tokenized dataset, by code (the value of ``model_split``). The paper: 9:1
#: train/test for the fine-tuning categories, every other category used for pretraining only.
SPLITS: tuple[str, ...] = ("train", "test", "pretrain")
#: Kinds of tokenized meshes, by code (the value of ``mesh_variant``).
VARIANT_KINDS: tuple[str, ...] = ("selected", "augmentation")

#: Arrays of one tokenized shard. M: models, N: meshes (variants), V/F/E: total quantized
#: vertices / faces / adjacency pairs, Vf/Ff: total float vertices / faces.
TOKENIZED_ARRAYS: tuple[ArraySpec, ...] = (
    ArraySpec("model_split", "uint8", "(M,)", "split code: 0 train, 1 test, 2 pretrain"),
    ArraySpec("model_source_faces", "int32", "(M,)", "faces of the source file, from decimate"),
    ArraySpec(
        "model_mesh_offsets",
        "int64",
        "(M+1,)",
        "model m owns meshes [o[m], o[m+1]); the first of them is its selected variant",
    ),
    ArraySpec("mesh_variant", "uint8", "(N,)", "variant kind: 0 selected, 1 augmentation"),
    ArraySpec("mesh_angle", "float32", "(N,)", "dissolve angle of the variant (degrees), from decimate"),
    ArraySpec("mesh_hausdorff", "float64", "(N,)", "Hausdorff distance of the variant, from decimate"),
    ArraySpec("mesh_vertex_offsets", "int64", "(N+1,)", "mesh n owns vertices [o[n], o[n+1])"),
    ArraySpec("mesh_face_offsets", "int64", "(N+1,)", "mesh n owns faces [o[n], o[n+1])"),
    ArraySpec(
        "mesh_adjacency_offsets", "int64", "(N+1,)", "mesh n owns adjacency pairs [o[n], o[n+1])"
    ),
    ArraySpec(
        "mesh_float_vertex_offsets", "int64", "(N+1,)", "mesh n owns float vertices [o[n], o[n+1])"
    ),
    ArraySpec(
        "mesh_float_face_offsets", "int64", "(N+1,)", "mesh n owns float faces [o[n], o[n+1])"
    ),
    ArraySpec(
        "vertices",
        "uint8",
        "(V, 3)",
        "discretized coordinates (x, y, z) in 0..levels-1, sorted by z, then y, then x; "
        "uint16 when levels > 256",
    ),
    ArraySpec(
        "faces",
        "int32",
        "(F, 3)",
        "indices into the mesh's vertices; each face starts at its smallest index (rotation, "
        "winding kept); faces sorted by their sorted index triple",
    ),
    ArraySpec(
        "adjacency",
        "int32",
        "(E, 2)",
        "pairs (i, j), i < j, of the mesh's faces that share an edge, sorted",
    ),
    ArraySpec(
        "float_vertices",
        "float32",
        "(Vf, 3)",
        "the decimated variant before discretization (canonical frame), for online augmentation",
    ),
    ArraySpec("float_faces", "int32", "(Ff, 3)", "faces of the float mesh, indices into float_vertices"),
)

TOKENIZED_ATTRIBUTES: dict[str, str] = {
    "format": f'always "{TOKENIZED_FORMAT_NAME}"',
    "version": "format version (integer)",
    "shard": "the shard's name; shard k holds the models of decimated shard k",
    "levels": "discretization levels per axis (128 = 7 bits)",
    "model_ids": "list of M model ids, in the order of the model arrays",
    "model_categories": "list of M category names",
    "rejections": "list of {id, category, reason, detail}: models whose selected variant fails "
    "after discretization (too_many_faces, empty)",
    "dropped_variants": "list of {id, angle, reason}: augmentation variants left out for the same "
    "reasons",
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
        wanted = repr(expected) if expected else " or ".join(map(repr, FORMATS))
        raise FormatError(f"{where}: format is {name!r}, expected {wanted}")
    version = meta.get("version")
    if version != FORMATS[name]:
        raise FormatError(
            f"{where}: format version {version!r} is not supported by this meshgpt "
            f"(reads {name} version {FORMATS[name]}); use the meshgpt release that wrote it, "
            "or re-run the stage"
        )
