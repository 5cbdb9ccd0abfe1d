"""Writing shards and staged per-model results; the writer half of :mod:`meshgpt_data.format`.

Durability rules: a shard is assembled in a temporary directory and renamed into place, so a
reader sees a whole shard or none; each shard has exactly one writer (the run's main process);
per-model results of a run in progress are staged as single files written by rename, so a run
killed at any instant loses at most the models that were in flight.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import zarr

from .format import FORMAT_NAME, FORMAT_VERSION, SHARD_ARRAYS, array_checksum, atomic_open
from .results import ModelResult, Variant


def shard_arrays(results: list[ModelResult]) -> dict[str, np.ndarray]:
    """The CSR arrays of one shard from its kept models, in the given order."""
    kept = [r for r in results if r.kept]
    variants = [v for r in kept for v in r.variants]
    n_vertices = [len(v.vertices) for v in variants]
    n_faces = [len(v.faces) for v in variants]

    def offsets(counts) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64)

    arrays = {
        "model_source_faces": np.array([r.source_faces for r in kept], dtype=np.int32),
        "model_source_vertices": np.array([r.source_vertices for r in kept], dtype=np.int32),
        "model_variant_offsets": offsets([len(r.variants) for r in kept]),
        "variant_angle": np.array([v.angle for v in variants], dtype=np.float32),
        "variant_hausdorff": np.array([v.hausdorff for v in variants], dtype=np.float64),
        "variant_vertex_offsets": offsets(n_vertices),
        "variant_face_offsets": offsets(n_faces),
        "vertices": (
            np.concatenate([v.vertices for v in variants]).astype(np.float32)
            if variants
            else np.zeros((0, 3), np.float32)
        ),
        "faces": (
            np.concatenate([v.faces for v in variants]).astype(np.int32)
            if variants
            else np.zeros((0, 3), np.int32)
        ),
    }
    assert set(arrays) == {s.name for s in SHARD_ARRAYS}  # the spec is the source of truth
    return arrays


def write_shard(directory: Path, name: str, results: list[ModelResult]) -> dict:
    """Write one shard atomically as ``directory/<name>.zarr``; return its index entry."""
    directory = Path(directory)
    final = directory / f"{name}.zarr"
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".tmp", dir=directory))
    try:
        arrays = shard_arrays(results)
        kept = [r for r in results if r.kept]
        rejected = [r for r in results if not r.kept]
        group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        for spec in SHARD_ARRAYS:
            data = arrays[spec.name]
            chunks = (max(len(data), 1),) + data.shape[1:]
            group.create_array(spec.name, data=data, chunks=chunks)
        group.attrs.update(
            {
                "format": FORMAT_NAME,
                "version": FORMAT_VERSION,
                "shard": name,
                "model_ids": [r.id for r in kept],
                "model_categories": [r.category for r in kept],
                "model_sources": [r.source for r in kept],
                "rejections": [r.rejection() for r in rejected],
                "checksums": {k: array_checksum(v) for k, v in arrays.items()},
            }
        )
        _fsync_tree(tmp)
        if final.exists():  # a leftover of an interrupted earlier write of the same shard
            shutil.rmtree(final)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {
        "name": name,
        "path": f"{directory.name}/{final.name}",
        "models": len(results),
        "kept": len(kept),
        "rejected": len(rejected),
        "variants": int(len(arrays["variant_angle"])),
        "faces": int(len(arrays["faces"])),
        "first_id": results[0].id if results else "",
        "last_id": results[-1].id if results else "",
    }


def _fsync_tree(root: Path) -> None:
    for dirpath, _, filenames in os.walk(root):
        for fn in filenames:
            with open(os.path.join(dirpath, fn), "rb") as f:
                os.fsync(f.fileno())


# -- staging: one file per finished model, while its shard is incomplete ----------------------


def stage_result(path: Path, result: ModelResult) -> None:
    """Write a model's result to ``path`` (``.npz``) by rename: it is there whole or not at all."""
    meta = {
        "id": result.id,
        "category": result.category,
        "source": result.source,
        "reason": result.reason,
        "detail": result.detail,
        "source_faces": result.source_faces,
        "source_vertices": result.source_vertices,
        "variants": [[v.angle, v.hausdorff] for v in result.variants],
    }
    arrays = {"meta": np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)}
    for i, v in enumerate(result.variants):
        arrays[f"v{i}"] = v.vertices
        arrays[f"f{i}"] = v.faces
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)


def load_staged(path: Path) -> ModelResult:
    """Read a staged result (raises on a damaged file; the caller then re-processes the model)."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(z["meta"].tobytes().decode("utf-8"))
        variants = [
            Variant(float(a), float(d), z[f"v{i}"], z[f"f{i}"])
            for i, (a, d) in enumerate(meta.pop("variants"))
        ]
    return ModelResult(**meta, variants=variants)
