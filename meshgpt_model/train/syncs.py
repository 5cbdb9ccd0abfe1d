"""Counting the operations of a training step that would make a GPU wait for the host.

On CUDA, reading a tensor's value on the host (``.item()``, ``float()``, ``int()``, ``bool()``:
``aten::_local_scalar_dense``) and every op whose output size depends on the data
(``nonzero`` behind boolean-mask indexing, ``unique``, ``bincount``, ``repeat_interleave`` with
tensor repeats, ``masked_select``) stop the host until the device queue drains. The same ops run
on the CPU, so :func:`count_syncs` finds them with ``torch.profiler`` on any machine: a CPU
count is the number of such waits the step would have on a GPU.

Each wait counts once: a wrapper op (``repeat_interleave`` reads its repeats' sum and checks
them: two scalar reads on the CPU, one wait on CUDA) counts as itself, not as what it calls.
Waits inside a ``record_function`` region are tallied under its label in ``by_source`` (the
quantizer labels its calls into vector-quantize-pytorch, so the library's share is reported
apart); the rest under "other".
"""

from __future__ import annotations

from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field

#: Ops that wait for the device (leaves) ...
SYNC_OPS = frozenset({
    "aten::_local_scalar_dense", "aten::nonzero", "aten::_unique2", "aten::unique_dim",
    "aten::unique_consecutive", "aten::bincount",
})
#: ... and ops that wait once however many of them they call.
SYNC_WRAPPERS = frozenset({"aten::repeat_interleave", "aten::masked_select", "aten::nonzero_numpy"})
#: Regions that read device values on purpose, one wait each: a copy to the host (``tolist``,
#: ``cpu``) is a plain copy on the CPU, invisible to the ops above, and a wait on CUDA. The
#: trainer labels its read of the logged metrics (once per ``--log-every`` interval) so.
SYNC_REGIONS = frozenset({"meshgpt.read_metrics"})
#: Regions whose reads are of host tensors, not counted: building the batch on the CPU
#: (:data:`~meshgpt_model.train.loop.HOST_BATCH`), and the optimizer step, whose CPU code path
#: reads its step counters (host tensors) while on CUDA the optimizer is the fused kernel, which
#: reads nothing (:func:`~meshgpt_model.train.optim.build_optimizer`).
HOST_REGIONS = ("meshgpt.host_batch", "Optimizer.step")
#: Ops whose reads are checks that torch runs on the CPU only: ``one_hot`` with ``num_classes``
#: checks its indices' range with two reads on the CPU and none on CUDA (aten/src/ATen/native/
#: Onehot.cpp: "rely on device asserts from scatter to avoid sync here"). Tallied apart, as
#: ``cpu_only``.
CPU_ONLY_OPS = frozenset({"aten::one_hot"})


@dataclass
class SyncCount:
    """Host-device waits seen in a profiled region: ``total``, ``by_op`` (op name -> count) and
    ``by_source`` (a watched module name -> count of the waits under it; "other" for the rest)."""

    total: int = 0
    by_op: Counter = field(default_factory=Counter)
    by_source: Counter = field(default_factory=Counter)
    cpu_only: int = 0

    def __sub__(self, other: SyncCount) -> SyncCount:
        return SyncCount(self.total - other.total, self.by_op - other.by_op,  # Counter: positive counts only
                         self.by_source - other.by_source, self.cpu_only - other.cpu_only)

    def to_dict(self) -> dict:
        return {"total": self.total, "by_op": dict(self.by_op), "by_source": dict(self.by_source),
                "cpu_only": self.cpu_only}



def _ancestors(event):
    parent = event.cpu_parent
    while parent is not None:
        yield parent
        parent = parent.cpu_parent


