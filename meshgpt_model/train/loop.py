"""The training loop shared by the models: data order, accumulation, the stop rule, evaluation,
the log, checkpoints and exact resume (AdamW and the schedule: :mod:`.optim`; device, precision
and DDP: :mod:`.device`; the checkpoint files: :mod:`.checkpoint`).

A model is any ``nn.Module`` whose ``forward(batch)`` returns a dict with a scalar ``loss`` and
optionally other scalar metrics (logged as they are). Everything that decides the result is
restorable, so ``resume`` continues exactly where a run stopped:

- data order: a permutation of the dataset per epoch from ``(seed, epoch)``, split across DDP
  ranks, consumed from an offset after a resume (no global RNG draws by the loader);
- model, optimizer (AdamW) and LR schedule state, the step, the epoch and the offset in it;
- the torch, numpy and Python RNG states.

How long a run lasts: ``max_steps``, or ``epochs`` (whole passes over this rank's data, turned
into steps), cut short by ``time_limit`` (minutes of wall clock in this process: the run stops
after the last step that is expected to fit, writes a checkpoint and can be resumed) or by SIGINT /
SIGTERM (the current step finishes, a checkpoint is written, then the command exits 130 / 143).
With ``max_steps`` 0 and no ``epochs``, ``time_limit`` alone is the run's length: it trains until
that much wall clock has passed *in all* (the seconds trained are saved in the checkpoint, so a
resumed run gets what is left), and a cosine schedule decays over that budget instead of over
steps (:func:`lr_factor`).
Under ``torchrun`` the ranks agree on the stop (one all-reduce per step). With an ``evaluator``
the held-out figures are computed every ``eval_every`` steps and when the run ends, written into
``metrics.csv`` beside the training columns; evaluation runs on a forked torch RNG, so a run with
evaluation trains exactly as one without.

Checkpoints are a directory: ``model.safetensors`` + ``config.json`` (the model's config, to
rebuild it; the layout ``MeshAutoencoder.load`` reads), ``optimizer.safetensors`` +
``trainer.json`` (everything else). No pickles: a
checkpoint never runs code when loaded.

Under ``torchrun`` the trainer joins the process group (NCCL on CUDA, gloo on CPU), wraps the
model in DistributedDataParallel, shards the data by rank, and only rank 0 logs and saves.
"""

import json
import math
import random
import signal
import threading
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.profiler import record_function

from .checkpoint import rng_prefix, rng_state, set_rng_state, unflatten_optimizer, load_weights, save_checkpoint
from .config import STOP_MAX_STEPS, STOP_TIME_LIMIT, TrainConfig
from .device import Dist, autocast, compile_model, enable_tf32, init_distributed, peak_flops, resolve_device, resolve_precision
from .metrics_log import MetricsLog, trim_metrics
from .optim import build_optimizer, build_scheduler
from meshgpt_data.console.progress import Ticker, duration

#: The profiler label of building a batch on the host (reading, augmenting, collating: CPU
#: tensors, whose values the host reads without waiting for a device).
HOST_BATCH = "meshgpt.host_batch"
#: The profiler label of the trainer's one read of the logged metrics per log interval.
READ_METRICS = "meshgpt.read_metrics"




