"""Writing shards and staged per-model results; the writer half of :mod:`meshgpt_data.formats.spec`.

Durability rules: a shard is assembled in a temporary directory and renamed into place, so a
reader sees a whole shard or none; each shard has exactly one writer (the run's main process);
per-model results of a run in progress are staged as single files written by rename, so a run
killed at any instant loses at most the models that were in flight.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import zarr

from .results import ModelResult, Variant
from .spec import (
    FORMAT_NAME,
    FORMAT_VERSION,
    INDEX_FILE,
    LOGS_DIR,
    SHARD_ARRAYS,
    SHARDS_DIR,
    STAGING_DIR,
    FormatError,
    array_checksum,
    atomic_open,
    atomic_write_text,
    check_model_names,
    current_umask,
    read_index,
)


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


def write_group(final: Path, arrays: dict[str, np.ndarray], attrs: dict, compressors="auto") -> None:
    """Write a zarr v3 group of one-chunk arrays at ``final``, atomically (temp dir + rename).

    ``attrs`` gets a ``checksums`` entry: the SHA-256 of every array's bytes. ``compressors`` is
    zarr's (``"auto"``: its default, zstd).
    """
    final = Path(final)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.stem}.", suffix=".tmp", dir=final.parent))
    try:
        os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp's 0700 would hide it from other users
        if "model_ids" in attrs:
            check_model_names(attrs["model_ids"], attrs.get("model_categories", []), str(final))
        group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        for name, data in arrays.items():
            chunks = (max(len(data), 1),) + data.shape[1:]
            group.create_array(name, data=data, chunks=chunks, compressors=compressors)
        group.attrs.update({**attrs, "checksums": {k: array_checksum(v) for k, v in arrays.items()}})
        _fsync_tree(tmp)
        if final.exists():  # a leftover of an interrupted earlier write of the same shard
            shutil.rmtree(final)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_shard(directory: Path, name: str, results: list[ModelResult]) -> dict:
    """Write one decimated shard atomically as ``directory/<name>.zarr``; return its index entry."""
    directory = Path(directory)
    final = directory / f"{name}.zarr"
    arrays = shard_arrays(results)
    kept = [r for r in results if r.kept]
    rejected = [r for r in results if not r.kept]
    write_group(
        final,
        {spec.name: arrays[spec.name] for spec in SHARD_ARRAYS},
        {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "shard": name,
            "model_ids": [r.id for r in kept],
            "model_categories": [r.category for r in kept],
            "model_sources": [r.source for r in kept],
            "rejections": [r.rejection() for r in rejected],
            "sources": [r.source_record() for r in results],
            "run_records": [r.run_record() for r in results],
        },
    )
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


_STAGED_FIELDS = (
    "id", "category", "source", "reason", "detail", "source_faces", "source_vertices", "timings",
    "source_size", "source_mtime_ns", "source_sha256", "within_delta", "run", "timeout",
    "worker_memory",
)


def stage_result(path: Path, result: ModelResult) -> None:
    """Write a model's result to ``path`` (``.npz``) by rename: it is there whole or not at all."""
    meta = {name: getattr(result, name) for name in _STAGED_FIELDS}
    meta["variants"] = [[v.angle, v.hausdorff] for v in result.variants]
    arrays = {"meta": np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)}
    for i, v in enumerate(result.variants):
        arrays[f"v{i}"] = v.vertices
        arrays[f"f{i}"] = v.faces
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)


