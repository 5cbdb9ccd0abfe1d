"""The decimate stage over a whole source tree: discovery, shard plan, workers, resume.

Determinism: models are sorted by id and cut into shards of ``config.shard_size``; a shard holds
its models in that order, whoever processed them and in whatever order they finished, so equal
inputs and configs give equal datasets for any worker count.

Resume: every finished model is staged as one file; a shard is written (atomically, by this
process alone) once all its models are staged, then its staged files go. Rerunning the same
command after Ctrl-C, ``kill -9`` or a lost machine skips written shards and staged models.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Protocol

from ..formats import spec as fmt
from ..formats.results import ModelResult
from ..formats.writer import DatasetDir, OutputError, load_staged, stage_result, write_shard
from ..mesh.reading import MESH_SUFFIXES
from .config import DecimateConfig
from .discovery import ModelEntry, discover
from .errors import DecimateError
from .worker import WorkerFn, make_pool, memory_text, outcome, probe, process_entry, windowed


class ProgressHook(Protocol):
    def start(self, total: int, done: int, kept: int, rejected: int) -> None: ...
    def advance(self, result: ModelResult) -> None: ...


@dataclass
class DecimateSummary:
    out: str
    discovered: int
    kept: int
    rejected: int
    #: models whose results an earlier, interrupted run had already finished
    resumed: int
    processed: int
    seconds: float
    rejections: list[dict[str, str]] = field(default_factory=list)

    def to_dict(self) -> dict:
        reasons: dict[str, int] = {}
        for r in self.rejections:
            reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
        return {
            "out": self.out,
            "discovered": self.discovered,
            "kept": self.kept,
            "rejected": self.rejected,
            "resumed": self.resumed,
            "processed": self.processed,
            "seconds": round(self.seconds, 3),
            "rejection_counts": dict(sorted(reasons.items())),
            "rejections": self.rejections,
        }


def _versions() -> dict[str, str]:
    def v(name: str) -> str:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return "not installed"

    return {name: v(name) for name in ("meshgpt", "bpy", "pymeshlab", "trimesh", "numpy", "zarr")}


def plan_digest(entries: list[ModelEntry], config: DecimateConfig) -> str:
    h = hashlib.sha256(json.dumps(config.to_dict(), sort_keys=True).encode())
    for e in entries:
        h.update(f"{e.id}\t{e.path}\t{e.problem}\n".encode("utf-8", "backslashreplace"))
    return h.hexdigest()


class _Run:
    """State of one decimate run over an output directory (holds its lock)."""

    def __init__(self, source: Path, out: Path, config: DecimateConfig, overwrite: bool):
        self.source, self.out, self.config = source, out, config
        self.entries = discover(source, config.categories, config.limit)
        if not self.entries:
            suffixes = "/".join(s[1:].upper() for s in MESH_SUFFIXES)
            wanted = f" in categories {', '.join(config.categories)}" if config.categories else ""
            raise DecimateError(
                f"no models found under {source}{wanted}: expected a ShapeNetCore v2 root "
                f"(synset folders) or a folder of {suffixes} files"
            )
        size = config.shard_size
        self.shards = [self.entries[i : i + size] for i in range(0, len(self.entries), size)]
        try:
            self.dir = DatasetDir(out, self._fresh_index(), overwrite)
        except OutputError as e:
            raise DecimateError(str(e)) from None
        self.index = self.dir.index

    def _fresh_index(self) -> dict:
        config = self.config
        return {
            "format": fmt.FORMAT_NAME,
            "version": fmt.FORMAT_VERSION,
            "stage": "decimate",
            "source_root": str(self.source.resolve()),
            "config": config.to_dict(),
            "provenance": {
                "versions": _versions(),
                "blender_dissolve": {
                    "operator": "bmesh.ops.dissolve_limit",
                    "delimit": list(config.delimit),
                    "use_dissolve_boundaries": config.use_dissolve_boundaries,
                    "triangulate": "bmesh.ops.triangulate",
                    "quad_method": config.quad_method,
                    "ngon_method": config.ngon_method,
                },
                "orientation": "source winding made consistent per patch (the winding of more "
                "area wins) when reorient_source; each face of a stored decimated variant is "
                "reversed where the nearest source faces (Blender BVH, 4 points per face) face "
                "the other way; faces over double-sided source keep their winding",
                "hausdorff": {
                    "library": "pymeshlab get_hausdorff_distance, both directions",
                    "sampling": "every vertex + hausdorff_samples points (half on edges, "
                    "half on faces) per direction, seeded",
                    "maxdist": "uncapped (100% of the bbox diagonal)",
                },
                "selection": "largest distance < delta (ties: fewer faces); original "
                "(angle 0) as fallback; kept if selected has <= max_faces faces",
            },
            "plan_digest": plan_digest(self.entries, config),
            "discovered": len(self.entries),
        }

    def record_worker_versions(self, versions: dict) -> None:
        """What the workers actually loaded (bpy reports Blender's own version string)."""
        self.index["provenance"]["worker_versions"] = versions
        self.dir.save()

    def close(self) -> None:
        self.dir.close()

    # -- shards and staging ---------------------------------------------------------------------
    def written_shards(self) -> set[int]:
        names = self.dir.written()
        return {k for k in range(len(self.shards)) if fmt.shard_name(k) in names}

    def staged_path(self, shard: int, position: int) -> Path:
        return self.out / fmt.STAGING_DIR / fmt.shard_name(shard) / f"{position:05d}.npz"

    def staged_ok(self, shard: int, position: int) -> ModelResult | None:
        path = self.staged_path(shard, position)
        if not path.is_file():
            return None
        try:
            result = load_staged(path)
        except Exception:
            result = None
        if result is None or result.id != self.shards[shard][position].id:
            path.unlink(missing_ok=True)  # damaged or foreign: process the model again
            return None
        return result

    def stage(self, shard: int, position: int, result: ModelResult) -> None:
        path = self.staged_path(shard, position)
        path.parent.mkdir(exist_ok=True)
        stage_result(path, result)

    def write(self, shard: int, results: list[ModelResult]) -> None:
        self.dir.add_shard(write_shard(self.out / fmt.SHARDS_DIR, fmt.shard_name(shard), results))
        shutil.rmtree(self.out / fmt.STAGING_DIR / fmt.shard_name(shard), ignore_errors=True)

    def finish(self) -> None:
        self.dir.finish(len(self.shards), ("models", "kept", "rejected", "variants", "faces"))


def decimate_tree(
    source: str | os.PathLike,
    out: str | os.PathLike,
    config: DecimateConfig = DecimateConfig(),
    workers: int | None = None,
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: ProgressHook | None = None,
    worker_fn: WorkerFn = process_entry,
) -> DecimateSummary:
    """Run the decimate stage over ``source`` into the dataset directory ``out``.

    ``workers`` defaults to the usable cores. ``ray_address`` runs the models as Ray tasks on an
    existing cluster instead. ``worker_fn`` replaces the per-model function (it must be
    importable by the workers); tests use it to inject crashes and hangs.
    """
    t_start = time.perf_counter()
    source, out = Path(source), Path(out)
    from .ray_backend import connect, disconnect

    # a cluster that refuses this driver fails the run before anything is written
    joined_ray = connect(ray_address) if ray_address else False
    try:
        run = _Run(source, out, config, overwrite)
    except BaseException:
        if joined_ray:
            disconnect()
        raise
    try:
        written = run.written_shards()
        results: dict[int, dict[int, ModelResult]] = {}
        pending: list[tuple[int, int, ModelEntry]] = []
        resumed = 0
        for k, block in enumerate(run.shards):
            if k in written:
                resumed += len(block)
                continue
            results[k] = {}
            for pos, entry in enumerate(block):
                staged = run.staged_ok(k, pos)
                if staged is not None:
                    results[k][pos] = staged
                    resumed += 1
                elif entry.problem:  # nothing to read: no need for a worker
                    results[k][pos] = ModelResult(
                        entry.id, entry.category, entry.path, entry.reason, entry.problem
                    )
                else:
                    pending.append((k, pos, entry))

        kept = sum(s["kept"] for s in run.index["shards"])
        rejected = sum(s["rejected"] for s in run.index["shards"])
        for block in results.values():
            kept += sum(r.kept for r in block.values())
            rejected += sum(not r.kept for r in block.values())
        if progress:
            progress.start(len(run.entries), len(run.entries) - len(pending), kept, rejected)

        def complete_shards() -> None:
            for k in [k for k, block in results.items() if len(block) == len(run.shards[k])]:
                block = results.pop(k)
                run.write(k, [block[pos] for pos in range(len(run.shards[k]))])

        def on_result(k: int, pos: int, result: ModelResult) -> None:
            run.stage(k, pos, result)
            results[k][pos] = result
            if progress:
                progress.advance(result)
            if len(results[k]) == len(run.shards[k]):
                complete_shards()

        complete_shards()  # blocks finished by an earlier run, or made only of missing models
        if pending and ray_address:
            from .ray_backend import run_on_ray

            run_on_ray(
                ray_address, pending, str(source), config, worker_fn, on_result,
                run.record_worker_versions, max_in_flight=workers,
            )
        elif pending:
            _execute_local(
                pending, str(source), config, worker_fn, on_result, run.record_worker_versions,
                workers, str(out / fmt.LOGS_DIR / "workers.log"),
            )
        complete_shards()
        run.finish()
    finally:
        run.close()
        if joined_ray:
            disconnect()

    from ..formats.decimated import Shard

    rejections: list[dict[str, str]] = []
    for entry in run.index["shards"]:
        rejections.extend(Shard(out / entry["path"]).attrs["rejections"])
    totals = run.index.get("totals", {})
    return DecimateSummary(
        out=str(out),
        discovered=len(run.entries),
        kept=totals.get("kept", 0),
        rejected=totals.get("rejected", 0),
        resumed=resumed,
        processed=len(pending),
        seconds=time.perf_counter() - t_start,
        rejections=rejections,
    )


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def _execute_local(
    pending: list[tuple[int, int, ModelEntry]],
    source_root: str,
    config: DecimateConfig,
    worker_fn: WorkerFn,
    on_result: Callable[[int, int, ModelResult], None],
    on_probe: Callable[[dict], None],
    workers: int | None,
    log_path: str,
) -> None:
    from concurrent.futures import FIRST_COMPLETED, wait

    workers = min(workers or default_workers(), len(pending))
    pool = make_pool(workers, log_path, config.worker_memory)
    try:
        try:
            probe_result = pool.schedule(probe).result(timeout=300)
        except Exception as e:
            cap = (
                f" under the worker memory cap of {memory_text(config.worker_memory)}"
                if config.worker_memory else ""
            )
            raise DecimateError(
                f"worker processes cannot start Blender/pymeshlab{cap} "
                f"({type(e).__name__}: {e}); see {log_path}"
            ) from e
        on_probe(probe_result)

        def submit(item):
            return pool.schedule(worker_fn, args=(item[2], source_root, config), timeout=config.timeout)

        def wait_any(futures):
            return wait(futures, return_when=FIRST_COMPLETED)[0]

        for (k, pos, entry), future in windowed(pending, 4 * workers, submit, wait_any):
            on_result(k, pos, outcome(entry, future, config.timeout, config.worker_memory))
    except BaseException:
        pool.stop()
        pool.join()
        raise
    pool.close()
    pool.join()