def epoch_indices(n: int, seed: int, epoch: int, dist: Dist, permutation=None) -> np.ndarray:
    """This rank's item order for an epoch: a seeded permutation (or the given one of ``n``
    items), cut to a multiple of the world size, every ``world``-th item from ``rank``."""
    perm = np.random.default_rng((seed, epoch)).permutation(n) if permutation is None else permutation
    usable = (n // dist.world) * dist.world
    return perm[:usable][dist.rank :: dist.world]



@dataclass
class TrainResult:
    step: int
    metrics: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    #: Why the run ended: ``max_steps`` (also for ``epochs``), ``time_limit`` or ``signal SIGTERM``.
    stopped: str = STOP_MAX_STEPS
    #: The held-out figures at the end (empty without an evaluator or after a signal).
    final: dict = field(default_factory=dict)
    #: The signal number that stopped the run, else 0.
    signal: int = 0


class EpochItems:
    """A map-style dataset addressed by ``(epoch, index)``, for DataLoader workers: each item
    sets the dataset's epoch (``set_epoch``, when it has one: a worker holds its own copy, so
    the main process's call would not reach it) and seeds the worker's numpy, Python and torch
    RNGs from ``(seed, epoch, index)``. An item is then the same whichever worker builds it and
    whether the run was resumed: the per-worker seed is per item, so ``--resume`` and any
    ``--workers`` give the batches of the main-process loader (``MeshTokenDataset`` seeds its
    augmentation the same way and draws from no global RNG)."""

    def __init__(self, dataset, seed: int):
        self.dataset, self.seed = dataset, seed

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]):
        epoch, index = key
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)
        item_seed = int(np.random.SeedSequence((self.seed, epoch, index)).generate_state(1)[0])
        random.seed(item_seed)
        np.random.seed(item_seed)
        torch.manual_seed(item_seed)
        return self.dataset[index]


class Evaluator:
    """Held-out figures for :class:`Trainer`: ``fields`` names the columns, ``__call__(model)``
    returns ``{field: float}`` (the trainer puts the model in eval mode and back)."""

    fields: list[str] = []

    def __call__(self, model: nn.Module) -> dict[str, float]:  # pragma: no cover - interface
        raise NotImplementedError


