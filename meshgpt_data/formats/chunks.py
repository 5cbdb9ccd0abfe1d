"""The chunk files of a shard, checked before anything reads them.

zarr v3 reads a missing chunk file as the array's fill value, without a word: a deleted
``faces/c/0`` turns every face into ``[0, 0, 0]``. It also leaves out, on writing, a chunk that
equals the fill value (an array of zeros, such as every model in the train split). So a missing
chunk is a fault unless the array's stored SHA-256 (the shard's ``checksums`` attribute) is
that of an all-fill array of its shape, and an uncompressed chunk file must hold exactly the
chunk's bytes. :func:`chunk_problems` checks both from metadata and file sizes alone (no array
is read): cheap enough for every read path. A chunk whose bytes were changed in place (zeroed,
bit rot) keeps its size; only the checksums find it (:func:`checksum_problems`, which the
tokenized reader runs once per shard before first use).
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np

from .spec import FormatError, array_checksum

#: What a message about a damaged shard tells the reader to do.
REMEDY = "run `meshgpt-data verify` on the dataset, then restore the shard or rebuild the dataset"


def _fill_checksum(shape: tuple[int, ...], dtype: np.dtype, fill) -> str:
    return array_checksum(np.full(shape, fill, dtype=dtype))


def array_chunk_problems(array_dir: Path, stored_checksum: str | None) -> list[str]:
    """Missing or wrongly sized chunk files of one zarr v3 array (see the module docstring);
    one line per fault, each saying ``missing chunk`` or ``chunk ... has N bytes``."""
    try:
        meta = json.loads((array_dir / "zarr.json").read_text(encoding="utf-8"))
        shape = tuple(int(x) for x in meta["shape"])
        chunk = tuple(int(x) for x in meta["chunk_grid"]["configuration"]["chunk_shape"])
        encoding = meta["chunk_key_encoding"]
        separator = encoding.get("configuration", {}).get("separator", "/")
        codecs = meta["codecs"]
        dtype = np.dtype(meta["data_type"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        return [f"array {array_dir.name}: unreadable metadata ({type(e).__name__}: {e})"]
    if 0 in shape:
        return []
    grid = [range(math.ceil(s / c)) for s, c in zip(shape, chunk)]
    plain = len(codecs) == 1 and codecs[0].get("name") == "bytes"
    chunk_bytes = int(np.prod(chunk)) * dtype.itemsize
    problems, missing = [], []
    for index in itertools.product(*grid):
        parts = [str(i) for i in index]
        key = separator.join(["c"] + parts) if encoding.get("name") == "default" else separator.join(parts)
        file = array_dir / key
        if not file.is_file():
            missing.append(key)
        elif plain and file.stat().st_size != chunk_bytes:
            problems.append(f"array {array_dir.name}: chunk {key} has {file.stat().st_size:,} bytes, "
                            f"not the {chunk_bytes:,} of its {chunk} {dtype} values (truncated or foreign)")
    if missing:
        # zarr leaves out chunks equal to the fill value: allowed only for an array that is all fill
        all_fill = stored_checksum is not None and stored_checksum == _fill_checksum(shape, dtype, meta.get("fill_value", 0))
        if not all_fill:
            problems += [f"array {array_dir.name}: missing chunk {key} (zarr would read it as "
                         f"{meta.get('fill_value', 0)!r} everywhere)" for key in missing]
    return problems


def chunk_problems(shard_path: Path, names, checksums: dict) -> list[str]:
    """:func:`array_chunk_problems` for the arrays ``names`` of one shard."""
    out = []
    for name in names:
        out += array_chunk_problems(Path(shard_path) / name, checksums.get(name))
    return out


def checksum_problems(arrays: dict[str, np.ndarray], checksums: dict) -> list[str]:
    """Arrays whose SHA-256 differs from the stored one, one line each."""
    return [f"array {name}: its bytes do not match the stored checksum (changed in place)"
            for name, data in arrays.items() if array_checksum(data) != checksums.get(name)]


def check_chunks(shard_path: Path, names, checksums: dict) -> None:
    """Raise :class:`FormatError` naming the shard, each faulty array and what to do, when a
    chunk file of the shard is missing or has the wrong size."""
    problems = chunk_problems(shard_path, names, checksums)
    if problems:
        raise FormatError(f"shard {shard_path} is damaged: " + "; ".join(problems) + f"; {REMEDY}")


def check_checksums(shard_path: Path, arrays: dict[str, np.ndarray], checksums: dict) -> None:
    """Raise :class:`FormatError` when an array of the shard differs from its stored checksum."""
    problems = checksum_problems(arrays, checksums)
    if problems:
        raise FormatError(f"shard {shard_path} is damaged: " + "; ".join(problems) + f"; {REMEDY}")
