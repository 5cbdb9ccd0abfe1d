"""Training machinery shared by the models: data order, AdamW, accumulation, DDP, checkpoints.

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

from __future__ import annotations

import csv
import json
import math
import os
import random
import signal
import threading
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn


@dataclass
class TrainConfig:
    """Optimisation settings; the paper: AdamW, lr 1e-4, batch 64."""

    max_steps: int = 1000
    #: When > 0, train this many epochs instead of ``max_steps`` (see :meth:`Trainer.total_steps`).
    epochs: int = 0
    #: Minutes of wall clock for this invocation (0: none); the run stops cleanly, resumable.
    time_limit: float = 0.0
    #: Steps between held-out evaluations (0: only at the end), when the run has an evaluator.
    eval_every: int = 0
    #: Micro-batch per process; effective batch = batch_size * grad_accum * world size.
    batch_size: int = 8
    grad_accum: int = 8
    lr: float = 1e-4
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.99)
    #: Linear warm-up steps, then constant.
    warmup_steps: int = 0
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 500
    device: str = "auto"
    num_workers: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        d["betas"] = tuple(d.get("betas", (0.9, 0.99)))
        return cls(**d)

    def trajectory(self) -> dict:
        """The settings that decide the weights step by step; a resumed run must match them.
        How long it runs (``max_steps``, ``epochs``, ``time_limit``) and how often it evaluates
        may change between invocations."""
        return {k: v for k, v in self.to_dict().items() if k not in RUN_LENGTH_KEYS}


#: TrainConfig fields that a resumed run may change (see :meth:`TrainConfig.trajectory`).
RUN_LENGTH_KEYS = ("max_steps", "epochs", "time_limit", "eval_every")

#: ``TrainResult.stopped`` values besides ``signal <NAME>``.
STOP_MAX_STEPS, STOP_TIME_LIMIT = "max_steps", "time_limit"


def resolve_device(name: str | torch.device) -> torch.device:
    """``auto`` (CUDA when available), ``cpu``, ``cuda``, ``cuda:N`` (or a ``torch.device``).

    ValueError for a string torch cannot parse; RuntimeError when CUDA is asked for and absent.
    """
    if isinstance(name, torch.device):
        dev = name
    elif name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            dev = torch.device(name)
        except RuntimeError as e:
            raise ValueError(f"unknown device {name!r}: use auto, cpu, cuda or cuda:N") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {str(name)!r} asked for, but torch sees no CUDA device")
    return dev


# -- distributed ----------------------------------------------------------------------------------


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    """Join the process group when started by ``torchrun`` (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as td

    if not td.is_initialized():
        td.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Dist(td.get_rank(), td.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


# -- data order -----------------------------------------------------------------------------------


def epoch_indices(n: int, seed: int, epoch: int, dist: Dist) -> np.ndarray:
    """This rank's item order for an epoch: a seeded permutation, cut to a multiple of the
    world size, every ``world``-th item from ``rank``."""
    perm = np.random.default_rng((seed, epoch)).permutation(n)
    usable = (n // dist.world) * dist.world
    return perm[:usable][dist.rank :: dist.world]


# -- checkpoints ------------------------------------------------------------------------------------


def _flatten_optimizer(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, meta = {}, {"param_groups": state["param_groups"], "state": {}}
    for pid, entries in state["state"].items():
        meta["state"][str(pid)] = {}
        for key, value in entries.items():
            if torch.is_tensor(value):
                tensors[f"{pid}.{key}"] = value.detach().cpu().contiguous()
                meta["state"][str(pid)][key] = {"tensor": f"{pid}.{key}"}
            else:
                meta["state"][str(pid)][key] = {"value": value}
    return tensors, meta


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state = {}
    for pid, entries in meta["state"].items():
        state[int(pid)] = {
            key: tensors[e["tensor"]] if "tensor" in e else e["value"] for key, e in entries.items()
        }
    return {"state": state, "param_groups": meta["param_groups"]}


def _rng_state() -> tuple[dict[str, torch.Tensor], dict]:
    tensors = {"torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"torch_cuda_{i}"] = s
    py = random.getstate()
    meta = {
        "numpy": _jsonable(np.random.get_state()),
        "python": [py[0], list(py[1]), py[2]],
    }
    return tensors, meta


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return {"ndarray": x.tolist(), "dtype": str(x.dtype)}
    if isinstance(x, (tuple, list)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def _set_rng_state(tensors: dict[str, torch.Tensor], meta: dict) -> None:
    torch.set_rng_state(tensors["torch_cpu"])
    if torch.cuda.is_available():
        states = [tensors[k] for k in sorted(t for t in tensors if t.startswith("torch_cuda_"))]
        if states:
            torch.cuda.set_rng_state_all(states)
    name, keys, pos, has_gauss, cached = meta["numpy"]
    np.random.set_state((name, np.array(keys["ndarray"], dtype=keys["dtype"]), pos, has_gauss, cached))
    version, internal, gauss = meta["python"]
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(directory: Path, model: nn.Module, model_config: dict, optimizer, scheduler, state: dict) -> None:
    """Write a checkpoint directory atomically (temp dir, then rename over the old one)."""
    from safetensors.torch import save_file, save_model

    directory = Path(directory)
    tmp = directory.with_name(directory.name + ".tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    save_model(model, str(tmp / "model.safetensors"))  # handles shared tensors (one codebook)
    (tmp / "config.json").write_text(json.dumps(model_config, indent=1))
    opt_tensors, opt_meta = _flatten_optimizer(optimizer.state_dict())
    rng_tensors, rng_meta = _rng_state()
    save_file({**{f"opt.{k}": v for k, v in opt_tensors.items()}, **{f"rng.{k}": v for k, v in rng_tensors.items()}},
              str(tmp / "optimizer.safetensors"))
    trainer = {**state, "optimizer": opt_meta, "scheduler": scheduler.state_dict(), "rng": rng_meta}
    (tmp / "trainer.json").write_text(json.dumps(trainer, indent=1))
    old = directory.with_name(directory.name + ".old")
    if directory.exists():
        directory.rename(old)
    tmp.rename(directory)
    if old.exists():
        import shutil

        shutil.rmtree(old)


def load_weights(directory: Path, model: nn.Module) -> None:
    from safetensors.torch import load_model

    load_model(model, str(Path(directory) / "model.safetensors"), strict=True)


# -- the loop -----------------------------------------------------------------------------------------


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
    ):
        self.config = config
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
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
        )
        warmup = max(config.warmup_steps, 0)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: min(1.0, (s + 1) / warmup) if warmup else 1.0
        )
        self.step, self.epoch, self.offset = 0, 0, 0
        self.progress = progress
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
        load_weights(ckpt, self.model)
        saved = load_file(str(ckpt / "optimizer.safetensors"))
        opt = {k[4:]: v for k, v in saved.items() if k.startswith("opt.")}
        self.optimizer.load_state_dict(_unflatten_optimizer(opt, state["optimizer"]))
        self.scheduler.load_state_dict(state["scheduler"])
        _set_rng_state({k[4:]: v for k, v in saved.items() if k.startswith("rng.")}, state["rng"])
        self.step, self.epoch, self.offset = state["step"], state["epoch"], state["offset"]
        return True

    def _save(self) -> None:
        if not self.dist.main:
            return
        state = {
            "step": self.step,
            "epoch": self.epoch,
            "offset": self.offset,
            "train_config": self.config.to_dict(),
            "world_size": self.dist.world,
        }
        save_checkpoint(self.checkpoint_dir, self.model, self.model_config, self.optimizer, self.scheduler, state)

    def _batches(self):
        """Micro-batches from the current (epoch, offset), forever."""
        b = self.config.batch_size
        while True:
            order = epoch_indices(len(self.dataset), self.config.seed, self.epoch, self.dist)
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

    @property
    def total_steps(self) -> int:
        """``max_steps``, or with ``epochs`` the steps of that many passes over this rank's
        data: ceil(epochs * micro-batches per epoch / grad_accum)."""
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
            with torch.random.fork_rng(devices=devices), torch.no_grad():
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

    def _to_device(self, batch: dict) -> dict:
        return {k: v.to(self.device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}

    def train(self) -> TrainResult:
        cfg = self.config
        total = self.total_steps
        self.out.mkdir(parents=True, exist_ok=True)
        if self.dist.main:
            (self.out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=1))
        metrics_path = self.out / "metrics.csv"
        writer, fh = None, None
        tb = None
        if self.dist.main:
            fh = open(metrics_path, "a", newline="")
            try:
                from torch.utils.tensorboard import SummaryWriter

                tb = SummaryWriter(str(self.out / "tensorboard"))
            except Exception:  # TensorBoard is optional
                tb = None
        autocast = (
            torch.autocast("cuda", dtype=torch.bfloat16) if self.device.type == "cuda" else nullcontext()
        )
        bar = None
        if self.progress and self.dist.main:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                           TextColumn("{task.fields[info]}"), TimeRemainingColumn())
            task = bar.add_task("train", total=total, completed=self.step, info="")
            bar.start()
        eval_fields = list(self.evaluator.fields) if self.evaluator is not None and self.dist.main else []

        def write_row(row: dict) -> None:
            nonlocal writer
            if writer is None:
                fields = [k for k in row if k not in eval_fields] + eval_fields
                writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
                if metrics_path.stat().st_size == 0:
                    writer.writeheader()
            writer.writerow({k: row.get(k, "") for k in writer.fieldnames})
            fh.flush()
            if tb:
                for k, v in row.items():
                    if k != "step" and v != "":
                        tb.add_scalar(k, v, self.step)

        result = TrainResult(self.step)
        t0 = time.perf_counter()
        limit = cfg.time_limit * 60.0
        batches = self._batches()
        self.model.train()
        self._signal = 0
        previous = self._install_signal_handlers()
        saved_at = -1
        try:
            while self.step < total:
                step_start = time.perf_counter()
                sums: dict[str, float] = {}
                for micro in range(cfg.grad_accum):
                    batch = self._to_device(next(batches))
                    sync = micro == cfg.grad_accum - 1 or self.dist.world == 1
                    ctx = nullcontext() if sync else self.ddp.no_sync()
                    with ctx, autocast:
                        out = self.ddp(batch)
                        loss = out["loss"] / cfg.grad_accum
                    loss.backward()
                    for k, v in out.items():
                        if torch.is_tensor(v) and v.dim() == 0:
                            sums[k] = sums.get(k, 0.0) + float(v.detach()) / cfg.grad_accum
                if cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
                self.optimizer.step()
                self.scheduler.step()
                self.optimizer.zero_grad(set_to_none=True)
                self.step += 1
                row = {"step": self.step, "lr": self.scheduler.get_last_lr()[0], **sums}
                now = time.perf_counter()
                # Stop when the next step (as long as this one) would end past the limit.
                out_of_time = bool(limit) and (now - t0) + (now - step_start) > limit and self.step < total
                stop = self._agree(out_of_time or bool(self._signal))
                if stop:
                    if self._signal:
                        result.stopped = f"signal {signal.Signals(self._signal).name}"
                        result.signal = self._signal
                    else:
                        result.stopped = STOP_TIME_LIMIT
                ending = stop or self.step == total
                evaluated = {}
                periodic = bool(cfg.eval_every) and self.step % cfg.eval_every == 0
                if eval_fields and (periodic or (ending and not result.signal)):
                    evaluated = self._evaluate()
                    row.update(evaluated)
                    if ending:
                        result.final = evaluated
                result.metrics.append(row)
                if self.dist.main:
                    if self.step % cfg.log_every == 0 or ending or evaluated:
                        write_row(row)
                    if bar:
                        info = " ".join(f"{k} {v:.4g}" for k, v in sums.items() if k in ("loss", "triangle_accuracy"))
                        bar.update(task, completed=self.step, info=info)
                if self.step % cfg.checkpoint_every == 0 or ending:
                    self._save()
                    saved_at = self.step
                if stop:
                    break
            if saved_at != self.step:  # resumed at the end already: nothing trained
                self._save()
            if eval_fields and not result.final and not result.signal:
                result.final = self._evaluate()
                write_row({"step": self.step, **result.final})
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            if bar:
                bar.stop()
            if fh:
                fh.close()
            if tb:
                tb.close()
        result.step = self.step
        result.seconds = time.perf_counter() - t0
        self.result = result
        return result
