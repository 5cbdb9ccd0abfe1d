"""The decimate stage over a whole source tree: discovery, shard plan, workers, incremental resume.

Determinism: models are sorted by id and cut into shards of ``config.shard_size``; a shard holds
its models in that order, whoever processed them and in whatever order they finished, so equal
inputs and configs give equal datasets for any worker count (the shard attribute ``run_records``
and the index's ``runs`` excepted: timings, mtimes and limits, see ``spec.VOLATILE_*``).

Resume is per model. Every finished model is staged as one file (named by its id); a shard is
written (atomically, by this process alone) once all its models are staged, then their staged
files go. Each model records the size, mtime and SHA-256 of its source and the limits it ran
under. A rerun over the same ``--out`` decides model by model (:func:`decide`): a result whose
source is unchanged is reused, new models and changed sources are processed, models no longer in
the tree are removed, and ``timeout`` / ``crashed`` / ``worker_memory`` results are retried when
the limit that caused them was raised (or ``retry`` names them). A shard whose models all stay
as they were is kept as it is; any other is rebuilt, its reused models carried over through the
staging area first, so a run killed at any instant (``kill -9`` included) loses at most the models
in flight, and the result equals a fresh run over the same tree.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Protocol

from ..formats import spec as fmt
from ..formats.results import ModelResult
from ..formats.writer import DatasetDir, OutputError, load_staged, stage_result, write_shard
from ..mesh.reading import MESH_SUFFIXES
from .config import MODEL_SELECTION, RUN_LIMITS, DecimateConfig
from .discovery import ModelEntry, discover, spread_limit
from .errors import DecimateError
from .worker import WorkerFn, make_pool, memory_text, outcome, probe, process_entry, windowed


class ProgressHook(Protocol):
    """What the stage reports while it runs (the CLI draws a bar or writes log lines).

    ``discovering(found, where)`` and ``planned(plan)`` are optional: a hook without them is
    told about the models only.
    """

    def start(self, total: int, done: int, kept: int, rejected: int) -> None: ...
    def advance(self, result: ModelResult) -> None: ...


#: What :func:`decide` may say about a model.
DECISIONS = ("problem", "reuse", "new", "changed", "retry")


@dataclass
class DecimateSummary:
    out: str
    discovered: int
    kept: int
    rejected: int
    #: models whose results an earlier run had finished (reused as they were)
    resumed: int
    processed: int
    seconds: float
    rejections: list[dict] = field(default_factory=list)
    #: of ``processed``: models not in the dataset before, changed sources, retried failures
    new: int = 0
    changed: int = 0
    retried: int = 0
    #: models of the dataset no longer in the source tree (or no longer selected)
    removed: list[str] = field(default_factory=list)
    #: sources whose mtime changed but whose SHA-256 did not (reused after hashing)
    rehashed: int = 0
    #: shards written by this run (new or rebuilt), and shards kept as they were
    shards_written: int = 0
    shards_kept: int = 0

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
            "new": self.new,
            "changed": self.changed,
            "retried": self.retried,
            "removed": len(self.removed),
            "removed_ids": self.removed,
            "rehashed": self.rehashed,
            "shards_written": self.shards_written,
            "shards_kept": self.shards_kept,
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
    h = hashlib.sha256(json.dumps(config.dataset_dict(), sort_keys=True).encode())
    for e in entries:
        h.update(f"{e.id}\t{e.path}\t{e.problem}\n".encode("utf-8", "backslashreplace"))
    return h.hexdigest()


def file_sha256(path: Path) -> str:
    """SHA-256 (hex) of a file, read in 1 MiB blocks; ``""`` if it cannot be read."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return ""
    return h.hexdigest()


def _cap(memory: int) -> float:
    return float("inf") if memory == 0 else float(memory)


def retry_reason(previous: ModelResult, config: DecimateConfig, retry: tuple[str, ...]) -> str:
    """Why a failed result should be processed again (``""``: it should not).

    ``timeout`` is retried when the timeout was raised, ``worker_memory`` and ``crashed`` when the
    worker memory cap was raised or removed (a worker that dies at its cap is recorded as either),
    any of them when ``retry`` names its reason.
    """
    reason = previous.reason
    if reason not in fmt.RETRYABLE_REASONS:
        return ""
    if reason in retry:
        return f"--retry {reason}"
    if reason == "timeout" and config.timeout > previous.timeout:
        return f"timeout raised from {previous.timeout:g} s to {config.timeout:g} s"
    if reason in ("worker_memory", "crashed") and previous.worker_memory > 0:
        if _cap(config.worker_memory) > _cap(previous.worker_memory):
            new = memory_text(config.worker_memory) if config.worker_memory else "no cap"
            return f"worker memory raised from {memory_text(previous.worker_memory)} to {new}"
    return ""


