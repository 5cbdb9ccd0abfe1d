"""Optimisation settings of a training run (:class:`TrainConfig`) and its presets
(:func:`train_config`, from :data:`meshgpt_model.presets.TRAIN`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from .. import presets

#: TrainConfig fields that a resumed run may change (see :meth:`TrainConfig.trajectory`): how
#: long it runs and how it is executed (compiling does not change the arithmetic's meaning; the
#: loader's workers give the same batches as the main process, see :class:`EpochItems`).
RUN_LENGTH_KEYS = ("max_steps", "epochs", "time_limit", "eval_every", "compile", "num_workers")

#: ``--precision`` values: "auto" is bf16 on CUDA and on CPUs with bf16 instructions, fp32 elsewhere.
PRECISIONS = ("auto", "bf16", "fp32")

#: ``TrainResult.stopped`` values besides ``signal <NAME>``.
STOP_MAX_STEPS, STOP_TIME_LIMIT = "max_steps", "time_limit"


SCHEDULES = ("constant", "cosine")


@dataclass
class TrainConfig:
    """Optimisation settings; the paper: AdamW, lr 1e-4, batch 64. Per-model, per-preset
    defaults: :func:`train_config` (:data:`meshgpt_model.presets.TRAIN`).

    The effective batch is ``batch_size * grad_accum * world size``: 8 x 8 = 64 (the paper's)
    in one process, 64 x N under ``torchrun --nproc_per_node N`` (lower ``grad_accum`` to keep
    64: 8 GPUs with ``--grad-accum 1``).

    AdamW (:func:`~meshgpt_model.train.optim.build_optimizer`) decays only weight matrices: biases, norm layers and
    embeddings (nn.Embedding tables, START/END vectors) get no weight decay. The learning rate
    (:func:`~meshgpt_model.train.optim.lr_factor`): linear warm-up over ``warmup_steps``, then ``schedule`` "constant" or
    "cosine" decay from ``lr`` to ``min_lr`` at ``decay_steps`` (0: ``max_steps``).
    """

    #: Optimizer steps; 0 with ``time_limit`` > 0 (and no ``epochs``): no step cap, the time
    #: limit is the run's length (:attr:`time_budget`).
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
    #: Linear warm-up steps, then ``schedule``.
    warmup_steps: int = 0
    #: "constant" or "cosine" (to ``min_lr`` at ``decay_steps``).
    schedule: str = "constant"
    min_lr: float = 0.0
    #: Steps the cosine spans, warm-up included (0: ``max_steps``).
    decay_steps: int = 0
    #: AdamW's AMSGrad variant (the authors' autoencoder).
    amsgrad: bool = False
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 500
    device: str = "auto"
    num_workers: int = 0
    #: "auto" (bf16 on CUDA and on CPUs with bf16 instructions, fp32 elsewhere:
    #: :func:`~meshgpt_model.train.device.resolve_precision`), "bf16" (autocast to bfloat16) or "fp32".
    precision: str = "auto"
    #: torch.compile the model's dense parts (:func:`~meshgpt_model.train.device.compile_model`); falls back with a warning.
    compile: bool = False

    def __post_init__(self):
        if self.max_steps < 0 or self.epochs < 0 or self.time_limit < 0:
            raise ValueError("max_steps, epochs and time_limit must be >= 0")
        if self.max_steps == 0 and self.epochs <= 0 and self.time_limit <= 0:
            raise ValueError("a run needs a length: max_steps, epochs or a time limit")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, not {self.schedule!r}")
        if self.lr <= 0 or self.min_lr < 0 or self.min_lr > self.lr:
            raise ValueError(f"need 0 <= min_lr ({self.min_lr}) <= lr ({self.lr}) and lr > 0")
        if self.weight_decay < 0:
            raise ValueError("weight_decay must be >= 0")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1), not {self.betas}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, not {self.precision!r}")

    @property
    def time_budget(self) -> bool:
        """Whether ``time_limit`` alone sets the run's length (no step cap, no epochs)."""
        return self.max_steps == 0 and self.epochs <= 0 and self.time_limit > 0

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



def train_config(model: str, preset: str, **overrides) -> TrainConfig:
    """A :class:`TrainConfig` from :data:`meshgpt_model.presets.TRAIN` for ``model`` ("autoencoder"
    or "gpt") and ``preset``; ``overrides`` that are not None replace preset values (a CLI option
    left unset keeps the preset's). A ``min_lr`` above an overridden ``lr`` is lowered to it."""
    values = presets.train_fields(model, preset)
    values.update({k: v for k, v in overrides.items() if v is not None})
    if overrides.get("min_lr") is None and values["min_lr"] > values["lr"]:
        values["min_lr"] = values["lr"]
    return TrainConfig(**values)
