"""Worker processes: isolation of Blender work, per-model timeouts, crash accounting.

Blender can segfault or hang on a bad mesh. Every model therefore runs in a worker process of a
pebble pool (spawned, never forked: bpy keeps one scene per process); a worker that dies costs
only its model (``crashed``), one that runs past the timeout is killed (``timeout``), and the pool
starts a fresh worker. The local executor and the Ray tasks share this code.

This module is light: the parent process never imports bpy or pymeshlab.
"""

from __future__ import annotations

import itertools
import multiprocessing
import os
import resource
import signal
import sys
import traceback
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TypeVar

from ..formats.results import ModelResult
from .config import DecimateConfig
from .discovery import ModelEntry

#: Recycle a worker after this many models: bounds any leak in Blender or pymeshlab.
TASKS_PER_WORKER = 500

WorkerFn = Callable[[ModelEntry, str, DecimateConfig], ModelResult]
T = TypeVar("T")
H = TypeVar("H")


def process_entry(entry: ModelEntry, source_root: str, config: DecimateConfig) -> ModelResult:
    """The default worker function: :func:`meshgpt_data.decimate.process.process_model`."""
    from .process import process_model

    return process_model(entry, source_root, config)


def init_worker(log_path: str | None, memory: int = 0) -> None:
    """Runs once in every new worker: memory cap, quiet stdout, then bpy before pymeshlab.

    ``memory`` > 0 caps the worker's address space (RLIMIT_AS, bytes): an allocation past it
    fails inside the worker (``MemoryError``, or Blender aborting) instead of the kernel's OOM
    killer choosing a victim on the machine.
    """
    if memory > 0:
        _, hard = resource.getrlimit(resource.RLIMIT_AS)
        cap = memory if hard == resource.RLIM_INFINITY else min(memory, hard)
        resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    # bpy prints from C onto fd 1 (and warnings onto fd 2); the parent's stdout may promise JSON
    # and its stderr carries the progress bar, so both go to the dataset's worker log.
    target = os.open(log_path or os.devnull, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(target, 1)
    os.dup2(target, 2)
    os.close(target)
    # A Ctrl-C in the terminal reaches the whole process group; the parent decides what stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # A parent that imported bpy itself (tests, notebooks) has Blender's script folders on
    # sys.path, which spawn copies; there "bpy" is Blender's inner package and the import fails.
    sys.path[:] = [p for p in sys.path if not _is_blender_script_path(p)]
    from .. import blender  # noqa: F401, I001  (the package imports bpy: before pymeshlab)
    import pymeshlab  # noqa: F401
    import trimesh  # noqa: F401  (at start, not in the first model's time)


def _is_blender_script_path(entry: str) -> bool:
    parts = Path(entry).parts
    return "scripts" in parts and "bpy" in parts[: parts.index("scripts")]


def probe() -> dict[str, str]:
    """Runs in a fresh worker before any model: proves bpy and pymeshlab load, gives versions."""
    from importlib import metadata

    from ..blender.dissolve import BLENDER_VERSION  # noqa: I001  (bpy first)
    import pymeshlab

    try:  # pymeshlab has no __version__; its wheel's metadata has the release
        pymeshlab_version = metadata.version("pymeshlab")
    except metadata.PackageNotFoundError:
        pymeshlab_version = getattr(pymeshlab, "__version__", "unknown")
    return {"blender": BLENDER_VERSION, "pymeshlab": pymeshlab_version}


def make_pool(workers: int, log_path: str | None, memory: int = 0):
    from pebble import ProcessPool

    return ProcessPool(
        max_workers=workers,
        max_tasks=TASKS_PER_WORKER,
        initializer=init_worker,
        initargs=(log_path, memory),
        context=multiprocessing.get_context("spawn"),
    )


def memory_text(n: int) -> str:
    return f"{n / (1 << 30):g} GiB" if n >= 1 << 30 else f"{n >> 20} MiB"


def outcome(entry: ModelEntry, future: Future, timeout: float, memory: int = 0) -> ModelResult:
    """The result of a finished pebble future, with deaths and timeouts turned into rejections.

    ``memory`` is the workers' cap (bytes, 0: none), named in the detail of a model that ran
    out of memory.
    """
    from pebble import ProcessExpired

    try:
        return future.result()
    except FutureTimeout:
        detail = f"no result after {timeout:g} s; the worker was killed"
        return ModelResult(entry.id, entry.category, entry.path, "timeout", detail)
    except ProcessExpired as e:
        code = e.exitcode
        how = f"signal {signal.Signals(-code).name}" if code and code < 0 else f"exit code {code}"
        detail = f"the worker process died ({how}) while processing this model"
        if memory:
            detail += f" (a worker that hits its memory cap of {memory_text(memory)} can die so)"
        return ModelResult(entry.id, entry.category, entry.path, "crashed", detail)
    except Exception as e:  # an unexpected error in our own code: record it, keep the run going
        tb = traceback.extract_tb(e.__traceback__)
        where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
        detail = f"{type(e).__name__}: {e}{where}"
        if isinstance(e, MemoryError):
            if memory:
                detail = (f"out of memory: the model needs more than the worker memory cap of "
                          f"{memory_text(memory)} ({detail}); raise --worker-memory")
            else:
                detail = f"out of memory: the machine had no more for the worker (no cap; {detail})"
            return ModelResult(entry.id, entry.category, entry.path, "worker_memory", detail)
        return ModelResult(entry.id, entry.category, entry.path, "crashed", detail)


def windowed(items: Iterable[T], window: int, submit: Callable[[T], H], wait_any) -> Iterator[tuple[T, H]]:
    """Submit ``items`` in order, at most ``window`` in flight; yield ``(item, handle)`` as done.

    ``wait_any(handles)`` blocks until at least one handle is finished and returns those. Items
    finishing together are yielded in submission order. Submitting in order with a bounded window
    keeps memory flat and lets shards complete (and be written) from the first one on.
    """
    queue = iter(items)
    running: dict = {}
    order = itertools.count()

    def fill(n: int) -> None:
        for item in itertools.islice(queue, n):
            running[submit(item)] = (next(order), item)

    fill(window)
    while running:
        done = wait_any(list(running))
        for handle in sorted(done, key=lambda h: running[h][0]):
            yield running.pop(handle)[1], handle
        fill(len(done))


_ISOLATED_POOL = None
_ISOLATED_MEMORY = 0


def run_isolated(
    entry: ModelEntry,
    source_root: str,
    config: DecimateConfig,
    worker_fn: WorkerFn = process_entry,
    log_path: str | None = None,
) -> ModelResult:
    """Process one model in this process's private one-worker pool (used by Ray tasks)."""
    global _ISOLATED_POOL, _ISOLATED_MEMORY
    if _ISOLATED_POOL is not None and _ISOLATED_MEMORY != config.worker_memory:
        _ISOLATED_POOL.stop()
        _ISOLATED_POOL.join()
        _ISOLATED_POOL = None
    if _ISOLATED_POOL is None or not _ISOLATED_POOL.active:
        _ISOLATED_POOL = make_pool(1, log_path, config.worker_memory)
        _ISOLATED_MEMORY = config.worker_memory
    future = _ISOLATED_POOL.schedule(
        worker_fn, args=(entry, source_root, config), timeout=config.timeout
    )
    return outcome(entry, future, config.timeout, config.worker_memory)  # waits for the future