def decide(
    entry: ModelEntry,
    previous: ModelResult | None,
    config: DecimateConfig,
    retry: tuple[str, ...],
    source_root: Path,
) -> tuple[str, bool]:
    """What a run does with one model: one of :data:`DECISIONS`, and whether the source had to be
    hashed to tell (its mtime changed, its size did not).

    ``problem``: discovery found it unreadable (recorded again, no worker needed); ``new``: no
    earlier result; ``changed``: the earlier result was made from other bytes (another path,
    size, or SHA-256; a changed mtime alone costs a hash, not a reprocessing), or under another
    category name, or from no bytes at all (the file could not be opened then, and now can);
    ``retry``: see :func:`retry_reason`; else ``reuse``.
    """
    if entry.problem:
        return "problem", False
    if previous is None:
        return "new", False
    if previous.source != entry.path or previous.category != entry.category or previous.source_size < 0:
        return "changed", False
    if previous.source_size != entry.size:
        return "changed", False
    hashed = previous.source_mtime_ns != entry.mtime_ns
    # No recorded SHA-256: no bytes were read (e.g. a file without read permission, which stat
    # alone cannot tell); hash the file now to learn whether it has become readable.
    if hashed or not previous.source_sha256:
        if file_sha256(source_root / entry.path) != previous.source_sha256:
            return "changed", hashed
    if retry_reason(previous, config, retry):
        return "retry", hashed
    return "reuse", hashed


@dataclass
class _Previous:
    """What earlier runs left in ``--out`` for one model."""

    record: ModelResult  # metadata only (no meshes)
    shard: str = ""  # the listed shard holding it, or "" when it is staged
    staged: Path | None = None


def load_previous(out: Path, index: dict) -> tuple[dict[str, _Previous], dict[str, list[str]]]:
    """Per model id, its result in ``out``: in a listed shard, else staged; and per listed shard,
    the ids of its models in order. Reads shard attributes and staged metadata only. A listed
    shard that cannot be read is left out (its models are processed again).

    A model is both listed and staged only when a run stopped while carrying it over into a
    shard to rebuild (the copies are equal): a run takes every shard it rebuilds out of the
    index before it processes anything, so whatever it processes is staged for an unlisted shard.
    """
    from ..formats.decimated import Shard

    previous: dict[str, _Previous] = {}
    members: dict[str, list[str]] = {}
    for entry in index.get("shards", []):
        try:
            records = Shard(out / entry["path"]).records()
        except (fmt.FormatError, OSError):
            continue
        members[entry["name"]] = [r.id for r in records]
        for r in records:
            previous[r.id] = _Previous(r, shard=entry["name"])
    staging = out / fmt.STAGING_DIR
    for path in sorted(staging.glob("*.npz")) if staging.is_dir() else []:
        try:
            r = load_staged(path, arrays=False)
        except Exception:
            path.unlink(missing_ok=True)  # damaged: its model is processed again
            continue
        if path.name == fmt.staged_name(r.id) and r.id not in previous:
            previous[r.id] = _Previous(r, staged=path)
    return previous, members


