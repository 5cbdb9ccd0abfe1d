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

from . import limits

FORMAT_NAME = "meshgpt-decimated"
#: Version 2 added per-model source fingerprints and run records (``sources``, ``run_records``)
#: and the index's ``runs``; version 1 datasets are still read, but not resumed.
FORMAT_VERSION = 2
TOKENIZED_FORMAT_NAME = "meshgpt-tokenized"
TOKENIZED_FORMAT_VERSION = 1
#: Code sequences written by ``meshgpt-model encode`` (see meshgpt_model.train.autoencoder_run).
CODES_FORMAT_NAME = "meshgpt-codes"
CODES_FORMAT_VERSION = 1
#: Every format this code reads, with the version it writes.
FORMATS: dict[str, int] = {
    FORMAT_NAME: FORMAT_VERSION,
    TOKENIZED_FORMAT_NAME: TOKENIZED_FORMAT_VERSION,
    CODES_FORMAT_NAME: CODES_FORMAT_VERSION,
}
#: The versions of each format this code reads (a decimated dataset of version 1 lacks only the
#: provenance attributes that version 2 added).
READABLE_VERSIONS: dict[str, tuple[int, ...]] = {
    FORMAT_NAME: (1, FORMAT_VERSION),
    TOKENIZED_FORMAT_NAME: (TOKENIZED_FORMAT_VERSION,),
    CODES_FORMAT_NAME: (CODES_FORMAT_VERSION,),
}
#: The paper's face limit (defined apart, for the command lines' start-up).
MAX_FACES = limits.MAX_FACES

INDEX_FILE = "index.json"
SHARDS_DIR = "shards"
STAGING_DIR = "staging"
LOGS_DIR = "logs"

#: Reasons a model is rejected. Every rejection in a dataset carries one of these and a detail.
REJECTION_REASONS: dict[str, str] = {
    "missing": "the model's mesh file is not there (no models/ folder, no file, a directory)",
    "unreadable": "the file could not be parsed as a mesh (garbage, binary data, unsupported "
    "content), or the file or its folder cannot be read (no permission); a folder that cannot "
    "be listed is one record, under the folder's path",
    "empty": "the file holds no vertices or no faces",
    "invalid_geometry": "NaN/Inf coordinates, face indices out of range, zero extent, "
    "or every face degenerate",
    "too_many_faces": "the selected decimation variant has more than max_faces faces",
    "crashed": "the worker died (e.g. Blender segfaulted) or raised an unexpected error",
    "worker_memory": "the worker ran out of memory under its worker_memory cap (MemoryError)",
    "timeout": "processing took longer than the per-model timeout",
    "too_large": "the source file has more faces than max_source_faces; not loaded into Blender",
    "not_regular": "the mesh path is not a regular file (a FIFO, socket, device, or a symlink to "
    "one); never opened",
    "bad_name": "the file or folder name cannot be a model id (not valid UTF-8, control "
    "characters, a backslash)",
    "ambiguous": "several mesh files map to the same model id (e.g. x.obj beside x.off)",
    "linked_folder": "a symlinked folder leading to a folder already walked (a loop, or a second "
    "path to the same files); not entered again",
}
#: Rejections that depend on the run's resource limits, not on the model alone: a rerun retries
#: them when the limit was raised (``timeout``; ``worker_memory`` for the other two), or when
#: ``--retry`` names them.
RETRYABLE_REASONS: tuple[str, ...] = ("timeout", "crashed", "worker_memory")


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
    "rejections": "list of {id, category, reason, detail} for rejected models of this block; "
    "a too_many_faces rejection of the paper's rule that had a variant within delta of at most "
    "max_faces faces adds within_delta: {angle, faces, hausdorff} of the best such variant",
    "sources": "list of {id, path, size, sha256} for every model of the block (kept and "
    "rejected, in id order): the source bytes that built it (size -1 and sha256 empty where no "
    "file was read)",
    "run_records": "list of {id, run, mtime_ns, timeout, worker_memory, seconds} for every model "
    "of the block: the run that processed it (a position in the index's runs), the source's "
    "modification time, the limits it ran under, and the seconds of each step; the only "
    "attribute that differs between runs",
    "checksums": "{array name: SHA-256 hex digest of the array's C-order bytes}",
}
#: What differs between two runs that write the same dataset (timings, mtimes, limits, the runs'
#: log); everything else is determined by the source tree and the config.
VOLATILE_SHARD_ATTRIBUTES: tuple[str, ...] = ("run_records",)
VOLATILE_INDEX_KEYS: tuple[str, ...] = ("runs",)


def staged_name(model_id: str) -> str:
    """The staging file of a model, named by its id (its shard and position can change)."""
    return hashlib.sha256(model_id.encode("utf-8", "backslashreplace")).hexdigest()[:32] + ".npz"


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


def id_problem(model_id: object) -> str:
    """Why ``model_id`` is not a valid model id (``""`` if it is).

    A model id is a relative POSIX path of one or more ``/``-separated parts (ShapeNet:
    ``<synset>/<model>``; a plain folder: the file's relative path without suffix); no part is
    empty, ``.`` or ``..``, and no character is a backslash or a control character (NUL
    included). So ``<out>/<id>.<ext>`` always stays inside ``<out>``.
    """
    if not isinstance(model_id, str) or not model_id:
        return "not a non-empty string"
    bad = [c for c in model_id if ord(c) < 0x20 or c in "\\\x7f"]
    if bad:
        return f"holds the character {bad[0]!r}"
    if any(part in ("", ".", "..") for part in model_id.split("/")):
        return "has an empty, '.' or '..' path part (or a leading or trailing '/')"
    return ""


def category_problem(category: object) -> str:
    """Why ``category`` is not a valid category name (``""`` if it is): a string (``""`` allowed,
    the plain-folder case of files at the root) without ``/``, backslash or control characters,
    and not ``.`` or ``..``."""
    if not isinstance(category, str):
        return "not a string"
    if category in (".", ".."):
        return f"is {category!r}"
    bad = [c for c in category if ord(c) < 0x20 or c in "/\\\x7f"]
    return f"holds the character {bad[0]!r}" if bad else ""


def check_model_names(ids: list, categories: list, where: str) -> None:
    """Raise :class:`FormatError` naming the first invalid model id or category of a shard."""
    if len(ids) != len(categories):
        raise FormatError(f"{where}: {len(ids)} model ids but {len(categories)} categories")
    for model_id, category in zip(ids, categories):
        problem = id_problem(model_id)
        if problem:
            raise FormatError(f"{where}: model id {model_id!r} is invalid ({problem})")
        problem = category_problem(category)
        if problem:
            raise FormatError(f"{where}: category {category!r} of {model_id!r} is invalid ({problem})")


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
        os.fchmod(fd, 0o666 & ~current_umask())  # mkstemp's 0600 would hide it from other users
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def current_umask() -> int:
    """The process's umask, read without changing it (Linux); else set and restored at once."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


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
    when None) at a version this code reads. Not an assert: ``python -O`` must not skip it."""
    name = meta.get("format")
    if (expected is not None and name != expected) or name not in FORMATS:
        wanted = repr(expected) if expected else " or ".join(map(repr, FORMATS))
        raise FormatError(f"{where}: format is {name!r}, expected {wanted}")
    version = meta.get("version")
    if version not in READABLE_VERSIONS[name]:
        versions = " and ".join(map(str, READABLE_VERSIONS[name]))
        raise FormatError(
            f"{where}: format version {version!r} is not supported by this meshgpt "
            f"(reads {name} version {versions}); use the meshgpt release that wrote it, "
            "or re-run the stage"
        )