def tally(events, sources: tuple[str, ...] = ()) -> SyncCount:
    """:class:`SyncCount` of a profiler's events (``prof.events()``)."""
    count = SyncCount()
    seen_wrappers: set[int] = set()
    for event in events:
        name = event.name
        if name not in SYNC_OPS and name not in SYNC_WRAPPERS and name not in SYNC_REGIONS:
            continue
        chain = list(_ancestors(event))
        if any(a.name in SYNC_REGIONS for a in chain):
            continue  # inside a declared read: counted once, as the region
        if any(a.name.startswith(HOST_REGIONS) for a in chain):
            continue
        if any(a.name in CPU_ONLY_OPS for a in chain):
            count.cpu_only += 1
            continue
        wrapper = next((a for a in reversed(chain) if a.name in SYNC_WRAPPERS), None)
        if wrapper is not None or name in SYNC_WRAPPERS:
            top = wrapper if wrapper is not None else event
            if id(top) in seen_wrappers or (wrapper is None and not _waits(event)):
                continue
            seen_wrappers.add(id(top))
            name, chain = top.name, list(_ancestors(top))
        elif name not in SYNC_REGIONS and any(a.name in SYNC_OPS for a in chain):
            continue  # nested in another counted op
        count.total += 1
        count.by_op[name] += 1
        where = next((s for s in sources if any(s in a.name for a in chain)), "other") if sources else "other"
        count.by_source[where] += 1
    return count


def _waits(event) -> bool:
    """A wrapper op that read a value on the host (repeat_interleave with integer repeats does not)."""
    stack = list(event.cpu_children)
    while stack:
        child = stack.pop()
        if child.name in SYNC_OPS:
            return True
        stack.extend(child.cpu_children)
    return False


@contextmanager
def count_syncs(sources: tuple[str, ...] = ()):
    """Profile the block on the CPU and yield a :class:`SyncCount` filled in when it ends.
    ``sources``: ``torch.profiler.record_function`` labels whose share to report separately
    (the quantizer labels its library calls :data:`~meshgpt_model.nn.quantizer.LIBRARY`)."""
    from torch.profiler import ProfilerActivity, profile

    result = SyncCount()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        yield result
    counted = tally(prof.events(), sources)
    result.total, result.by_op, result.by_source, result.cpu_only = (counted.total, counted.by_op,
                                                                     counted.by_source, counted.cpu_only)


def syncs_per_step(train, steps: int, sources: tuple[str, ...] = ()) -> tuple[float, SyncCount]:
    """Waits per optimizer step of ``train(n)`` (a callable that trains a fresh run for ``n``
    steps the way the CLI does): ``(count(2 steps) - count(steps)) / steps``, so the set-up,
    the final checkpoint and the evaluation cancel. Returns the per-step figure and the
    difference's :class:`SyncCount`."""
    with count_syncs(sources) as short:
        train(steps)
    with count_syncs(sources) as long:
        train(2 * steps)
    diff = long - short
    return diff.total / steps, diff



def trainer_syncs(make_model, model_config: dict, items: list, config, steps: int, out,
                  sources: tuple[str, ...] = ("vector_quantize_pytorch",)) -> dict:
    """Waits per optimizer step of :class:`~meshgpt_model.train.loop.Trainer` training
    ``make_model()`` (a fresh model each run, the same seed) on ``items`` (dataset items,
    collated by :func:`~meshgpt_model.train.data.collate_meshes`) with ``config``: the
    project's own (``per_step``), the library's (``library_per_step``, the regions labelled
    with ``sources``) and the reads torch makes on the CPU only (``cpu_only_per_step``).
    ``out``: a directory for the runs' checkpoints."""
    from pathlib import Path

    import torch

    from .data import collate_meshes
    from .loop import Trainer

    runs = iter(range(1_000_000))

    def train(n: int) -> None:
        torch.manual_seed(0)
        trainer = Trainer(make_model(), model_config, items, collate_meshes, Path(out) / f"run{next(runs)}",
                          with_steps(config, n), progress=False)
        trainer.train()

    _, diff = syncs_per_step(train, steps, sources)
    library = sum(diff.by_source.get(s, 0) for s in sources)
    return {"per_step": (diff.total - library) / steps, "library_per_step": library / steps,
            "cpu_only_per_step": diff.cpu_only / steps, "by_op": dict(diff.by_op), "steps": steps}


def with_steps(config, n: int):
    """``config`` (a TrainConfig) trained for exactly ``n`` steps."""
    from dataclasses import replace

    return replace(config, max_steps=n, epochs=0, time_limit=0.0)