@dataclass
class Plan:
    """The decisions of a run over its planned models (see :func:`make_plan`)."""

    entries: list[ModelEntry]
    shards: list[list[ModelEntry]]
    decisions: list[str]  # per entry, one of DECISIONS
    previous: dict[str, _Previous]
    members: dict[str, list[str]]
    keep: set[int]  # shards kept as they are
    removed: list[str]  # ids in out that the plan no longer holds
    rehashed: int
    retry_reasons: dict[str, str]  # id -> why it is retried

    def counts(self) -> dict[str, int]:
        return {d: self.decisions.count(d) for d in DECISIONS}

    def known_rejections(self) -> dict[str, int]:
        """Rejections by reason that the run does not need a worker for: recorded problems of
        discovery and the rejected models it reuses."""
        known: dict[str, int] = {}
        for e, d in zip(self.entries, self.decisions):
            reason = e.reason if d == "problem" else self.previous[e.id].record.reason if d == "reuse" else ""
            if reason:
                known[reason] = known.get(reason, 0) + 1
        return dict(sorted(known.items()))

    def pending(self) -> list[tuple[int, int, ModelEntry]]:
        out, i = [], 0
        for k, block in enumerate(self.shards):
            for pos, entry in enumerate(block):
                if self.decisions[i] in ("new", "changed", "retry"):
                    out.append((k, pos, entry))
                i += 1
        return out

    def summary_line(self) -> dict:
        c = self.counts()
        return {
            "models": len(self.entries),
            "shards": len(self.shards),
            "reused": c["reuse"],
            "recorded_problems": c["problem"],
            "to_process": c["new"] + c["changed"] + c["retry"],
            "new": c["new"],
            "changed": c["changed"],
            "retry": c["retry"],
            "removed": len(self.removed),
            "rehashed": self.rehashed,
            "shards_kept": len(self.keep),
        }


def problem_result(entry: ModelEntry) -> ModelResult:
    return ModelResult(entry.id, entry.category, entry.path, entry.reason, entry.problem)


def make_plan(
    entries: list[ModelEntry],
    config: DecimateConfig,
    previous: dict[str, _Previous],
    members: dict[str, list[str]],
    retry: tuple[str, ...],
    source_root: Path,
) -> Plan:
    size = config.shard_size
    shards = [entries[i : i + size] for i in range(0, len(entries), size)]
    decisions, rehashed, retry_reasons = [], 0, {}
    for e in entries:
        prev = previous.get(e.id)
        d, hashed = decide(e, prev.record if prev else None, config, retry, source_root)
        rehashed += hashed
        if d == "retry":
            retry_reasons[e.id] = retry_reason(prev.record, config, retry)
        decisions.append(d)
    keep, i = set(), 0
    for k, block in enumerate(shards):
        name = fmt.shard_name(k)
        same = members.get(name) == [e.id for e in block]
        for e, d in zip(block, decisions[i : i + len(block)]):
            prev = previous.get(e.id)
            if not same or prev is None or prev.shard != name:
                same = False
            elif d == "problem":
                old = prev.record
                same = same and (old.reason, old.detail, old.source, old.category) == (e.reason, e.problem, e.path, e.category)
            elif d != "reuse":
                same = False
        if same:
            keep.add(k)
        i += len(block)
    planned = {e.id for e in entries}
    removed = sorted(set(previous) - planned)
    return Plan(entries, shards, decisions, previous, members, keep, removed, rehashed, retry_reasons)


def _discover(source: Path, config: DecimateConfig, progress) -> list[ModelEntry]:
    hook = getattr(progress, "discovering", None)
    entries = discover(source, config.categories, 0, hook)
    entries = spread_limit(entries, config.limit) if config.limit > 0 else entries
    if not entries:
        suffixes = "/".join(s[1:].upper() for s in MESH_SUFFIXES)
        wanted = f" in categories {', '.join(config.categories)}" if config.categories else ""
        raise DecimateError(
            f"no models found under {source}{wanted}: expected a ShapeNetCore v2 root "
            f"(synset folders) or a folder of {suffixes} files"
        )
    return entries


def dataset_index(source: Path, config: DecimateConfig, entries: list[ModelEntry]) -> dict:
    """The index a run of ``config`` over ``entries`` (discovered under ``source``) starts from."""
    return {
        "format": fmt.FORMAT_NAME,
        "version": fmt.FORMAT_VERSION,
        "stage": "decimate",
        "source_root": str(source.resolve()),
        "config": config.dataset_dict(),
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
            "selection": (
                "largest distance < delta (ties: fewer faces); original (angle 0) as "
                "fallback; kept if selected has <= max_faces faces"
                if config.selection == "paper" else
                "largest distance < delta among the variants with <= max_faces faces (ties: "
                "fewer faces); original (angle 0) as fallback; rejected if none fits"
            ),
        },
        "plan_digest": plan_digest(entries, config),
        "discovered": len(entries),
    }