def load_staged(path: Path, arrays: bool = True) -> ModelResult:
    """Read a staged result (raises on a damaged file; the caller then re-processes the model).
    ``arrays=False`` reads the metadata only (the variants come back without meshes)."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(z["meta"].tobytes().decode("utf-8"))
        pairs = meta.pop("variants")
        variants = [
            Variant(float(a), float(d), z[f"v{i}"] if arrays else None, z[f"f{i}"] if arrays else None)
            for i, (a, d) in enumerate(pairs)
        ]
    return ModelResult(**meta, variants=variants)


# -- the output directory of a stage ----------------------------------------------------------


class OutputError(RuntimeError):
    """A run that cannot start on its output directory (foreign files, another writer, a
    resumed run with a different config or different inputs)."""


class DatasetDir:
    """An output dataset directory, held by one writing process (``.lock``) until ``close``.

    A new directory gets ``fresh_index``; an existing dataset of the same format and version is
    resumed if its ``config`` (the keys not in ``free_keys``) and, with ``same_plan``, its
    ``plan_digest`` equal the fresh ones, else refused (``overwrite`` deletes it first).
    ``index.json`` is rewritten atomically whenever a shard is added.
    """

    SUBDIRS = (SHARDS_DIR, STAGING_DIR, LOGS_DIR)

    @staticmethod
    def check(out: Path, fresh_index: dict) -> bool:
        """Raise :class:`OutputError` if ``out`` cannot hold a dataset of ``fresh_index``'s format
        (not a directory, foreign files, another format, a damaged index); True if it holds one.
        Creates nothing."""
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise OutputError(f"--out {out} exists and is not a directory")
        is_dataset = (out / INDEX_FILE).is_file()
        if is_dataset:
            try:
                existing = read_index(out)
            except FormatError as e:
                raise OutputError(f"--out {out}: {e}; choose another directory") from None
            if existing.get("format") != fresh_index["format"]:
                raise OutputError(
                    f"--out {out} holds a {existing.get('format')} dataset, not "
                    f"{fresh_index['format']}; choose another directory"
                )
        # (a .lock alone is what a run killed before writing its index leaves behind)
        if out.exists() and any(p.name != ".lock" for p in out.iterdir()) and not is_dataset:
            raise OutputError(
                f"--out {out} exists, is not empty and is not a meshgpt dataset; "
                "choose another directory"
            )
        return is_dataset

    @staticmethod
    def check_resumable(out: Path, index: dict, fresh: dict, same_plan: bool = True,
                        free_keys: tuple[str, ...] = ()) -> None:
        """Raise :class:`OutputError` unless ``index`` (the dataset in ``out``) may be resumed
        with ``fresh``: same version, same config (but ``free_keys``), and with ``same_plan``
        the same plan digest."""
        if index.get("version") != fresh["version"]:
            raise OutputError(
                f"--out {out} holds a {fresh['format']} dataset of format version "
                f"{index.get('version')}, written by an earlier meshgpt; it cannot be resumed (it "
                f"records no source fingerprints), though info, export and tokenize still read "
                "it; pass --overwrite to rebuild it, or choose another --out"
            )
        old = {k: v for k, v in index.get("config", {}).items() if k not in free_keys}
        new = {k: v for k, v in fresh["config"].items() if k not in free_keys}
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise OutputError(
                f"{out} was written with a different config ({', '.join(diff)} differ); "
                "rerun with the original options to resume, or pass --overwrite"
            )
        if same_plan and index.get("plan_digest") != fresh["plan_digest"]:
            raise OutputError(
                f"the inputs differ from those of the run that wrote {out}; "
                "use another --out, or pass --overwrite"
            )

    def __init__(
        self,
        out: Path,
        fresh_index: dict,
        overwrite: bool = False,
        same_plan: bool = True,
        free_keys: tuple[str, ...] = (),
    ):
        self.same_plan, self.free_keys = same_plan, free_keys
        self.out = out = Path(out)
        is_dataset = self.check(out, fresh_index)
        out.mkdir(parents=True, exist_ok=True)
        self._lock = open(out / ".lock", "w")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise OutputError(f"another run is writing {out}") from None
        try:
            self.index = self._resume_or_create(fresh_index, is_dataset, overwrite)
        except BaseException:
            self.close()
            raise
        for name in self.SUBDIRS:
            (out / name).mkdir(exist_ok=True)
        for stale in (out / SHARDS_DIR).glob(".shard-*.tmp"):
            shutil.rmtree(stale, ignore_errors=True)
        for stale in (out / STAGING_DIR).glob(".*.tmp"):  # a staged file torn by kill -9
            stale.unlink(missing_ok=True)
        self.save()

    def _resume_or_create(self, fresh: dict, is_dataset: bool, overwrite: bool) -> dict:
        out = self.out
        if is_dataset and overwrite:
            existing = read_index(out)  # refuse to delete what is not ours
            if existing.get("format") != fresh["format"]:
                raise OutputError(f"--overwrite: {out} holds a {existing.get('format')} dataset")
            for name in self.SUBDIRS:
                shutil.rmtree(out / name, ignore_errors=True)
            (out / INDEX_FILE).unlink()
            is_dataset = False
        if not is_dataset:
            return {**fresh, "complete": False, "shards": []}
        index = read_index(out, fresh["format"])
        self.check_resumable(out, index, fresh, self.same_plan, self.free_keys)
        return index

    def save(self) -> None:
        self.index["shards"].sort(key=lambda s: s["name"])
        atomic_write_text(self.out / INDEX_FILE, json.dumps(self.index, indent=1) + "\n")

    def written(self) -> set[str]:
        """Names of the shards in the index whose directories exist."""
        return {
            s["name"] for s in self.index["shards"] if (self.out / s["path"]).is_dir()
        }

    def add_shard(self, entry: dict) -> None:
        self.index["shards"] = [s for s in self.index["shards"] if s["name"] != entry["name"]]
        self.index["shards"].append(entry)
        self.save()

    def drop_shards(self, names: set[str]) -> None:
        """Take shards out of the index (their directories stay until replaced or removed)."""
        self.index["shards"] = [s for s in self.index["shards"] if s["name"] not in names]
        self.index["complete"] = False
        self.save()

    def finish(self, planned_shards: int, total_keys: tuple[str, ...]) -> None:
        shards = self.index["shards"]
        self.index["complete"] = len(shards) == planned_shards
        self.index["totals"] = {key: sum(s[key] for s in shards) for key in total_keys}
        self.save()
        if self.index["complete"]:
            shutil.rmtree(self.out / STAGING_DIR, ignore_errors=True)

    def close(self) -> None:
        if not self._lock.closed:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()