class Trainer:
    """Trains ``model`` on ``dataset`` (a map-style dataset) with ``collate``.

    ``out``: run directory (``checkpoint/``, ``metrics.csv``, ``train_config.json``).
    ``model_config``: the JSON saved beside the weights so the model can be rebuilt.
    ``on_epoch(epoch)``: called before each epoch (e.g. ``dataset.set_epoch``).
    """

    def __init__(
        self,
        model: nn.Module,
        model_config: dict,
        dataset,
        collate: Callable,
        out: str | Path,
        config: TrainConfig,
        progress: bool = True,
        evaluator: Evaluator | None = None,
        progress_every: float = 30.0,
    ):
        self.config = config
        #: Wall-clock seconds trained by this run in all its invocations, and the seconds at which
        #: the warm-up ended (None before): the clock of a time-budget run's schedule.
        self.trained_seconds, self.warmup_end_seconds = 0.0, None
        #: The last step's seconds (saved: a resumed time-budget run with less left does nothing).
        self.last_step_seconds = 0.0
        self._resumed = False
        self.evaluator = evaluator
        self.device = resolve_device(config.device)
        self.dist = init_distributed(self.device)
        if self.device.type == "cuda" and self.dist.world > 1:
            self.device = torch.device("cuda", self.dist.local_rank)
            torch.cuda.set_device(self.device)
        self.out = Path(out)
        self.dataset, self.collate = dataset, collate
        self.model_config = model_config
        torch.manual_seed(config.seed)
        self.model = model.to(self.device)
        self.precision = resolve_precision(config.precision, self.device)
        enable_tf32(self.device)
        self.optimizer = build_optimizer(self.model, config, self.device)
        self.compiled = compile_model(self.model, self.device) if config.compile else False
        # With --epochs the cosine spans the epochs' steps, not max_steps.
        schedule = replace(config, decay_steps=self.total_steps) if config.epochs and not config.decay_steps else config
        clock = (lambda: (self.trained_seconds, self.warmup_end_seconds)) if config.time_budget else None
        self.scheduler = build_scheduler(self.optimizer, schedule, clock)
        self.step, self.epoch, self.offset = 0, 0, 0
        self.progress = progress
        self.progress_every = progress_every
        self._signal = 0
        if self.dist.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.ddp = DistributedDataParallel(self.model, device_ids=ids)
        else:
            self.ddp = self.model

    @property
    def checkpoint_dir(self) -> Path:
        return self.out / "checkpoint"

    def resume(self) -> bool:
        """Continue from ``out/checkpoint`` if there is one; returns whether it did."""
        from safetensors.torch import load_file

        ckpt = self.checkpoint_dir
        if not (ckpt / "trainer.json").is_file():
            return False
        state = json.loads((ckpt / "trainer.json").read_text())
        saved = TrainConfig.from_dict(state["train_config"]).trajectory()
        if saved != self.config.trajectory():
            changed = sorted(k for k in saved if saved[k] != self.config.trajectory().get(k))
            raise RuntimeError(f"{ckpt} was written with other training settings ({', '.join(changed)}); use a new --out")
        world = int(state.get("world_size", 1))
        if world != self.dist.world:  # each rank's place in the data (offset) is per rank: it would skip or repeat items
            raise RuntimeError(
                f"{ckpt} was written by {world} training process{'es' if world != 1 else ''} and this run has "
                f"{self.dist.world}: each process's place in the data is its own, so items would be skipped or "
                f"repeated; resume with {world} (torchrun --nproc-per-node {world}"
                f"{'' if world > 1 else ', or no torchrun'}) or start a new --out")
        load_weights(ckpt, self.model)
        saved = load_file(str(ckpt / "optimizer.safetensors"))
        opt = {k[4:]: v for k, v in saved.items() if k.startswith("opt.")}
        self.optimizer.load_state_dict(unflatten_optimizer(opt, state["optimizer"]))
        self.scheduler.load_state_dict(state["scheduler"])
        # each rank its own states (a checkpoint of one process: rank 0's, as before)
        rank = self.dist.rank if "rng_ranks" in state else 0
        prefix = rng_prefix(rank) + "."
        meta = state["rng_ranks"][rank] if "rng_ranks" in state else state["rng"]
        set_rng_state({k[len(prefix):]: v for k, v in saved.items() if k.startswith(prefix)}, meta)
        self.step, self.epoch, self.offset = state["step"], state["epoch"], state["offset"]
        self.trained_seconds = float(state.get("trained_seconds", 0.0))
        self.warmup_end_seconds = state.get("warmup_end_seconds")
        self.last_step_seconds = float(state.get("last_step_seconds", 0.0))
        self._resumed = True
        if self.dist.main:
            trim_metrics(self.out / "metrics.csv", self.step)
        return True

    def _save(self) -> None:
        rng_states = [rng_state()]
        if self.dist.world > 1:  # every rank's states, so that each resumes its own streams
            import torch.distributed as td

            gathered: list = [None] * self.dist.world
            td.all_gather_object(gathered, rng_states[0])
            rng_states = gathered
        if not self.dist.main:
            return
        state = {
            "step": self.step,
            "epoch": self.epoch,
            "offset": self.offset,
            "train_config": self.config.to_dict(),
            "world_size": self.dist.world,
            "trained_seconds": self.trained_seconds,
            "warmup_end_seconds": self.warmup_end_seconds,
            "last_step_seconds": self.last_step_seconds,
        }
        save_checkpoint(self.checkpoint_dir, self.model, self.model_config, self.optimizer, self.scheduler, state,
                        rng_states)

    def _batches(self):
        """Micro-batches from the current (epoch, offset), forever; built in ``num_workers``
        DataLoader processes when > 0 (the same batches: see :class:`EpochItems`)."""
        if self.config.num_workers > 0:
            yield from self._loader_batches()
            return
        b = self.config.batch_size
        while True:
            order = self._epoch_order(self.epoch)
            if hasattr(self.dataset, "set_epoch"):
                self.dataset.set_epoch(self.epoch)
            starts = range(self.offset, len(order) - b + 1, b)
            for start in starts:
                items = [self.dataset[int(i)] for i in order[start : start + b]]
                self.offset = start + b
                yield self.collate(items)
            self.epoch += 1
            self.offset = 0
            if len(order) < b:
                raise RuntimeError(f"the dataset has {len(order)} items per rank, fewer than --batch-size {b}")

    def _epoch_order(self, epoch: int) -> np.ndarray:
        """This rank's item order for ``epoch``, the same for either loader path."""
        # a dataset with a shard cache gives an order it can serve (a few shards at a time)
        epoch_order = getattr(self.dataset, "epoch_order", None)
        perm = epoch_order(self.config.seed, epoch) if epoch_order else None
        return epoch_indices(len(self.dataset), self.config.seed, epoch, self.dist, perm)

    def _schedule(self, epoch: int, offset: int):
        """``(epoch, start)`` of every micro-batch from ``(epoch, offset)``, forever."""
        b = self.config.batch_size
        while True:
            n = len(epoch_indices(len(self.dataset), self.config.seed, epoch, self.dist))
            if n < b:
                raise RuntimeError(f"the dataset has {n} items per rank, fewer than --batch-size {b}")
            for start in range(offset, n - b + 1, b):
                yield epoch, start
            epoch, offset = epoch + 1, 0

    def _loader_batches(self):
        """Micro-batches from a DataLoader: ``num_workers`` persistent worker processes, pinned
        memory on CUDA (the trainer copies with ``non_blocking``), two batches prefetched per
        worker. The batch sampler walks the same (epoch, offset) schedule as the main-process
        path and the trainer follows it batch by batch, so a checkpoint's position is the
        batch last consumed, never one merely prefetched."""
        from torch.utils.data import DataLoader

        cfg = self.config
        b = cfg.batch_size
        trainer, position = self, (self.epoch, self.offset)

        class Sampler:
            def __iter__(self):
                cache = {}
                for epoch, start in trainer._schedule(*position):
                    if epoch not in cache:
                        cache = {epoch: trainer._epoch_order(epoch)}
                    yield [(epoch, int(i)) for i in cache[epoch][start : start + b]]

        loader = DataLoader(
            EpochItems(self.dataset, cfg.seed), batch_sampler=Sampler(), num_workers=cfg.num_workers,
            collate_fn=self.collate, pin_memory=self.device.type == "cuda", persistent_workers=True,
            prefetch_factor=2, generator=torch.Generator().manual_seed(cfg.seed),  # no draw from the global RNG
        )
        for batch, (epoch, start) in zip(loader, self._schedule(*position)):
            self.epoch, self.offset = epoch, start + b
            yield batch

    @property
    def total_steps(self) -> int:
        """``max_steps``, or with ``epochs`` the steps of that many passes over this rank's
        data: ceil(epochs * micro-batches per epoch / grad_accum); 0 for a time-budget run (no
        step cap)."""
        cfg = self.config
        if cfg.epochs <= 0:
            return cfg.max_steps
        micro = (len(self.dataset) // self.dist.world) // cfg.batch_size
        if micro == 0:
            raise RuntimeError(f"the dataset has {len(self.dataset) // self.dist.world} items per rank, fewer than --batch-size {cfg.batch_size}")
        return math.ceil(cfg.epochs * micro / cfg.grad_accum)

    def _evaluate(self) -> dict:
        """The evaluator's figures, in eval mode, on a forked torch RNG (training is unaffected)."""
        devices = [self.device] if self.device.type == "cuda" else []
        self.model.eval()
        try:
            with torch.random.fork_rng(devices=devices), torch.no_grad(), autocast(self.device, self.precision):
                return {k: float(v) for k, v in self.evaluator(self.model).items()}
        finally:
            self.model.train()

    def _install_signal_handlers(self):
        """SIGINT / SIGTERM ask the loop to stop after the current step; a second one of the
        same kind acts as usual. Returns the previous handlers (restored by :meth:`train`)."""
        if threading.current_thread() is not threading.main_thread():
            return {}

        def handler(signum, frame):
            if self._signal:
                signal.signal(signum, previous.get(signum, signal.SIG_DFL))
                signal.raise_signal(signum)
                return
            self._signal = signum

        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
        return previous

    def _agree(self, stop: bool) -> bool:
        """Whether any rank wants to stop (every rank must leave the loop at the same step)."""
        if self.dist.world <= 1:
            return stop
        import torch.distributed as td

        flag = torch.tensor([1.0 if stop else 0.0], device=self.device)
        td.all_reduce(flag, op=td.ReduceOp.MAX)
        return bool(flag.item())

    def _read_metrics(self, rows: list[dict], reduce: bool = True) -> None:
        """Replace the device scalars in ``rows`` (the steps since the last log) by numbers, in
        one read: a training step itself never waits for the device. With several processes the
        values are averaged over the ranks first (each rank's are its own shard's), so
        metrics.csv and the progress line show the whole batch; every rank must call this at
        the same steps."""
        keys = [(i, k) for i, row in enumerate(rows) for k, v in row.items() if torch.is_tensor(v)]
        if not keys:
            return
        with record_function(READ_METRICS):  # syncs.py counts this read as one wait
            values = torch.stack([rows[i][k].to(self.device) for i, k in keys])
            if reduce and self.dist.world > 1:
                import torch.distributed as td

                td.all_reduce(values, op=td.ReduceOp.SUM)
                values = values / self.dist.world
            numbers = values.tolist()
        for (i, k), v in zip(keys, numbers):
            rows[i][k] = v

    def _throughput(self, seconds: float, faces: int, tokens: int) -> dict:
        """This process's rates over one optimizer step: ``faces_per_s`` (faces in the step's
        batches), ``tokens_per_s`` (predicted tokens, when the model reports ``tokens``: the GPT;
        else empty) and ``mfu``, model FLOP/s over the device's peak (:func:`peak_flops`, from
        the model's ``flops_per_token`` / ``flops_per_face``; empty where the peak is unknown,
        e.g. on a CPU). An estimate: nanoGPT's 6N + attention FLOPs, not a measured count."""
        seconds = max(seconds, 1e-9)
        row = {"faces_per_s": faces / seconds, "tokens_per_s": tokens / seconds if tokens else "", "mfu": ""}
        peak = peak_flops(self.device, self.precision)
        if peak:
            if tokens and hasattr(self.model, "flops_per_token"):
                row["mfu"] = self.model.flops_per_token() * tokens / seconds / peak
            elif not tokens and hasattr(self.model, "flops_per_face"):
                row["mfu"] = self.model.flops_per_face() * faces / seconds / peak
        return row

    def _to_device(self, batch: dict) -> dict:
        """The batch's tensors (nested dicts too: ``packed``) on the device, copied without
        waiting (a blocking copy of host memory mid-step would wait for the device's queue)."""
        def move(v):
            if torch.is_tensor(v):
                return v.to(self.device, non_blocking=True)
            return {k: move(x) for k, x in v.items()} if isinstance(v, dict) else v

        return {k: move(v) for k, v in batch.items()}

    def check_schedule(self, total: int) -> None:
        """Refuse a cosine schedule whose warm-up does not end before its decay does (the
        learning rate would stop short of ``lr`` and never decay: the ``paper`` preset's 2,000
        warm-up steps against the default 1,000-step run); warn on stderr when a constant
        schedule's warm-up outlasts the run. A time-budget run (no step count known) is checked
        after its first steps instead (:meth:`_check_time_schedule`)."""
        cfg = self.config
        warm = cfg.warmup_steps
        if not warm or cfg.time_budget:
            return
        end = cfg.decay_steps or total
        length = f"--decay-steps {end}" if cfg.decay_steps else f"{total} steps"
        if cfg.schedule == "cosine" and warm >= end:
            raise ScheduleError(
                f"the learning-rate warm-up lasts {warm} steps but the run has {length}: the rate would "
                f"peak at {min(end, warm) / warm:.0%} of --lr {cfg.lr:g} and its cosine decay never start; "
                f"train longer (--max-steps above {warm}) or pass a shorter --warmup-steps"
            )
        if warm > total and self.dist.main:
            import sys

            print(f"warning: the learning-rate warm-up lasts {warm} steps, the run {total}: the rate stays "
                  f"below --lr {cfg.lr:g} (at most {total / warm:.0%} of it)", file=sys.stderr)

    #: Steps a time-budget run measures before it checks that its warm-up fits the budget.
    PROBE_STEPS = 3

    def _check_time_schedule(self, seconds_per_step: float) -> None:
        """The time-budget form of :meth:`check_schedule`, once ``seconds_per_step`` is measured:
        a cosine whose warm-up would end past the time limit is refused (ScheduleError), a
        constant schedule's gets a warning."""
        cfg = self.config
        warm = cfg.warmup_steps
        if not cfg.time_budget or not warm or self.step >= warm:
            return
        budget = cfg.time_limit * 60.0
        warm_end = self.trained_seconds + (warm - self.step) * seconds_per_step
        if warm_end < budget:
            return
        fit = max(0, int(budget / max(seconds_per_step, 1e-9)))
        what = (f"the learning-rate warm-up lasts {warm} steps; at the measured {seconds_per_step:.2g} s a step "
                f"it would end after {duration(warm_end)}, past --time-limit {cfg.time_limit:g} (minutes), "
                f"which holds about {fit} steps")
        if cfg.schedule == "cosine":
            raise ScheduleError(f"{what}: the rate would never reach --lr {cfg.lr:g} and its cosine decay never "
                                f"start; pass a shorter --warmup-steps (under {fit}), a longer --time-limit, or --max-steps")
        if self.dist.main:
            import sys

            print(f"warning: {what}: the rate stays below --lr {cfg.lr:g}", file=sys.stderr)

    def describe(self, state: dict) -> str:
        """The progress line: step, loss, rate, and an ETA from the rule that will stop the run."""
        cfg = self.config
        total = state["total"]
        done = self.step - state["first_step"]
        elapsed = time.perf_counter() - state["t0"]
        per_step = (state["last_end"] - state["t0"]) / done if done else None
        parts = [f"train: step {self.step:,}" + (f"/{total:,}" if total else "")]
        parts += [f"{k} {v:.4g}" for k, v in state["figures"].items()]
        if state["rate"]:
            parts.append(state["rate"])
        limit = cfg.time_limit * 60.0
        left_time = None
        if limit:
            used = (state["seconds_before"] if cfg.time_budget else 0.0) + elapsed
            left_time = max(0.0, limit - used)
        left_steps = per_step * (total - self.step) if (per_step is not None and total) else None
        if left_steps is not None and (left_time is None or left_steps <= left_time):
            rule = "--epochs" if cfg.epochs > 0 else "--max-steps"
            parts.append(f"eta {duration(left_steps)} ({rule} {cfg.epochs if cfg.epochs > 0 else total:,})")
        elif left_time is not None:
            parts.append(f"eta {duration(left_time)} (--time-limit {cfg.time_limit:g})")
        elif total:
            parts.append("eta unknown until the first step ends")
        if state["step_started"] is not None:
            running = time.perf_counter() - state["step_started"]
            if per_step is None or running > 2 * per_step + 5:
                parts.append(f"step {self.step + 1:,} running for {duration(running)}")
        return ", ".join(parts) + f" [{duration(elapsed)}]"

    def train(self) -> TrainResult:
        """Train until the step cap, the time limit or a signal ends the run (see the module
        docstring): one optimizer step at a time (:meth:`_step`), the stop rule agreed by every
        rank (:meth:`_stop_reason`), then evaluation, the metrics log and checkpoints."""
        cfg = self.config
        total = self.total_steps
        self.check_schedule(total)
        fresh = self._open_run()
        eval_fields = list(self.evaluator.fields) if self.evaluator is not None and self.dist.main else []
        log = MetricsLog(self.out / "metrics.csv", eval_fields, self.out / "tensorboard") if self.dist.main else None
        amp = autocast(self.device, self.precision)
        result = TrainResult(self.step)
        self._t0 = t0 = time.perf_counter()
        self._seconds_before = self.trained_seconds
        state = {"total": total, "first_step": self.step, "t0": t0, "last_end": t0, "figures": {}, "rate": "",
                 "step_started": None, "seconds_before": self._seconds_before}
        ticker = Ticker(lambda: self.describe(state), every=self.progress_every,
                        enabled=self.progress and self.dist.main)
        batches = self._batches()
        self.model.train()
        self._signal = 0
        previous = self._install_signal_handlers()
        saved_at = -1
        step_times: list[float] = []
        pending: list[dict] = []  # rows whose device metrics are not read yet
        try:
            with ticker:
                # a time-budget run resumed with less left than a step: nothing to train
                spent = cfg.time_budget and self.trained_seconds + self.last_step_seconds > cfg.time_limit * 60.0
                if spent:
                    result.stopped = STOP_TIME_LIMIT
                while (not total or self.step < total) and not spent:
                    state["step_started"] = time.perf_counter()
                    row, seconds = self._step(batches, amp)
                    step_times.append(seconds)
                    if len(step_times) == self.PROBE_STEPS:
                        try:
                            self._check_time_schedule(float(np.median(step_times)))
                        except ScheduleError:
                            if fresh:
                                self._discard()
                            raise
                    stopped = self._stop_reason(seconds, total)
                    if stopped:
                        result.stopped = stopped
                        result.signal = self._signal if stopped.startswith("signal") else 0
                    ending = bool(stopped) or self.step == total
                    evaluated = {}
                    periodic = bool(cfg.eval_every) and self.step % cfg.eval_every == 0
                    if eval_fields and (periodic or (ending and not result.signal)):
                        evaluated = self._evaluate()
                        row.update(evaluated)
                        if ending:
                            result.final = evaluated
                    result.metrics.append(row)
                    pending.append(row)
                    # The same steps on every rank (the all-reduce is collective): evaluation steps
                    # are known from the config, ending from the agreed stop.
                    if self.step % cfg.log_every == 0 or ending or periodic:
                        self._read_metrics(pending)
                        pending.clear()
                        state["figures"] = {k: row[k] for k in ("loss", "triangle_accuracy") if k in row}
                    state.update(last_end=time.perf_counter(), step_started=None, rate=self._rate_text(row))
                    if log and (self.step % cfg.log_every == 0 or ending or evaluated):
                        log.write(row, self.step)
                    if self.step % cfg.checkpoint_every == 0 or ending:
                        self._save()
                        saved_at = self.step
                    if stopped:
                        break
                if saved_at != self.step:  # resumed at the end already: nothing trained
                    self._save()
                if eval_fields and not result.final and not result.signal:
                    result.final = self._evaluate()
                    log.write({"step": self.step, **result.final}, self.step)
        finally:
            if pending:  # an exception left rows unread: their values, this rank's
                self._read_metrics(pending, reduce=False)
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            if log:
                log.close()
        result.step = self.step
        result.seconds = time.perf_counter() - t0
        self.result = result
        return result

    def _open_run(self) -> bool:
        """Refuse to start a fresh run over another one, create ``out`` and write
        ``train_config.json``; returns whether the run is fresh (not resumed)."""
        metrics_path = self.out / "metrics.csv"
        if not self._resumed and self.dist.main and (metrics_path.exists() or (self.checkpoint_dir / "trainer.json").exists()):
            raise RuntimeError(f"{self.out} already holds a run (metrics.csv or checkpoint/); resume it or use a new directory")
        self.out.mkdir(parents=True, exist_ok=True)
        if self.dist.main:
            (self.out / "train_config.json").write_text(json.dumps(self.config.to_dict(), indent=1))
        return not self._resumed

    def _step(self, batches, amp) -> tuple[dict, float]:
        """One optimizer step over ``grad_accum`` micro-batches, the clock of a time-budget
        schedule moved on before the schedule steps. Returns the step's row (``step``, ``lr``,
        the model's scalars still on the device, the rates) and its seconds."""
        cfg = self.config
        step_start = time.perf_counter()
        sums: dict[str, torch.Tensor] = {}
        faces = tokens = 0
        for micro in range(cfg.grad_accum):
            with record_function(HOST_BATCH):  # host work (syncs.py does not count it)
                batch = next(batches)
                if torch.is_tensor(batch.get("face_mask")):
                    faces += int(batch["face_mask"].sum())  # on the CPU copy: no device sync
            batch = self._to_device(batch)
            sync = micro == cfg.grad_accum - 1 or self.dist.world == 1
            ctx = nullcontext() if sync else self.ddp.no_sync()
            with ctx, amp:
                out = self.ddp(batch)
                loss = out["loss"] / cfg.grad_accum
            loss.backward()
            tokens += int(out.get("tokens", 0)) if not torch.is_tensor(out.get("tokens")) else 0
            for k, v in out.items():
                if torch.is_tensor(v) and v.dim() == 0:  # summed on the device: read at log time
                    sums[k] = sums.get(k, 0.0) + v.detach().float() / cfg.grad_accum
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.optimizer.step()
        self.step += 1
        now = time.perf_counter()
        self.trained_seconds = self._seconds_before + (now - self._t0)
        if self.warmup_end_seconds is None and cfg.warmup_steps and self.step >= cfg.warmup_steps:
            self.warmup_end_seconds = self.trained_seconds
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.last_step_seconds = seconds = now - step_start
        row = {"step": self.step, "lr": self.scheduler.get_last_lr()[0], **sums,
               **self._throughput(seconds, faces, tokens)}
        return row, seconds

    def _stop_reason(self, step_seconds: float, total: int) -> str:
        """Why the run stops after this step, agreed by every rank: ``signal <NAME>``, or
        ``time_limit`` when the next step (as long as this one) would end past the limit; empty
        to go on. The step cap is the loop's own condition."""
        cfg = self.config
        limit = cfg.time_limit * 60.0
        # Seconds counted against the limit: this invocation's, plus the earlier ones' in a
        # time-budget run (whose limit is the whole run's length).
        used = (self._seconds_before if cfg.time_budget else 0.0) + (time.perf_counter() - self._t0)
        out_of_time = bool(limit) and used + step_seconds > limit and (not total or self.step < total)
        if not self._agree(out_of_time or bool(self._signal)):
            return ""
        return f"signal {signal.Signals(self._signal).name}" if self._signal else STOP_TIME_LIMIT

    @staticmethod
    def _rate_text(row: dict) -> str:
        """The progress line's rate: tokens/s (the GPT) or faces/s, and MFU where known."""
        rate = f"{row['tokens_per_s']:,.0f} tokens/s" if row["tokens_per_s"] != "" else f"{row['faces_per_s']:,.0f} faces/s"
        return rate + (f", MFU {100 * row['mfu']:.1f}%" if row["mfu"] != "" else "")

    def _discard(self) -> None:
        """Remove what a fresh run refused after its first steps wrote (the directory is then as
        it was before, so the same command with other settings is not refused as a rerun)."""
        import shutil

        for name in ("metrics.csv", "train_config.json", "tensorboard", "checkpoint", "checkpoint.tmp", "checkpoint.old"):
            path = self.out / name
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            elif path.exists():
                path.unlink()


class ScheduleError(ValueError):
    """A learning-rate schedule that cannot run as asked (its warm-up outlasts the run)."""