class _Run:
    """State of one decimate run over an output directory (holds its lock)."""

    def __init__(self, source: Path, out: Path, config: DecimateConfig, overwrite: bool,
                 retry: tuple[str, ...], workers: int | None, progress):
        self.source, self.out, self.config = source, out, config
        self.entries = []
        try:  # a bad --out fails before a long discovery
            if DatasetDir.check(out, self._fresh_index()) and not overwrite:
                DatasetDir.check_resumable(out, fmt.read_index(out), self._fresh_index(), False, MODEL_SELECTION)
        except OutputError as e:
            raise DecimateError(str(e)) from None
        self.entries = _discover(source, config, progress)
        try:
            self.dir = DatasetDir(
                out, self._fresh_index(), overwrite, same_plan=False, free_keys=MODEL_SELECTION
            )
        except OutputError as e:
            raise DecimateError(str(e)) from None
        self.index = self.dir.index
        previous, members = load_previous(out, self.index)
        self.plan = make_plan(self.entries, config, previous, members, retry, source)
        self.shards = self.plan.shards
        fresh = self._fresh_index()
        for key in ("source_root", "config", "provenance", "plan_digest", "discovered"):
            if key == "provenance" and "worker_versions" in self.index.get("provenance", {}):
                fresh[key]["worker_versions"] = self.index["provenance"]["worker_versions"]
            self.index[key] = fresh[key]
        self.index.setdefault("runs", [])
        self.run_number = len(self.index["runs"])
        self.index["runs"].append({
            "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "meshgpt": _versions()["meshgpt"],
            **{k: getattr(config, k) for k in RUN_LIMITS},
            "workers": workers,
            "retry": list(retry),
            "plan": self.plan.summary_line(),
        })
        self.dir.save()

    def _fresh_index(self) -> dict:
        return dataset_index(self.source, self.config, self.entries)

    def record_worker_versions(self, versions: dict) -> None:
        """What the workers actually loaded (bpy reports Blender's own version string)."""
        self.index["provenance"]["worker_versions"] = versions
        self.dir.save()

    def close(self) -> None:
        self.dir.close()

    # -- staging and shards ---------------------------------------------------------------------
    def staged_path(self, model_id: str) -> Path:
        return self.out / fmt.STAGING_DIR / fmt.staged_name(model_id)

    def stage(self, result: ModelResult) -> None:
        path = self.staged_path(result.id)
        path.parent.mkdir(exist_ok=True)
        stage_result(path, result)

    def carry_over(self) -> None:
        """Stage every reused model of a shard to be rebuilt that lives in a listed shard, then
        take the shards to be rebuilt (and those beyond the new plan) out of the index. After
        this, every result the plan reuses is in a kept shard or in staging."""
        from ..formats.decimated import Shard

        plan = self.plan
        rebuild = set(range(len(self.shards))) - plan.keep
        wanted: dict[str, set[str]] = {}
        i = 0
        for k, block in enumerate(self.shards):
            for e in block:
                prev = plan.previous.get(e.id)
                if k in rebuild and plan.decisions[i] == "reuse" and prev.shard:
                    wanted.setdefault(prev.shard, set()).add(e.id)
                i += 1
        paths = {s["name"]: s["path"] for s in self.index["shards"]}
        for name, ids in sorted(wanted.items()):
            for result in Shard(self.out / paths[name]).results():
                if result.id in ids:
                    self.stage(result)
                    plan.previous[result.id] = _Previous(result, staged=self.staged_path(result.id))
        keep_names = {fmt.shard_name(k) for k in plan.keep}
        stale = {s["name"] for s in self.index["shards"]} - keep_names
        if stale:
            self.dir.drop_shards(stale)

    def result_of(self, entry: ModelEntry) -> ModelResult:
        """A reused model's result, with meshes, from staging."""
        return load_staged(self.staged_path(entry.id))

    def write(self, k: int, results: list[ModelResult]) -> None:
        self.dir.add_shard(write_shard(self.out / fmt.SHARDS_DIR, fmt.shard_name(k), results))
        for r in results:
            self.staged_path(r.id).unlink(missing_ok=True)

    def finish(self, summary: dict) -> None:
        self.dir.finish(len(self.shards), ("models", "kept", "rejected", "variants", "faces"))
        if self.index["complete"]:  # shard directories of an older plan, no longer listed
            listed = {Path(s["path"]).name for s in self.index["shards"]}
            for path in (self.out / fmt.SHARDS_DIR).glob("shard-*.zarr"):
                if path.name not in listed:
                    shutil.rmtree(path, ignore_errors=True)
        self.index["runs"][self.run_number].update(summary)
        self.dir.save()


