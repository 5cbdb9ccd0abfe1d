"""Per-preset training defaults of the ``train`` commands (what an option left out means).

The paper's settings (AdamW lr 1e-4, batch 64) are for its 16384-code autoencoder and 355M GPT on
28,980 shapes and GPUs. The ``tiny`` models learn at their own scale on a CPU with a larger
learning rate, a smaller batch and a short warm-up; the README ("Proof that it learns") records
the held-out figures these defaults reach on the mini benchmark (pipelines/mini_meshgpt.sh).
"""

from __future__ import annotations

#: model -> preset -> TrainConfig field -> default.
TRAIN_DEFAULTS: dict[str, dict[str, dict]] = {
    "autoencoder": {
        "paper": {"lr": 1e-4, "batch_size": 8, "grad_accum": 8, "warmup_steps": 0},
        "tiny": {"lr": 2e-3, "batch_size": 8, "grad_accum": 1, "warmup_steps": 100},
    },
    "gpt": {
        "paper": {"lr": 1e-4, "batch_size": 8, "grad_accum": 8, "warmup_steps": 0},
        "tiny": {"lr": 1e-3, "batch_size": 8, "grad_accum": 1, "warmup_steps": 100},
    },
}

#: Optimizer steps when neither --max-steps nor --epochs is given.
DEFAULT_MAX_STEPS = 1000


def train_defaults(model: str, preset: str, **given) -> dict:
    """The preset's defaults for ``model`` ("autoencoder" or "gpt"), overridden by every
    ``given`` value that is not None."""
    if model not in TRAIN_DEFAULTS or preset not in TRAIN_DEFAULTS[model]:
        raise ValueError(f"no training defaults for {model} preset {preset!r}")
    return {**TRAIN_DEFAULTS[model][preset], **{k: v for k, v in given.items() if v is not None}}