def decimate_tree(
    source: str | os.PathLike,
    out: str | os.PathLike,
    config: DecimateConfig = DecimateConfig(),
    workers: int | None = None,
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: ProgressHook | None = None,
    worker_fn: WorkerFn = process_entry,
    retry: tuple[str, ...] = (),
) -> DecimateSummary:
    """Run the decimate stage over ``source`` into the dataset directory ``out``.

    ``workers`` defaults to the usable cores. ``ray_address`` runs the models as Ray tasks on an
    existing cluster instead. ``retry`` names failure reasons (:data:`spec.RETRYABLE_REASONS`) to
    process again whatever the limits. ``worker_fn`` replaces the per-model function (it must be
    importable by the workers); tests use it to inject crashes and hangs.
    """
    t_start = time.perf_counter()
    source, out = Path(source), Path(out)
    unknown = set(retry) - set(fmt.RETRYABLE_REASONS)
    if unknown:
        raise DecimateError(
            f"--retry {', '.join(sorted(unknown))}: only {', '.join(fmt.RETRYABLE_REASONS)} can be retried"
        )
    from .ray_backend import connect, disconnect

    # a cluster that refuses this driver fails the run before anything is written
    joined_ray = connect(ray_address) if ray_address else False
    try:
        run = _Run(source, out, config, overwrite, tuple(retry), workers, progress)
    except BaseException:
        if joined_ray:
            disconnect()
        raise
    plan = run.plan
    try:
        if progress and hasattr(progress, "planned"):
            progress.planned({**plan.summary_line(), "known_rejections": plan.known_rejections()})
        run.carry_over()
        results: dict[int, dict[int, ModelResult]] = {}
        have: dict[int, int] = {}
        kept = sum(s["kept"] for s in run.index["shards"])
        rejected = sum(s["rejected"] for s in run.index["shards"])
        i = 0
        for k, block in enumerate(run.shards):
            if k in plan.keep:
                i += len(block)
                continue
            results[k], have[k] = {}, 0
            for pos, entry in enumerate(block):
                d = plan.decisions[i]
                i += 1
                if d == "problem":
                    results[k][pos] = problem_result(entry)
                elif d == "reuse":
                    have[k] += 1
                    prev = plan.previous[entry.id].record
                    kept += prev.kept
                    rejected += not prev.kept
                    continue
                else:
                    continue
                have[k] += 1
                rejected += 1
        pending = plan.pending()
        if progress:
            progress.start(len(run.entries), len(run.entries) - len(pending), kept, rejected)

        def complete_shards() -> None:
            for k in [k for k in results if have[k] == len(run.shards[k])]:
                block = results.pop(k)
                ordered = [block.get(pos) or run.result_of(e) for pos, e in enumerate(run.shards[k])]
                run.write(k, ordered)

        source_root = source
        limits = {k: getattr(config, k) for k in RUN_LIMITS}

        def on_result(k: int, pos: int, result: ModelResult) -> None:
            entry = run.shards[k][pos]
            result.run, result.timeout, result.worker_memory = run.run_number, limits["timeout"], limits["worker_memory"]
            if result.source_size < 0 and entry.size >= 0:  # the worker never said (timeout, crash)
                result.source_size, result.source_mtime_ns = entry.size, entry.mtime_ns
                result.source_sha256 = file_sha256(source_root / entry.path)
            if result.reason == "timeout":
                result.timings.setdefault("total", config.timeout)
            run.stage(result)
            results[k][pos] = result
            have[k] += 1
            if progress:
                progress.advance(result)
            if have[k] == len(run.shards[k]):
                complete_shards()

        complete_shards()  # blocks made only of reused or unreadable models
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
        counts = plan.counts()
        run.finish({
            "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "seconds": round(time.perf_counter() - t_start, 3),
            "processed": len(pending),
        })
    finally:
        run.close()
        if joined_ray:
            disconnect()

    from ..formats.decimated import Shard

    rejections: list[dict] = []
    for entry in run.index["shards"]:
        rejections.extend(Shard(out / entry["path"]).attrs["rejections"])
    totals = run.index.get("totals", {})
    return DecimateSummary(
        out=str(out),
        discovered=len(run.entries),
        kept=totals.get("kept", 0),
        rejected=totals.get("rejected", 0),
        resumed=counts["reuse"],
        processed=len(pending),
        seconds=time.perf_counter() - t_start,
        rejections=rejections,
        new=counts["new"],
        changed=counts["changed"],
        retried=counts["retry"],
        removed=plan.removed,
        rehashed=plan.rehashed,
        shards_written=len(run.shards) - len(plan.keep),
        shards_kept=len(plan.keep),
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


def _sample_timings(
    entries: list[ModelEntry], source: Path, config: DecimateConfig, workers: int, worker_fn: WorkerFn
) -> list[tuple[ModelEntry, ModelResult]]:
    """Process ``entries`` in a worker pool, as a run would, and return their results (nothing is
    written)."""
    collected: dict[int, ModelResult] = {}
    pending = [(0, i, e) for i, e in enumerate(entries)]
    def on_result(k: int, pos: int, result: ModelResult) -> None:
        if result.reason == "timeout":
            result.timings.setdefault("total", config.timeout)
        collected[pos] = result

    _execute_local(pending, str(source), config, worker_fn, on_result, lambda v: None, workers, os.devnull)
    return [(e, collected[i]) for i, e in enumerate(entries)]


def plan_tree(
    source: str | os.PathLike,
    out: str | os.PathLike,
    config: DecimateConfig = DecimateConfig(),
    workers: int | None = None,
    retry: tuple[str, ...] = (),
    sample: int = 6,
    progress=None,
    worker_fn: WorkerFn = process_entry,
) -> dict:
    """What ``decimate_tree`` with the same arguments would do, without writing anything.

    Discovers the tree, reads what ``out`` already holds (if it is a dataset), decides model by
    model as a run would, and times ``sample`` of the models to process (spread over the
    categories, processed in worker processes exactly as a run does, results discarded) to
    estimate the run's cost. Returns a JSON-able report: counts per category, the rejections
    already known by reason, what ``out`` would refuse (if anything), the sample and the estimate.
    """
    source, out = Path(source), Path(out)
    entries = _discover(source, config, progress)
    previous: dict[str, _Previous] = {}
    members: dict[str, list[str]] = {}
    refusal = ""
    fresh = dataset_index(source, config, entries)
    try:  # the checks of a run, without its lock
        if DatasetDir.check(out, fresh):
            index = fmt.read_index(out)
            DatasetDir.check_resumable(out, index, fresh, False, MODEL_SELECTION)
            previous, members = load_previous(out, index)
    except OutputError as e:
        refusal = str(e)
    plan = make_plan(entries, config, previous, members, tuple(retry), source)

    categories: dict[str, dict] = {}
    for e, d in zip(entries, plan.decisions):
        c = categories.setdefault(e.category, {"models": 0, "reuse": 0, "problem": 0, "to_process": 0})
        c["models"] += 1
        c[d if d in ("problem", "reuse") else "to_process"] += 1
    pending = [e for _, _, e in plan.pending()]
    n_workers = min(workers or default_workers(), max(1, len(pending)))
    report = {
        "source": str(source),
        "out": str(out),
        "refusal": refusal,
        "plan": plan.summary_line(),
        "categories": dict(sorted(categories.items())),
        "known_rejections": plan.known_rejections(),
        "retry_reasons": plan.retry_reasons,
        "removed_ids": plan.removed,
        "workers": n_workers,
        "sample": [],
        "estimate": None,
    }
    chosen = spread_limit(pending, sample) if sample > 0 and pending else []
    if chosen:
        timed = _sample_timings(chosen, source, config, min(n_workers, len(chosen)), worker_fn)
        report["sample"] = [
            {"id": e.id, "category": e.category, "seconds": round(r.timings.get("total", 0.0), 3),
             "kept": r.kept, "reason": r.reason}
            for e, r in timed
        ]
        seconds = [r.timings.get("total", 0.0) for _, r in timed]
        mean = sum(seconds) / len(seconds)
        total = mean * len(pending)
        report["estimate"] = {
            "models": len(pending),
            "sampled": len(seconds),
            "seconds_per_model_mean": round(mean, 3),
            "seconds_per_model_min": round(min(seconds), 3),
            "seconds_per_model_max": round(max(seconds), 3),
            "cpu_seconds": round(total, 1),
            "wall_seconds": round(total / n_workers, 1),
            "basis": f"mean of {len(seconds)} models timed in worker processes, times "
            f"{len(pending)} models to process, over {n_workers} workers",
        }
    return report
